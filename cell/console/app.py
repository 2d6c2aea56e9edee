"""The console's web application (Starlette, served by uvicorn in the console's process:
cell/console/process.py).

Routes: `/` the page and `/static/*` its plain HTML/JS/CSS (package data, no build step);
`GET /api/state` the page's state as JSON; `GET /api/image/{live|decision}` the newest JPEG of a
channel; `POST /api/control/{event}` one operator request (start, pause, resume, stop,
recovered), sent to the cell, whose controls decide it against the transition table, answered
200 when accepted and 409 with the state machine's reason when refused;
`/ws` the pushed updates: a text message with the state (JSON, `"type": "state"`) whenever it
changes, a binary message per new image (one byte: the channel's index in hub.CHANNELS, then
the JPEG). Each connection sends only the newest state and image of each channel, so a slow
browser skips frames and nothing queues behind it.

Security (`Guard`): every request's Host must be one this server is reached by when it listens
on the loopback only (no DNS-rebinding page can talk to it); a control and the WebSocket are
refused when their Origin is another site's; a control must be JSON (a cross-site form cannot
send it without a preflight this server never answers) and, when the console is exposed
(`--console-host`), carry the run's token in the `X-Console-Token` header (never a cookie: a
browser sends no header cross-site by itself). Without the token the page is read-only.
"""
from __future__ import annotations

import asyncio
import hmac
import json
from dataclasses import dataclass
from importlib import resources
from typing import Callable

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from cell.console.hub import CHANNELS, ConsoleHub
from cell.states import OPERATOR_EVENTS

TOKEN_HEADER = "X-Console-Token"
STATIC_DIR = resources.files("cell.console") / "static"
HEARTBEAT_S = 1.0         # a state message at least this often, so the page sees the link is alive


@dataclass(frozen=True)
class Guard:
    """Who may do what. `token`: needed for every control (None: no token, the console listens on
    the loopback only); `hosts`: the Host headers accepted (None: any, for a console exposed on
    all interfaces, whose controls the token guards)."""

    token: str | None
    hosts: frozenset[str] | None

    def host_refusal(self, host: str | None) -> str:
        if self.hosts is None or (host or "") in self.hosts:
            return ""
        return f"Host {host!r} is not this console's address ({', '.join(sorted(self.hosts))})"

    @staticmethod
    def origin_refusal(origin: str | None, host: str | None) -> str:
        """'' for a same-origin request or one with no Origin (not a browser's cross-site request)."""
        if origin is None or origin in (f"http://{host}", f"https://{host}"):
            return ""
        return f"cross-site request refused: Origin {origin!r} is not this console (http://{host})"

    def control_refusal(self, request: Request) -> tuple[int, str]:
        """(HTTP status, reason) for a control this guard refuses, (0, '') for one it lets through."""
        headers = request.headers
        why = self.host_refusal(headers.get("host")) or self.origin_refusal(headers.get("origin"),
                                                                               headers.get("host"))
        if why:
            return 403, why
        if headers.get("content-type", "").split(";")[0].strip() != "application/json":
            return 415, "a control is a JSON POST (Content-Type: application/json)"
        if self.token is not None:
            given = headers.get(TOKEN_HEADER.lower())
            if given is None:
                return 401, (f"this console is exposed on the network: controls need the token printed when the "
                             f"cell started, in the {TOKEN_HEADER} header (enter it on the page)")
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                return 403, "wrong console token (see the line printed when the cell started)"
        return 0, ""


def create_app(hub: ConsoleHub, request: Callable[[str], dict], guard: Guard) -> Starlette:
    """The console app over `hub` (what is shown) and `request` (cell.console.client.CellClient.
    control: event -> the cell's {"event", "accepted", "reason"}; it waits for the cell, so it runs
    on a worker thread, never on the event loop), guarded by `guard`."""

    def refuse_host(req: Request) -> Response | None:
        why = guard.host_refusal(req.headers.get("host"))
        return JSONResponse({"accepted": False, "reason": why}, status_code=403) if why else None

    async def index(req: Request) -> Response:
        return refuse_host(req) or FileResponse(str(STATIC_DIR / "index.html"), headers={"Cache-Control": "no-store"})

    async def state(req: Request) -> Response:
        return refuse_host(req) or JSONResponse(hub.snapshot())

    async def image(req: Request) -> Response:
        bad = refuse_host(req)
        if bad:
            return bad
        channel = req.path_params["channel"]
        if channel not in CHANNELS:
            return JSONResponse({"reason": f"no image channel {channel!r}; channels: {', '.join(CHANNELS)}"},
                                status_code=404)
        im = hub.image(channel)
        if im is None:
            return JSONResponse({"reason": f"no {channel} image yet"}, status_code=404)
        return Response(im.jpeg, media_type="image/jpeg", headers={"Cache-Control": "no-store",
                                                                     "X-Image-Seq": str(im.seq)})

    async def control(req: Request) -> Response:
        event = req.path_params["event"]
        status, why = guard.control_refusal(req)
        if status:
            return JSONResponse({"event": event, "accepted": False, "reason": why}, status_code=status)
        if event not in OPERATOR_EVENTS:
            return JSONResponse({"event": event, "accepted": False,
                                 "reason": f"no control {event!r}; the controls are {', '.join(OPERATOR_EVENTS)}"},
                                status_code=404)
        reply = await run_in_threadpool(request, event)
        return JSONResponse(reply, status_code=200 if reply["accepted"] else 409)

    async def stream(ws: WebSocket) -> None:
        host = ws.headers.get("host")
        if guard.host_refusal(host) or guard.origin_refusal(ws.headers.get("origin"), host):
            await ws.close(code=1008)
            return
        await ws.accept()
        woken = asyncio.Event()
        hub.subscribe(asyncio.get_running_loop(), woken)
        closed = asyncio.create_task(_until_closed(ws))
        sent_version, sent_seq = -1, dict.fromkeys(CHANNELS, 0)
        try:
            while not closed.done():
                woken.clear()
                version = hub.version
                if version != sent_version:
                    await ws.send_text(json.dumps({"type": "state", **hub.snapshot()}))
                    sent_version = version
                for k, channel in enumerate(CHANNELS):
                    im = hub.image(channel)
                    if im is not None and im.seq != sent_seq[channel]:
                        await ws.send_bytes(bytes([k]) + im.jpeg)
                        sent_seq[channel] = im.seq
                try:
                    await asyncio.wait_for(woken.wait(), HEARTBEAT_S)
                except asyncio.TimeoutError:
                    sent_version = -1          # a heartbeat: send the state again
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass                               # the browser went away: nothing to clean but ours
        finally:
            hub.unsubscribe(woken)
            closed.cancel()

    return Starlette(routes=[
        Route("/", index), Route("/api/state", state), Route("/api/image/{channel}", image),
        Route("/api/control/{event}", control, methods=["POST"]), WebSocketRoute("/ws", stream),
        Mount("/static", StaticFiles(directory=str(STATIC_DIR)), name="static"),
    ])


async def _until_closed(ws: WebSocket) -> None:
    """Read (and ignore) what the browser sends until it disconnects: the page only listens."""
    try:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                return
    except (WebSocketDisconnect, RuntimeError):
        return
