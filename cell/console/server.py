"""`Console`: the operator's browser console of one `caliper-cell run` / `sim` (`--console`), as the
cell's process holds it: the run's operator controls, the link, and the console's own process.

The web server and all its work run in a process of their own (cell/console/process.py:
Starlette + uvicorn; Starlette is a small, well-kept ASGI toolkit with WebSockets, static files
and a test client built in, no template engine, ORM or build step we would not use, and uvicorn
its reference server). The cell's process keeps only the link (cell/console/link.py): the
runner's observer writes small events to a pipe without waiting, and one thread, blocked in
os.read while idle, answers the console's requests; the controls (cell/console/controls.py)
decide every operator request here, against the transition table. So the console's threads
never take the cell's interpreter lock from the runner or the arm's streaming thread.

The console's process ends with the cell: closing the link ends it, and so does the cell's
process ending any other way (its end of the pipe closes). If it dies first the cell goes on
and says so once.

It listens on 127.0.0.1 by default. `host` other than a loopback address exposes it on the
cell's network: a fresh token is drawn (printed by the command at start) that every control
must carry; without it the page is read-only.
"""
from __future__ import annotations

import ipaddress
import json
import os
import pickle
import secrets
import subprocess
import sys
from typing import Callable

from cell.console import wire
from cell.console.controls import ConsoleControls
from cell.console.link import CellLink
from cell.console.options import DEFAULT_HOST, DEFAULT_PORT, ConsoleStartError

START_TIMEOUT_S = 30.0        # the console's process imports the web stack and listens
STOP_TIMEOUT_S = 5.0


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Console:
    """The console of one run: `controls` (the operator's requests, decided here), `link` (to the
    console's process, once started). `info`: fixed facts shown on the page; `log`: where the
    console's notices go (e.g. that its process has gone)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, info: dict | None = None,
                 token: str | None = None, log: Callable[[str], None] = print):
        self.host, self.exposed = host, not is_loopback(host)
        self.token = (token or secrets.token_urlsafe(18)) if self.exposed else None
        self.controls = ConsoleControls()
        self.info = dict(info or {}, exposed=self.exposed, token_required=self.exposed)
        self.log = log
        self._port = port
        self.process: subprocess.Popen | None = None
        self.link: CellLink | None = None

    def start(self) -> "Console":
        """Start the console's process and wait until it listens (raises ConsoleStartError with the cause)."""
        events_r, events_w = os.pipe()
        requests_r, requests_w = os.pipe()
        replies_r, replies_w = os.pipe()
        theirs, ours = (events_r, requests_w, replies_r), (events_w, requests_r, replies_w)
        try:
            self.process = subprocess.Popen([sys.executable, "-m", "cell.console.process", *map(str, theirs)],
                                            pass_fds=theirs, stdin=subprocess.DEVNULL)
        except OSError as err:
            for fd in ours:
                os.close(fd)
            raise ConsoleStartError(f"the console's process could not start ({err})") from err
        finally:
            for fd in theirs:
                os.close(fd)
        settings = {"host": self.host, "port": self._port, "token": self.token, "exposed": self.exposed,
                    "info": self.info}
        try:
            wire.send(events_w, pickle.dumps(settings))
            answer = json.loads(wire.recv(requests_r)) if wire.readable(requests_r, START_TIMEOUT_S) else None
        except (OSError, TypeError, ValueError) as err:          # TypeError: the process ended (no frame)
            answer = {"op": "failed", "why": f"the console's process ended ({err})"}
        if answer is None or answer.get("op") != "listening":
            why = (f"it did not start listening within {START_TIMEOUT_S:g} s" if answer is None
                   else answer.get("why", "no reason given"))
            for fd in ours:
                os.close(fd)
            self._end_process()
            raise ConsoleStartError(f"the console cannot listen on {self.host}:{self._port}: {why}; is the port "
                                    "taken (choose another with --port) or the address not this machine's?")
        self._port = int(answer["port"])
        self.link = CellLink(events_w, requests_r, replies_w, self.controls, log=self.log).start()
        self.link.controls_changed()                   # the page's buttons before the runner's first state
        return self

    def attach(self, runner) -> None:
        """Watch and steer `runner` (cell.cycle.CellRunner): its observers and its controls; the
        decisions' rows are judged by its recognizer and, in simulation, its truth."""
        runner.observers += [self.controls.observe, self.link.observe]
        runner.controls = self.controls
        self.controls.arm = runner.dev.arm
        self.link.recognizer, self.link.truth = runner.dev.recognizer, runner.dev.truth

    def show_live(self, world, camera: str | None = None) -> None:
        """Show `world` (sim.world.SimWorld) from `camera` (None: the wrist camera) on the page's
        live view; a later call shows another world instead."""
        self.link.show(world, camera)

    @property
    def port(self) -> int:
        """The port it listens on (the one asked for, or, after start, the one the system gave for 0)."""
        return self._port

    @property
    def url(self) -> str:
        shown = "127.0.0.1" if self.host in ("0.0.0.0", "::") else self.host
        return f"http://{shown}:{self.port}/"

    def banner(self) -> str:
        """The lines the command prints at start: where the page is and, exposed, the token."""
        if not self.exposed:
            return f"operator console: {self.url} (this computer only; press Start there to begin)"
        return (f"operator console: {self.url} (exposed on the network: read-only without the token)\n"
                f"console token for the controls: {self.token}  (or open {self.url}#token={self.token})")

    def close(self) -> None:
        """End the link (the console's process then exits) and wait for the process."""
        if self.link is not None:
            self.link.close()
        self._end_process()
        if self.link is not None:
            self.link.join(STOP_TIMEOUT_S)

    def _end_process(self) -> None:
        if self.process is None:
            return
        try:
            self.process.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.terminate()
            try:
                self.process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
