"""The console's process: everything the operator console does but the cell's link
(cell/console/server.py starts it, link.py is the cell's end).

Here run the web server (Starlette + uvicorn, on a thread with its own event loop), the hub with
its decision drawing and JPEG encoding, the live view's relay and its render process, and the
WebSocket fan-out. The main thread reads the cell's events and hands them to the hub; the end of
those events (the cell closed the link, or its process ended in any way) ends this process.
Ctrl-C in the terminal is the cell's to handle (it stops the arm first): this process ignores it
and ends after the cell. It runs at `CONSOLE_NICE` (its little work: the pushes, JSON, drawing
a decision), its live view's render process, the heavy part, below every ordinary process
(live.py).

Started as `python -m cell.console.process EVENTS REQUESTS REPLIES` with the three pipes' file
descriptors (this process's ends); the settings (host, port, token, page facts) come as the first
event, never on the command line (where the token would show in the process list). Its first
request to the cell says whether it listens: {"op": "listening", "port": p} or
{"op": "failed", "why": ...}.
"""
from __future__ import annotations

import json
import os
import pickle
import signal
import socket
import sys
import threading
import time

from cell.console import wire
from cell.console.app import Guard, create_app
from cell.console.client import CellClient
from cell.console.hub import ConsoleHub
from cell.console.live import LiveView

CONSOLE_NICE = 10          # Linux nice increment: the cell's threads (nice 0) preempt this process at once
SERVER_STOP_S = 5.0


def serve(events_fd: int, requests_fd: int, replies_fd: int) -> int:
    """Run the console until the cell's events end; the exit status (0, or 2 when it could not listen)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.nice(CONSOLE_NICE)
    frame = wire.recv(events_fd)
    if frame is None:                                 # the cell ended before it said how to listen
        return 1
    settings = pickle.loads(frame)
    client = CellClient(events_fd, requests_fd, replies_fd)
    try:
        sock = _listen(settings["host"], settings["port"])
    except OSError as err:
        wire.send(requests_fd, json.dumps({"op": "failed", "why": str(err)}).encode())
        return 2
    import uvicorn

    port = int(sock.getsockname()[1])
    hub = ConsoleHub(fetch_decision=lambda: client.call("decision")["view"], info=settings["info"])
    host = settings["host"]
    hosts = None if host in ("0.0.0.0", "::") else frozenset(_hosts(host, port, settings["exposed"]))
    app = create_app(hub, client.control, Guard(settings["token"], hosts))
    server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning", lifespan="off",
                                           access_log=False, ws_max_queue=4))
    failure: list[BaseException] = []

    def run() -> None:
        try:
            server.run(sockets=[sock])
        except BaseException as err:  # noqa: BLE001 - uvicorn exits (SystemExit) when it cannot serve
            failure.append(err)

    thread = threading.Thread(target=run, name="console:server", daemon=True)
    thread.start()
    while not server.started:
        if failure or not thread.is_alive():
            why = f"the web server exited ({failure[0] if failure else 'no reason given'})"
            wire.send(requests_fd, json.dumps({"op": "failed", "why": why}).encode())
            return 2
        time.sleep(0.02)
    live = LiveView(hub, client).start()
    wire.send(requests_fd, json.dumps({"op": "listening", "port": port}).encode())
    try:
        client.read_events(hub.observe)               # until the cell's end closes
    finally:
        live.stop()
        server.should_exit = True
        thread.join(SERVER_STOP_S)
        hub.close()
        client.close()
    return 0


def _listen(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


def _hosts(host: str, port: int, exposed: bool) -> set[str]:
    """The Host headers a console listening on `host`:`port` is reached by."""
    names = {host} if exposed else {host, "localhost", "127.0.0.1"}
    return {f"{n}:{port}" for n in names} | ({f"[{host}]:{port}"} if ":" in host else set())


if __name__ == "__main__":
    sys.exit(serve(*(int(fd) for fd in sys.argv[1:4])))
