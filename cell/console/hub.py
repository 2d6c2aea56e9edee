"""What the console shows, gathered from the runner without ever holding it up.

`ConsoleHub.observe` is a CellRunner observer: on the runner's thread it only copies small facts
under a lock (the state, the transition, a cycle's table row, a fault) or keeps a reference to a
decision's frame, and wakes the pushers; it never renders, encodes or sends. The decision image
(the capture with every recognition drawn, as the run's saved captures are) is drawn and
JPEG-encoded on the hub's own worker thread, the live camera by `LiveView`s on theirs. The web
side (cell/console/app.py) waits on `changed` and always sends the newest state and the newest
image of each channel, dropping older ones, so a slow or vanished browser only ever misses
frames: nothing queues up behind it.

Frames: images are RGB uint8 (H, W, 3) in, JPEG bytes out; times are wall-clock (time.time(), s).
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

from cell.annotation import annotate, size_line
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
    """The console's picture of the run. `recognizer` names the class profiles the sizes are
    judged against; `truth` (simulation only: cell.cycle.SimTruth) names the true class under each
    recognition; `status` (e.g. ConsoleControls.status) adds the operator controls' state."""

    def __init__(self, recognizer=None, truth=None, status: Callable[[], dict] | None = None,
                 info: dict | None = None):
        self.recognizer, self.truth, self._status = recognizer, truth, status or (lambda: {})
        self.info = dict(info or {})          # fixed facts for the page (command, arm, exposed...)
        self._lock = threading.Lock()
        self._version = 0
        self._state = {"state": State.INIT.value, "since": time.time(), "cycle": 1}
        self._transitions: collections.deque = collections.deque(maxlen=LAST_TRANSITIONS)
        self._table: list[dict] = []
        self._faults: list[dict] = []
        self._recognitions: list[dict] = []
        self._images: dict[str, Image] = {}
        self._decision: dict | None = None          # the newest decision, not yet drawn
        self._decision_ready = threading.Event()
        self._closed = threading.Event()
        self._waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Event]] = []
        self._worker = threading.Thread(target=self._draw_decisions, name="console:decision", daemon=True)
        self._worker.start()

    # ------------------------------------------------------------------ runner thread: cheap only
    def observe(self, kind: str, payload: dict) -> None:
        """CellRunner observer (see cell.cycle.CellRunner._notify)."""
        now = time.time()
        with self._lock:
            if kind == "state":
                self._state = {"state": payload["state"], "since": now, "cycle": self._state["cycle"]}
                if payload["previous"] is not None:
                    self._transitions.append({"from": payload["previous"], "event": payload["event"],
                                              "to": payload["state"], "at": now})
            elif kind == "decision":
                self._decision = dict(payload, t=now)
                self._state["cycle"] = payload["cycle"]
                self._decision_ready.set()
            elif kind == "cycle":
                self._table.append(_table_row(payload["record"]))
                self._state["cycle"] = payload["record"]["cycle"] + 1
            elif kind == "fault":
                self._faults.append({"cycle": payload["cycle"], "why": payload["why"], "at": now})
        self.changed()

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
        """A new image of `channel` (BGR uint8, seen at wall time t, s); encoded here (the
        publisher's thread, never the runner's)."""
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
        paused = " PAUSED" if self._status().get("paused") else ""
        with self._lock:
            return f"{self._state['state']}{paused}  cycle {self._state['cycle']}"

    def snapshot(self) -> dict:
        """The page's whole state as JSON-able data (the newest images by number only)."""
        status = self._status()
        with self._lock:
            return {
                "version": self._version, "t": time.time(), **self._state,
                "states": [s.value for s in State],
                "next": {e: s.value for e, s in TRANSITIONS[State(self._state["state"])].items()},
                "transitions": list(self._transitions), "table": list(self._table),
                "faults": list(self._faults), "recognitions": list(self._recognitions),
                "images": {c: {"seq": im.seq, "t": im.t, "width": im.width, "height": im.height}
                           for c, im in self._images.items()},
                "controls": status, **self.info,
            }

    # ------------------------------------------------------------------ the decision worker
    def _draw_decisions(self) -> None:
        while not self._closed.is_set():
            if not self._decision_ready.wait(0.2):
                continue
            with self._lock:
                decision, self._decision = self._decision, None
                self._decision_ready.clear()
            if decision is None or decision["frame"] is None:
                continue
            rows = self._recognition_rows(decision)
            img = annotate(decision["frame"].rgb, decision["judgements"], decision["highlight"], decision["mark"],
                           role=decision["role"])
            with self._lock:
                self._recognitions = rows
            self.publish("decision", img, decision["t"])

    def _recognition_rows(self, decision: dict) -> list[dict]:
        """Each recognition of a decision as the page lists it: class, posterior, margin, sure or
        why not, the measured size against the class profile, whether size evidence was fused,
        the highlighted one, and in simulation the true class under its mask."""
        profiles = dict(zip(self.recognizer.class_names, self.recognizer.profiles)) if self.recognizer else {}
        rows = []
        for j in decision["judgements"]:
            rec = j.recognition
            true = None
            if self.truth is not None:
                found = self.truth.identify(decision["frame"], rec.mask)
                true = found[1] if found is not None else "(no part)"
            rows.append({"index": j.index, "class": rec.fine_class, "posterior": float(j.posterior),
                         "margin": float(j.fused_margin) if np.isfinite(j.fused_margin) else None, "sure": bool(j.sure), "why_not": j.why_not,
                         "size": size_line(rec, profiles.get(rec.fine_class)), "fused": bool(rec.fused),
                         "highlight": j.index == decision["highlight"], "role": decision["role"],
                         "true_class": true, "cycle": decision["cycle"], "state": decision["state"]})
        return rows

    def close(self) -> None:
        self._closed.set()
        self._worker.join(timeout=2.0)


def _table_row(record: dict) -> dict:
    """A cycle record (cell.cycle) as one row of the page's cycle table (cell.records.summary_table's columns)."""
    return {"cycle": record["cycle"], "target": record.get("target_class"), "true": record.get("true_class"),
            "outcome": record["outcome"], "pointing_error_mm": record.get("pointing_error_mm"),
            "motion_s": record.get("motion_time_s"), "compute_s": record.get("compute_time_s"),
            "second_look": record.get("second_look", False)}
