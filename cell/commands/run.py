"""`caliper-cell run --config cell.toml`: the cell on the real UR arm and RealSense D455."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cell.console.options import ConsoleStartError, add_console_options, check_console_options, start_console


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run", help="run the pick-and-point cell on the real UR arm and RealSense (hardware)",
        description="Connect to the UR controller (ur-rtde) and the RealSense D455 named in the configuration, "
                    "then run the cell until the selection policy is satisfied. Needs the robot in Remote "
                    "Control mode and a hand-eye calibration file of THIS cell (caliper-cell calibrate "
                    "--config ...). Before anything moves, a preflight checks the robot (model, serial, remote control, "
                    "robot and safety mode, no other program running, payload, the pendant's TCP), the camera "
                    "(a D455, its serial) and that the calibration was made on this robot with this camera; then "
                    "the arm moves slowly to home once you confirm. Faults stop the arm and wait for you to "
                    "confirm before it returns home slowly (with --console: 'Recovery done' on the page).")
    p.add_argument("--config", type=Path, required=True, help="cell TOML (caliper-cell config --example)")
    p.add_argument("--runs-dir", type=Path, default=Path("runs"), help="where run directories go (default runs/)")
    p.add_argument("--max-cycles", type=int, default=50, help="stop after this many cycles (default 50)")
    p.add_argument("--report", type=Path, default=None, help="write the JSON summary here too")
    p.add_argument("--yes", action="store_true",
                   help="answer yes to the preflight's questions (stop another program running on the robot; "
                        "make the first, slow move to home), for scripts; every check still runs")
    add_console_options(p)
    p.set_defaults(func=run)


def operator_confirm(message: str) -> bool:
    """Ask at the terminal; anything but 'y' / Enter aborts. No terminal: never confirm."""
    if not sys.stdin or not sys.stdin.isatty():
        print(f"{message}\n(no terminal to confirm on: stopping)", file=sys.stderr)
        return False
    answer = input(f"{message}\n[Enter/y = continue, anything else = stop] ").strip().lower()
    return answer in ("", "y", "yes")


def run(args: argparse.Namespace) -> int:
    from cell.artifacts import ArtifactError, RunIdentity, calibration_path, load_cell_calibration, load_recognizer
    from cell.config import HARDWARE_SECTIONS, ConfigError, check_class_name, load_config, where_in_file
    from cell.cycle import CellDevices, CellRunner
    from cell.preflight import PreflightFailed, first_move_home, preflight_for_command, terminal_confirm
    from cell.records import RunRecorder, new_run_dir
    from cell.report import write_report
    from cell.safety import plan_checker, planning_model
    from motion.arm import ArmError
    from motion.errors import PlanRejected
    from perception.realsense import CameraError, RealSenseCamera

    confirm = terminal_confirm(args.yes, operator_confirm)
    if check_console_options(args):
        print(f"caliper-cell run: {check_console_options(args)}", file=sys.stderr)
        return 2
    try:
        config = load_config(args.config, require=HARDWARE_SECTIONS)
        if not config.calibration_file:
            raise ConfigError(f"{args.config}: [recognition] calibration_file is empty; the shipped calibration is "
                              "the simulated cell's. Calibrate this cell first: caliper-cell calibrate --config "
                              f"{args.config}")
        # the class asked for must be one the inventory knows, before anything is connected
        recognizer = load_recognizer(config.inventory_dir)
        if config.requested_class:
            check_class_name(config.requested_class, recognizer.class_names,
                             where_in_file(args.config, "recognition", "requested_class"))
        # robot, camera and calibration identities, remote control, payload, TCP: before anything moves
        preflight = preflight_for_command(config, confirm, calibration_file=config.calibration_file)
        from motion.ur_rtde_arm import UrRtdeArm

        # the camera the preflight checked, and no other, for the whole run (restarts included)
        camera = RealSenseCamera(preflight.camera.serial, *config.camera_resolution, fps=config.camera_fps)
        camera.start()
        calibration = load_cell_calibration(config, camera.intrinsics, simulated=False)
        camera.expect(calibration.intrinsics, serial=calibration.camera_serial)
    except (ConfigError, ArtifactError, CameraError, ImportError, PreflightFailed) as err:
        print(f"caliper-cell run: {err}", file=sys.stderr)
        return 2
    # the preflight found the configured serial on the robot
    identity = RunIdentity(config.robot_model, config.robot_serial,
                           calibration_path(config.calibration_file, config.robot_model), calibration)
    print(identity.line())
    model = planning_model(config)
    checker = plan_checker(config, model, calibration.T_flange_cam)
    # an e-stop or safeguard recovery needs a person at the cell: always asked, never --yes
    arm = UrRtdeArm(config.robot_host, model, series="e-series" if config.control_frequency_hz == 500 else "cb3",
                    checker=checker, operator=operator_confirm)
    try:
        arm.connect()
        first_move_home(arm, config, checker, confirm, model=model)
    except (PreflightFailed, PlanRejected, ArmError) as err:
        print(f"caliper-cell run: {err}", file=sys.stderr)
        arm.close()
        camera.stop()
        return 2
    try:
        console = start_console(args, recognizer, "run", config.robot_model)
    except ConsoleStartError as err:
        print(f"caliper-cell run: {err}", file=sys.stderr)
        arm.close()
        camera.stop()
        return 2
    # with a console, its "recovery done" (or stop) answers a fault instead of the terminal
    devices = CellDevices(arm=arm, camera=camera, recognizer=recognizer, T_flange_cam=calibration.T_flange_cam,
                          model=model, checker=checker,
                          confirm=console.controls.confirm_recovery if console else operator_confirm,
                          truth=None, simulated=False)
    runner = CellRunner(devices, config, RunRecorder(new_run_dir(args.runs_dir, "run")), max_cycles=args.max_cycles,
                        identity=identity.to_dict())
    if console is not None:
        console.attach(runner)
    try:
        summary = runner.run()
    finally:
        if console is not None:
            console.close()
    print(runner.table())
    print(f"run directory: {summary['run_dir']}")
    write_report(args.report, summary)
    return 0 if summary["final_state"] == "DONE" else 1
