"""The real cell's devices for a command that moves the arm outside the cycle (`teach`, `capture`).

The same steps as `caliper-cell run` before its first cycle: the configuration with its hardware
sections, the preflight (robot and camera identities, remote control, payload, TCP, calibration
made on this robot with this camera), the calibrated camera opened by serial, the driver with the
cell's pre-motion checks, and the slow first move home once the operator confirms.
"""
from __future__ import annotations

from pathlib import Path

from cell.config import CellConfig
from cell.cycle import CellDevices
from perception.recognizer import Recognizer


def hardware_devices(config_path: Path, recognizer: Recognizer, yes: bool, command: str,
                     move_home: bool = True) -> tuple[CellDevices, CellConfig]:
    """(devices, config) of the real cell of `config_path`, preflight passed, the arm at home
    (`move_home`; otherwise where it stands). Raises ConfigError, ArtifactError, CameraError,
    ImportError (no SDK), PreflightFailed, PlanRejected or ArmError, nothing moved but the checked
    first move home."""
    from cell.artifacts import load_cell_calibration
    from cell.commands.run import operator_confirm
    from cell.config import HARDWARE_SECTIONS, ConfigError, load_config
    from cell.preflight import first_move_home, preflight_for_command, terminal_confirm
    from cell.safety import plan_checker, planning_model
    from motion.ur_rtde_arm import UrRtdeArm
    from perception.realsense import RealSenseCamera

    config = load_config(config_path, require=HARDWARE_SECTIONS)
    if not config.calibration_file:
        raise ConfigError(f"{config_path}: [recognition] calibration_file is empty; the shipped calibration is the "
                          f"simulated cell's. Calibrate this cell first: caliper-cell calibrate --config {config_path}")
    confirm = terminal_confirm(yes, operator_confirm)
    preflight = preflight_for_command(config, confirm, calibration_file=config.calibration_file)
    camera = RealSenseCamera(preflight.camera.serial, *config.camera_resolution, fps=config.camera_fps)
    camera.start()
    try:
        calibration = load_cell_calibration(config, camera.intrinsics, simulated=False)
        camera.expect(calibration.intrinsics, serial=calibration.camera_serial)
        model = planning_model(config)
        checker = plan_checker(config, model, calibration.T_flange_cam)
        arm = UrRtdeArm(config.robot_host, model, series="e-series" if config.control_frequency_hz == 500 else "cb3",
                        checker=checker, operator=operator_confirm)
        arm.connect()
        try:
            if move_home:
                first_move_home(arm, config, checker, confirm, model=model)
        except BaseException:
            arm.close()
            raise
    except BaseException:
        camera.stop()
        raise
    print(f"{command}: preflight passed; the arm is {'at home' if move_home else 'where it stood'}")
    return CellDevices(arm=arm, camera=camera, recognizer=recognizer, T_flange_cam=calibration.T_flange_cam,
                       model=model, checker=checker, confirm=operator_confirm, truth=None, simulated=False), config
