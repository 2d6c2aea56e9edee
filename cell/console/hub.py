"""What the console shows, in the console's process: the picture of the run that the cell's
events (cell/console/link.py) build, and the images.

`observe` takes each event (the state with the controls' status, a transition, a cycle's table
row, a fault, "a decision is ready") and wakes the pushers; a decision is fetched from the cell
(`fetch_decision`, cell.console.decision.DecisionView), drawn and JPEG-encoded on the hub's
worker thread, the live camera by live.LiveView on its own. The web side (cell/console/app.py)
waits on `changed` and always sends the newest state and the newest image of each channel,
dropping older ones, so a slow or vanished browser only ever misses frames: nothing queues up
behind it.

Frames: images are BGR uint8 (H, W, 3) in, JPEG bytes out; times are wall-clock (time.time(), s).
"""
from __future__ import annotations

import asyncio
import collections
import threading
import time
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from cell.console.client import CellGone
from cell.console.decision import DecisionView, draw
from cell.states import State, TRANSITIONS

JPEG_QUALITY = 80
LAST_TRANSITIONS = 30
CHANNELS = ("live", "decision")      # the image channels: the live camera, the last decision's capture


@dataclass(frozen=True)
class Image:
    """One encoded image of a channel: JPEG bytes, its number (per channel, from 1), the wall time
    its content was seen (s) and its size (px)."""

    channel: str
    jpeg: bytes
    seq: int
    t: float
    width: int
    height: int


def encode_jpeg(bgr: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """JPEG bytes of a BGR uint8 image."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError(f"JPEG encoding of a {bgr.shape} image failed")
    return buf.tobytes()


class ConsoleHub:
    """The console's picture of the run. `fetch_decision()` gives the cell's newest decision
    (DecisionView, or None when there is none it has not given yet); `info`: fixed facts for the
    page (command, arm, exposed...)."""

    def __init__(self, fetch_decision: Callable[[], DecisionView | None] | None = None, info: dict | None = None):
        self.info = dict(info or {})
        self._fetch = fetch_decision or (lambda: None)
        self._lock = threading.Lock()
        self._version = 0
        self._state = {"state": State.INIT.value, "since": time.time(), "cycle": 1}
        self._controls: dict = {}
        self._scene = 0
        self._transitions: collections.deque = collections.deque(maxlen=LAST_TRANSITIONS)
        self._table: list[dict] = []
        self._faults: list[dict] = []
        self._recognitions: list[dict] = []
        self._images: dict[str, Image] = {}
        self._decision_ready = threading.Event()
        self._closed = threading.Event()
        self._waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Event]] = []
        self._worker = threading.Thread(target=self._draw_decisions, name="console:decision", daemon=True)
        self._worker.start()

    # ------------------------------------------------------------------ the cell's events
    def observe(self, event: dict) -> None:
        """One event of the cell (cell.console.link.CellLink: kind state, decision, cycle, fault,
        controls or scene)."""
        kind = event["kind"]
        with self._lock:
            if kind == "state":
                self._state = {"state": event["state"], "since": event["at"], "cycle": self._state["cycle"]}
                self._controls = event["controls"]
                if event["previous"] is not None:
                    self._transitions.append({"from": event["previous"], "event": event["event"],
                                              "to": event["state"], "at": event["at"], "seen": time.time()})
            elif kind == "decision":
                self._state["cycle"] = event["cycle"]
                self._decision_ready.set()
            elif kind == "cycle":
                self._table.append(event["row"])
                self._state["cycle"] = event["row"]["cycle"] + 1
            elif kind == "fault":
                self._faults.append({"cycle": event["cycle"], "why": event["why"], "at": event["at"]})
            elif kind == "controls":
                self._controls = event["controls"]
            elif kind == "scene":
                self._scene = event["scene"]
        self.changed()

    @property
    def scene(self) -> int:
        """The number of the scene the cell shows on the live view (0: none, e.g. on hardware)."""
        with self._lock:
            return self._scene

    # ------------------------------------------------------------------ pushers
    def changed(self, state: bool = True) -> None:
        """Wake every waiting pusher (thread-safe, returns at once); `state`: the state changed
        (its version moves on), not only an image."""
        with self._lock:
            self._version += bool(state)
            waiters = list(self._waiters)
        for loop, event in waiters:
            try:
                loop.call_soon_threadsafe(event.set)
            except RuntimeError:            # that loop has closed: its pusher is gone
                pass

    def subscribe(self, loop: asyncio.AbstractEventLoop, event: asyncio.Event) -> None:
        with self._lock:
            self._waiters.append((loop, event))

    @property
    def watchers(self) -> int:
        """How many pages are connected now."""
        with self._lock:
            return len(self._waiters)

    def unsubscribe(self, event: asyncio.Event) -> None:
        with self._lock:
            self._waiters = [(lp, ev) for lp, ev in self._waiters if ev is not event]

    @property
    def version(self) -> int:
        """The state's version: it moves on with every change but a new image (those have their seq)."""
        with self._lock:
            return self._version

    def publish(self, channel: str, bgr: np.ndarray, t: float) -> None:
        """A new image of `channel` (BGR uint8, seen at wall time t, s), encoded here."""
        self.publish_jpeg(channel, encode_jpeg(bgr), t, bgr.shape[1], bgr.shape[0])

    def publish_jpeg(self, channel: str, jpeg: bytes, t: float, width: int, height: int) -> None:
        """A new, already encoded image of `channel` (seen at wall time t, s; width x height px)."""
        with self._lock:
            seq = self._images[channel].seq + 1 if channel in self._images else 1
            self._images[channel] = Image(channel, jpeg, seq, t, width, height)
        self.changed(state=channel == "decision")      # a decision comes with its recognitions' rows

    def image(self, channel: str) -> Image | None:
        with self._lock:
            return self._images.get(channel)

    def caption(self) -> str:
        """One line for a live image: the state, the cycle and whether the operator paused it."""
        with self._lock:
            paused = " PAUSED" if self._controls.get("paused") else ""
            return f"{self._state['state']}{paused}  cycle {self._state['cycle']}"

    def snapshot(self) -> dict:
        """The page's whole state as JSON-able data (the newest images by number only)."""
        with self._lock:
            return {
                "version": self._version, "t": time.time(), **self._state,
                "states": [s.value for s in State],
                "next": {e: s.value for e, s in TRANSITIONS[State(self._state["state"])].items()},
                "transitions": list(self._transitions), "table": list(self._table),
                "faults": list(self._faults), "recognitions": list(self._recognitions),
                "images": {c: {"seq": im.seq, "t": im.t, "width": im.width, "height": im.height}
                           for c, im in self._images.items()},
                "controls": dict(self._controls), **self.info,
            }

    # ------------------------------------------------------------------ the decision worker
    def _draw_decisions(self) -> None:
        while not self._closed.is_set():
            if not self._decision_ready.wait(0.2):
                continue
            self._decision_ready.clear()
            try:
                view = self._fetch()
            except CellGone:
                continue                          # the cell has gone: the process ends with its events
            if view is None:
                continue
            img = draw(view)
            with self._lock:
                self._recognitions = list(view.rows)
            self.publish("decision", img, view.at)

    def close(self) -> None:
        self._closed.set()
        self._worker.join(timeout=2.0)
