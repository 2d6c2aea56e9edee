"""The real cell's devices, opened the one way every hardware command does (`run`, `teach`, `capture`).

The configuration with its hardware sections and a calibration file of this cell, the preflight
(robot and camera identities, remote control, payload, TCP, calibration made on this robot with
this camera), the calibrated camera opened by serial, the driver with the cell's pre-motion
checks, and the slow first move home once the operator confirms.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

if TYPE_CHECKING:   # imported where used: `caliper-cell --help` loads this module through `run`
    from cell.config import CellConfig
    from cell.cycle import CellDevices
    from perception.recognizer import Recognizer


def operator_confirm(message: str) -> bool:
    """Ask at the terminal; anything but 'y' / Enter aborts. No terminal: never confirm."""
    if not sys.stdin or not sys.stdin.isatty():
        print(f"{message}\n(no terminal to confirm on: stopping)", file=sys.stderr)
        return False
    answer = input(f"{message}\n[Enter/y = continue, anything else = stop] ").strip().lower()
    return answer in ("", "y", "yes")


def load_hardware_config(config_path: Path) -> CellConfig:
    """The cell TOML with its hardware sections and a calibration file of this cell (ConfigError otherwise)."""
    from cell.config import HARDWARE_SECTIONS, ConfigError, load_config

    config = load_config(config_path, require=HARDWARE_SECTIONS)
    if not config.calibration_file:
        raise ConfigError(f"{config_path}: [recognition] calibration_file is empty; the shipped calibration is the "
                          f"simulated cell's. Calibrate this cell first: caliper-cell calibrate --config {config_path}")
    return config


@dataclass
class HardwareCell:
    """The opened real cell: the driver (connected, the cell's checks on every move), the
    calibrated camera (started), the calibration (T_flange_cam, identities), planning model and checker."""

    config: CellConfig
    arm: Any            # motion.ur_rtde_arm.UrRtdeArm
    camera: Any         # perception.realsense.RealSenseCamera
    calibration: Any    # the hand-eye Calibration (cell.artifacts.load_cell_calibration)
    model: Any
    checker: Any

    def devices(self, recognizer: Recognizer, confirm: Callable[[str], bool] = operator_confirm) -> CellDevices:
        """CellDevices for the cycle or a routine; `confirm` answers a fault's recovery question."""
        from cell.cycle import CellDevices

        return CellDevices(arm=self.arm, camera=self.camera, recognizer=recognizer,
                           T_flange_cam=self.calibration.T_flange_cam, model=self.model, checker=self.checker,
                           confirm=confirm, truth=None, simulated=False)

    def close(self) -> None:
        """Disconnect the driver and stop the camera."""
        self.arm.close()
        self.camera.stop()


def open_hardware_cell(config: CellConfig, yes: bool, move_home: bool = True) -> HardwareCell:
    """Preflight `config`'s real cell (load it with load_hardware_config), open its camera and
    driver, and (`move_home`) make the checked slow first move home. Raises ConfigError,
    ArtifactError, CameraError, ImportError (no SDK), PreflightFailed, PlanRejected or ArmError;
    whatever was opened is closed again then, and nothing moved but the checked first move home."""
    from cell.artifacts import load_cell_calibration
    from cell.preflight import first_move_home, preflight_for_command, terminal_confirm
    from cell.safety import plan_checker, planning_model
    from perception.realsense import RealSenseCamera

    confirm = terminal_confirm(yes, operator_confirm)
    # robot, camera and calibration identities, remote control, payload, TCP: before anything moves
    preflight = preflight_for_command(config, confirm, calibration_file=config.calibration_file)
    from motion.ur_rtde_arm import UrRtdeArm

    # the camera the preflight checked, and no other, for the whole command (restarts included)
    camera = RealSenseCamera(preflight.camera.serial, *config.camera_resolution, fps=config.camera_fps)
    camera.start()
    try:
        calibration = load_cell_calibration(config, camera.intrinsics, simulated=False)
        camera.expect(calibration.intrinsics, serial=calibration.camera_serial)
        model = planning_model(config)
        checker = plan_checker(config, model, calibration.T_flange_cam)
        # an e-stop or safeguard recovery needs a person at the cell: always asked, never --yes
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
    return HardwareCell(config, arm, camera, calibration, model, checker)


def hardware_devices(config_path: Path, recognizer: Recognizer, yes: bool, command: str,
                     move_home: bool = True) -> tuple[CellDevices, CellConfig]:
    """(devices, config) of the real cell of `config_path` for a routine outside the cycle
    (`teach`, `capture`): open_hardware_cell, the arm at home (`move_home`; otherwise where it
    stands), the terminal answering a fault. Raises as open_hardware_cell."""
    cell = open_hardware_cell(load_hardware_config(config_path), yes, move_home)
    print(f"{command}: preflight passed; the arm is {'at home' if move_home else 'where it stood'}")
    return cell.devices(recognizer), cell.config
