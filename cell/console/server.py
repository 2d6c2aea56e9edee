"""`Console`: the operator's browser console of one `caliper-cell run` / `sim` (`--console`).

Starlette + uvicorn: Starlette is a small, well-kept ASGI toolkit with WebSockets, static files
and a test client built in (no template engine, ORM or build step we would not use), and uvicorn
its reference server; both run on one background thread with their own event loop, so the cell's
threads only ever call `ConsoleHub.observe` (a lock and a wake-up) and the controls' flags.

It listens on 127.0.0.1 by default. `host` other than a loopback address exposes it on the
cell's network: a fresh token is drawn (printed by the command at start) that every control
must carry; without it the page is read-only.
"""
from __future__ import annotations

import ipaddress
import secrets
import socket
import threading
import time

from cell.console.app import Guard, create_app
from cell.console.controls import ConsoleControls
from cell.console.hub import ConsoleHub
from cell.console.options import DEFAULT_HOST, DEFAULT_PORT, ConsoleStartError
START_TIMEOUT_S = 10.0


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Console:
    """The console's hub, controls and server for one run. `arm`: the run's arm (paused and stopped
    through its thread-safe flags, motion.arm.PausableArm); `truth`: the simulation's ground truth
    (true classes on the page) or None; `info`: fixed facts shown on the page."""

    def __init__(self, arm=None, recognizer=None, truth=None, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 info: dict | None = None, token: str | None = None):
        self.host, self.exposed = host, not is_loopback(host)
        self.token = (token or secrets.token_urlsafe(18)) if self.exposed else None
        self.controls = ConsoleControls(arm)
        self.hub = ConsoleHub(recognizer, truth, status=self.controls.status,
                              info=dict(info or {}, exposed=self.exposed, token_required=self.exposed))
        self.controls.on_change = self.hub.changed
        self._port = port
        self._server = None
        self._thread: threading.Thread | None = None
        self.live = None

    def attach(self, runner) -> None:
        """Watch and steer `runner` (cell.cycle.CellRunner): its observers and its controls."""
        runner.observers += [self.controls.observe, self.hub.observe]
        runner.controls = self.controls
        self.controls.arm = runner.dev.arm

    def show_live(self, view) -> None:
        """Start a live view (cell.console.live.SimLiveView) publishing to this console's hub."""
        self.live = view.start()

    def start(self) -> "Console":
        """Listen (raises ConsoleStartError with the cause); returns once the server accepts."""
        import uvicorn

        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host, self._port))
        except OSError as err:
            sock.close()
            raise ConsoleStartError(f"the console cannot listen on {self.host}:{self._port}: {err}; is the port "
                                    "taken (choose another with --port) or the address not this machine's?") from err
        self._port = int(sock.getsockname()[1])
        guard = Guard(self.token, None if self.host in ("0.0.0.0", "::") else frozenset(self._hosts()))
        app = create_app(self.hub, self.controls.request, guard)
        config = uvicorn.Config(app, host=self.host, port=self._port, log_level="warning", lifespan="off",
                                access_log=False, ws_max_queue=4)
        self._server = uvicorn.Server(config)
        failure: list[BaseException] = []

        def serve() -> None:
            try:
                self._server.run(sockets=[sock])
            except BaseException as err:  # noqa: BLE001 - uvicorn exits (SystemExit) when it cannot bind
                failure.append(err)

        self._thread = threading.Thread(target=serve, name="console:server", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self._server.started:
            if failure or not self._thread.is_alive():
                raise ConsoleStartError(f"the console could not listen on {self.host}:{self._port} "
                                        f"({failure[0] if failure else 'the server exited'}); is the port taken? "
                                        "choose another with --port")
            if time.monotonic() > deadline:
                raise ConsoleStartError(f"the console did not start listening on {self.host}:{self._port} "
                                        f"within {START_TIMEOUT_S:g} s")
            time.sleep(0.02)
        return self

    def _hosts(self) -> set[str]:
        names = {self.host, "localhost", "127.0.0.1"} if not self.exposed else {self.host}
        return {f"{n}:{self.port}" for n in names} | ({f"[{self.host}]:{self.port}"} if ":" in self.host else set())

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
        """Stop the live view, the hub's worker and the server."""
        if self.live is not None:
            self.live.stop()
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.hub.close()
