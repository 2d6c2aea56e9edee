"""`caliper-cell sim-controller`: the loopback UR controller (RTDE, dashboard, script port) on the MuJoCo arm."""
from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim-controller", help="run the loopback UR controller backed by the simulated arm (127.0.0.1 only)",
        description="Serve the UR RTDE (30004), dashboard (29999) and script (30003) ports on a loopback address "
                    "and move the MuJoCo arm in real time, so the real ur-rtde client (and UrRtdeArm) can be "
                    "exercised without URSim. All arguments after the command are passed to the controller; "
                    "see `python -m sim.ur_controller --help`.", add_help=False)
    p.add_argument("controller_args", nargs=argparse.REMAINDER)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sim.ur_controller.__main__ import main

    return int(main(args.controller_args) or 0)
