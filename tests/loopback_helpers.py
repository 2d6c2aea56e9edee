"""Helpers shared by the tests that talk to the loopback UR controller (sim/ur_controller).

One copy of the two things every such test file needs, each file keeping its own HOST and
timeouts:

- `dashboard(host, *commands)`: the raw dashboard protocol a person or the sim's fault injection
  uses: one TCP connection to host:29999, read the banner, then one line sent and one line read
  per command. `dashboard_one` is the one-command form; `dashboard_lines` keeps the banner and
  the line endings, for tests of the protocol itself.
- `hang_guard(seconds)`: faulthandler's C-level timer (needs no GIL, so it fires even when a
  client call blocks in C): a test still running after `seconds` s dumps every thread's
  traceback to HANG_DUMP and exits the process instead of hanging the session.
"""
from __future__ import annotations

import faulthandler
import os
import socket
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager, suppress

DASHBOARD_PORT = 29999
CONNECT_TIMEOUT_S = 5.0            # connect and per-read timeout of a dashboard socket, s
HANG_DUMP = os.path.join(tempfile.gettempdir(), "caliper-hang-guard.txt")   # hang_guard's tracebacks


def dashboard_lines(host: str, *commands: str) -> list[str]:
    """[banner, answer1, ...] exactly as read (line endings kept), all over one connection."""
    with socket.create_connection((host, DASHBOARD_PORT), timeout=CONNECT_TIMEOUT_S) as s:
        f = s.makefile("rw", newline="\n")
        lines = [f.readline()]
        for cmd in commands:
            f.write(cmd + "\n")
            f.flush()
            lines.append(f.readline())
    return lines


def dashboard(host: str, *commands: str) -> list[str]:
    """Send `commands` in order over one dashboard connection; returns their answers, stripped."""
    return [line.strip() for line in dashboard_lines(host, *commands)[1:]]


def dashboard_one(host: str, command: str) -> str:
    """One dashboard command; returns its answer, stripped."""
    return dashboard(host, command)[0]


@contextmanager
def hang_guard(seconds: float) -> Iterator[None]:
    """Dump all tracebacks and exit the process if the body is still running after `seconds` s.
    The dump goes to HANG_DUMP (pytest's capture owns stderr's descriptor, and the exit skips the
    report that would show it; .ci/run prints the file when the suite fails)."""
    if not seconds > 0:
        raise ValueError(f"hang_guard needs a positive timeout in seconds, got {seconds!r}")
    dump = open(HANG_DUMP, "w")
    dump.write(f"hang_guard: {os.environ.get('PYTEST_CURRENT_TEST', '?')} still running after {seconds:g} s\n")
    dump.flush()
    faulthandler.dump_traceback_later(seconds, exit=True, file=dump)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()
        dump.close()
        with suppress(FileNotFoundError):
            os.unlink(HANG_DUMP)


@contextmanager
def relaunching_controller(host: str, extra_args: list[str]) -> Iterator:
    """The body of a module-scoped controller fixture: yields `ensure()`, which returns the
    running loopback controller on `host`, first (re)launching it when it is not running (a test
    may kill it); the controller is stopped at the end."""
    from sim.ur_controller import launch

    holder = {"proc": None}

    def ensure():
        if holder["proc"] is None or not holder["proc"].alive():
            if holder["proc"] is not None:
                holder["proc"].stop()
            holder["proc"] = launch(host, idle_timeout_s=120.0, extra_args=list(extra_args))
        return holder["proc"]

    try:
        yield ensure
    finally:
        if holder["proc"] is not None:
            holder["proc"].stop()


@contextmanager
def controller_log_on_failure(proc) -> Iterator[None]:
    """Print what the controller logged during the body (pytest shows it only when the test
    fails): the controller's side of a flaky failure, e.g. why its program ended."""
    start = len(proc.log_text())
    try:
        yield
    finally:
        print(f"--- loopback controller log during this test ---\n{proc.log_text()[start:][-6000:]}")
