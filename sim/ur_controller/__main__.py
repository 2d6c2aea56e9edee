"""`python -m sim.ur_controller`: run the loopback UR controller backed by the MuJoCo arm."""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys

import numpy as np


def _default_robot_seed() -> int:
    from sim.factory_calibration import DEFAULT_ROBOT_SEED

    return DEFAULT_ROBOT_SEED


DESCRIPTION = ("A loopback Universal Robots e-Series controller (RTDE 30004, dashboard 29999, script "
               "30003) backed by the simulated MuJoCo arm, for the real ur-rtde client.")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sim.ur_controller", description=DESCRIPTION)
    add_arguments(p)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The controller's options, shared by `python -m sim.ur_controller` and `caliper-cell sim-controller`."""
    p.add_argument("--host", default="127.0.0.1",
                   help="loopback address to listen on (127.0.0.x only; default 127.0.0.1)")
    p.add_argument("--arm", default="ur5e", help="arm row of motion/data/arms.toml (default ur5e)")
    p.add_argument("--idle-timeout", type=float, default=300.0, metavar="S",
                   help="exit after S seconds with no client connected (0: never; default 300)")
    p.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                   help="exit when this process exits (the launching process is always watched)")
    p.add_argument("--initial-q-deg", type=float, nargs=6, default=None, metavar="DEG",
                   help="initial joint angles in degrees (default: the cell's home pose)")
    p.add_argument("--tcp", type=float, nargs=6, default=None, metavar="V",
                   help="TCP offset from the flange as a UR pose vector x y z rx ry rz (m, rad); "
                        "default: the flange, like a fresh installation")
    p.add_argument("--factory-calibration", type=int, nargs="?", default=None, metavar="SEED",
                   const=_default_robot_seed(),
                   help="build the arm from a factory-calibrated DH row (sim/factory_calibration.py) "
                        "instead of the nominal one, as a real controller knows its own; without SEED "
                        "the cell's simulated robot (the one `caliper-cell sim` scenes use)")
    p.add_argument("--protective-stop-hold", type=float, default=5.0, metavar="S",
                   help="seconds before a protective stop may be unlocked (a real controller: 5)")
    p.add_argument("--verbose", "-v", action="count", default=0, help="log more (-v info, -vv debug)")


def main(argv: list[str] | None = None) -> int:
    return serve(build_parser().parse_args(argv))


def serve(args: argparse.Namespace) -> int:
    """Run the controller until its parent exits, the idle timeout, SIGTERM/SIGINT or a dashboard
    `shutdown`. Prints one line `UR-SIM-CONTROLLER READY <host>` on stdout once it listens, and
    `UR-SIM-CONTROLLER TIMING <json>` (sim.ur_controller.loop_timing) as it exits."""
    logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
                        format="%(asctime)s ur_controller %(levelname)s %(message)s", stream=sys.stderr)
    from motion.transforms import T_from_pose_vector
    from sim.ur_controller.controller import Controller
    from sim.ur_controller.net import NotLoopback

    try:
        true_arm = None
        if args.factory_calibration is not None:
            from motion.arm_spec import load_arm_spec
            from sim.factory_calibration import sample_true_arm

            true_arm = sample_true_arm(load_arm_spec(args.arm), np.random.default_rng(args.factory_calibration))
        ctrl = Controller(host=args.host, arm=args.arm, true_arm=true_arm,
                          q_initial=None if args.initial_q_deg is None else np.deg2rad(args.initial_q_deg),
                          T_flange_tcp=None if args.tcp is None else T_from_pose_vector(np.array(args.tcp)),
                          idle_timeout_s=args.idle_timeout, parent_pid=args.parent_pid,
                          protective_stop_hold_s=args.protective_stop_hold)
    except (NotLoopback, ValueError) as err:
        print(f"ur_controller: {err}", file=sys.stderr)
        return 2
    previous = {sig: signal.signal(sig, lambda *_: ctrl.request_shutdown("signal"))
                for sig in (signal.SIGTERM, signal.SIGINT)}

    def ready() -> None:
        print(f"UR-SIM-CONTROLLER READY {ctrl.host}", flush=True)

    try:
        reason = ctrl.run(on_ready=ready)
    except OSError as err:
        print(f"ur_controller: {err}", file=sys.stderr)
        return 3
    finally:
        for sig, handler in previous.items():        # `caliper-cell sim-controller` runs in-process
            signal.signal(sig, handler)
    print(f"UR-SIM-CONTROLLER TIMING {json.dumps(ctrl.timing.to_dict())}", flush=True)
    print(f"UR-SIM-CONTROLLER EXIT {reason}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
