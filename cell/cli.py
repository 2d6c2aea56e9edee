"""`caliper-cell`: the command line of the CALIPER cell.

Each sub-command lives in its own module under cell/commands/ and exposes
`register(subparsers)`, which adds its parser and sets `func(args) -> int`.
Commands that write a summary take `--report FILE` (JSON).
"""
from __future__ import annotations

import argparse
import importlib
import sys

# the sub-command modules, in the order --help lists them
COMMANDS: tuple[str, ...] = (
    "cell.commands.sim",
    "cell.commands.run",
    "cell.commands.config",
    "cell.commands.calibrate",
    "cell.commands.recognize",
    "cell.commands.enroll",
    "cell.commands.teach",
    "cell.commands.capture",
    "cell.commands.export_dinov2",
    "cell.commands.scene",
    "cell.commands.tiers",
    "cell.commands.onboard",
    "cell.commands.eval",
    "cell.commands.sim_controller",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="caliper-cell",
        description="CALIPER pick-and-point cell: recognise look-alike parts with appearance + metric size "
                    "and point a UR arm at them, on hardware or in the MuJoCo simulation.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
