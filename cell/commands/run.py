"""`caliper-cell run --config cell.toml`: the cell on the real UR arm and RealSense D455."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cell.console.options import ConsoleStartError, add_console_options, check_console_options, start_console
from cell.hardware_cell import operator_confirm   # the terminal's yes/no (calibrate asks with it too)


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


def run(args: argparse.Namespace) -> int:
    from cell.artifacts import ArtifactError, RunIdentity, calibration_path, load_recognizer
    from cell.config import ConfigError, check_class_name, where_in_file
    from cell.cycle import CellRunner
    from cell.hardware_cell import load_hardware_config, open_hardware_cell
    from cell.preflight import PreflightFailed
    from cell.records import RunRecorder, new_run_dir
    from cell.report import write_report
    from motion.arm import ArmError
    from motion.errors import PlanRejected
    from perception.realsense import CameraError

    if check_console_options(args):
        print(f"caliper-cell run: {check_console_options(args)}", file=sys.stderr)
        return 2
    try:
        config = load_hardware_config(args.config)
        # the class asked for must be one the inventory knows, before anything is connected
        recognizer = load_recognizer(config.inventory_dir)
        if config.requested_class:
            check_class_name(config.requested_class, recognizer.class_names,
                             where_in_file(args.config, "recognition", "requested_class"))
        cell = open_hardware_cell(config, args.yes)     # preflight, camera, driver, slow first move home
    except (ConfigError, ArtifactError, CameraError, ImportError, PreflightFailed, PlanRejected, ArmError) as err:
        print(f"caliper-cell run: {err}", file=sys.stderr)
        return 2
    # the preflight found the configured serial on the robot
    identity = RunIdentity(config.robot_model, config.robot_serial,
                           calibration_path(config.calibration_file, config.robot_model), cell.calibration)
    print(identity.line())
    try:
        console = start_console(args, "run", config.robot_model)
    except ConsoleStartError as err:
        print(f"caliper-cell run: {err}", file=sys.stderr)
        cell.close()
        return 2
    # with a console, its "recovery done" (or stop) answers a fault instead of the terminal
    devices = cell.devices(recognizer, console.controls.confirm_recovery if console else operator_confirm)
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
