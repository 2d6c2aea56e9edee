"""The `--console`, `--port` and `--console-host` options of `caliper-cell run` and `sim`."""
from __future__ import annotations

import argparse

DEFAULT_HOST = "127.0.0.1"       # this computer only
DEFAULT_PORT = 8080


def add_console_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--console", action="store_true",
                   help="serve the operator's browser console while the cell runs (live camera, the decisions with "
                        "every recognition drawn, the state machine, cycles, faults; start, pause, resume, stop, "
                        "recovery done). The cell waits for Start on the page")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"the console's port (default {DEFAULT_PORT})")
    p.add_argument("--console-host", default=DEFAULT_HOST,
                   help=f"the address the console listens on (default {DEFAULT_HOST}: this computer only). Another "
                        "address (e.g. 0.0.0.0) exposes it on the cell's network: every control then needs the "
                        "token printed at start, and the page is read-only without it")


def check_console_options(args: argparse.Namespace) -> str:
    """Why the console options do not fit together ('' when they do)."""
    if not args.console and (args.port != DEFAULT_PORT or args.console_host != DEFAULT_HOST):
        return "--port and --console-host set up the console: add --console"
    if not 0 <= args.port <= 65535:
        return f"--port must be 0..65535, got {args.port}"
    return ""



class ConsoleStartError(RuntimeError):
    """The console could not listen (port taken, address not this computer's): the message says which."""


def start_console(args: argparse.Namespace, command: str, robot_model: str):
    """The console `args` asks for, its process listening, its banner printed (None without
    --console). Raises ConsoleStartError with the cause when it cannot listen."""
    if not args.console:
        return None
    from cell.console.server import Console

    console = Console(host=args.console_host, port=args.port, info={"command": command, "arm": robot_model}).start()
    print(console.banner())
    return console
