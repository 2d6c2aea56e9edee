"""The cell's end of the link to the console's process (cell/console/process.py): all the console
ever does in the cell's process.

- `observe`, a CellRunner observer on the runner's thread: each transition, cycle row, fault and
  "a decision is ready" becomes one small event frame, written without waiting
  (wire.try_send). While the console's process is behind (its pipe full) the frames wait here,
  in order, and go out as it reads (the link's thread sends them); past `PENDING_EVENTS` the
  oldest are dropped (`dropped` counts them). A decision's capture is only referenced (frames are not changed after
  capture); the newest replaces an older one the console has not fetched yet.
- one thread (`console:link`), blocked (in select / os.read, the interpreter lock released) on
  the console's requests and, while events wait, on the console's reading them, answering each:
  "control" (start, pause, resume, stop, recovered: ConsoleControls.request decides, through
  cell.states.operator_refusal) with accepted or refused and why; "decision" with the newest
  decision's DecisionView; "joints" with the shown scene's joint positions, for the live view;
  "scene" with the shown scene's WorldSpec.

A console process that has gone (crashed, killed) never stops the cell: the next write finds the
pipe broken, the link says so once through `log` and drops everything after.
"""
from __future__ import annotations

import collections
import json
import os
import pickle
import select
import threading
import time
from typing import Callable

from cell.console import wire
from cell.console.controls import ConsoleControls
from cell.console.decision import decision_view

PENDING_EVENTS = 1000          # events kept while the console's process is behind (a few minutes of a run)
RECHECK_S = 1.0               # how often the link's thread looks for events waiting to go out (s)
MAX_TEXT = 1000                # characters of a fault's reason in an event (the record keeps all of it)


class CellLink:
    """The link over three pipe file descriptors: `events_fd` (written here, made non-blocking),
    `requests_fd` (read by the link's thread), `replies_fd` (written by it). `controls`: the run's
    operator controls (their changes are sent too); `log` says (once) that the console has gone."""

    def __init__(self, events_fd: int, requests_fd: int, replies_fd: int, controls: ConsoleControls,
                 log: Callable[[str], None] = print):
        self._events_fd, self._requests_fd, self._replies_fd = events_fd, requests_fd, replies_fd
        os.set_blocking(events_fd, False)
        wire.enlarge(replies_fd)
        self.controls, self.log = controls, log
        controls.on_change = self.controls_changed
        self.recognizer = self.truth = None       # what the decisions' rows are judged by (attach)
        self.dropped = 0                           # events dropped while the console was far behind
        self._lock = threading.Lock()
        self._pending: collections.deque[bytes] = collections.deque()
        self._gone = self._closing = False
        self._decision: tuple[dict, float] | None = None
        self._world, self._camera, self._scene = None, None, 0
        self._thread = threading.Thread(target=self._serve, name="console:link", daemon=True)

    def start(self) -> "CellLink":
        self._thread.start()
        return self

    @property
    def alive(self) -> bool:
        """False once the console's process has gone (or the link was closed)."""
        with self._lock:
            return not (self._gone or self._closing)

    # ------------------------------------------------------------------ the runner's thread
    def observe(self, kind: str, payload: dict) -> None:
        """CellRunner observer (cell.cycle.CellRunner._notify): one small event, never a wait."""
        at = time.time()
        if kind == "state":
            event = {"kind": "state", "state": payload["state"], "previous": payload["previous"],
                     "event": payload["event"], "at": at, "controls": self.controls.status()}
        elif kind == "decision":
            with self._lock:
                self._decision = (payload, at)
            event = {"kind": "decision", "cycle": payload["cycle"], "state": payload["state"], "at": at}
        elif kind == "cycle":
            event = {"kind": "cycle", "row": table_row(payload["record"])}
        elif kind == "fault":
            event = {"kind": "fault", "cycle": payload["cycle"], "why": str(payload["why"])[:MAX_TEXT], "at": at}
        else:
            return
        self._send(event)

    def controls_changed(self) -> None:
        """ConsoleControls.on_change: the page's buttons follow what the controls allow now."""
        self._send({"kind": "controls", "controls": self.controls.status()})

    def show(self, world, camera: str | None = None) -> None:
        """Show `world` (sim.world.SimWorld) on the console's live view from `camera` (None: the
        wrist camera); its joint positions are read when the console asks (a copy, never a call
        into the runner's physics)."""
        with self._lock:
            self._world, self._camera, self._scene = world, camera, self._scene + 1
            scene = self._scene
        self._send({"kind": "scene", "scene": scene})

    def _send(self, event: dict) -> None:
        frame = pickle.dumps(event, protocol=pickle.HIGHEST_PROTOCOL)
        with self._lock:
            if self._gone or self._closing:
                return
            if len(frame) > wire.MAX_EVENT_BYTES:      # cannot be written atomically: never sent
                self.dropped += 1
                self.log(f"operator console: a {event['kind']!r} event of {len(frame)} bytes is over the link's "
                         f"{wire.MAX_EVENT_BYTES}; not sent")
                return
            if len(self._pending) >= PENDING_EVENTS:
                self._pending.popleft()
                self.dropped += 1
            self._pending.append(frame)
            self._flush()

    def _flush(self) -> None:
        """Write what waits, in order, until the pipe is full (under the lock)."""
        try:
            while self._pending and wire.try_send(self._events_fd, self._pending[0]):
                self._pending.popleft()
        except OSError as err:                        # BrokenPipeError: the console's process has gone
            self._lost(f"{type(err).__name__}: {err}")

    def _lost(self, why: str) -> None:
        """The console's process has gone (under the lock): say so once, keep nothing."""
        if not (self._gone or self._closing):
            self.log(f"operator console: its process has gone ({why}); the cell goes on without it (a cell "
                     "waiting for the console's Start, Resume or Recovery done keeps waiting: Ctrl-C stops it)")
        self._gone = True
        self._pending.clear()
        self._decision = self._world = None

    # ------------------------------------------------------------------ the link's thread
    def _serve(self) -> None:
        try:
            while True:
                with self._lock:
                    behind = bool(self._pending)
                # blocked here (the interpreter lock released) until a request comes or, while events
                # wait, the console has read some; a look every RECHECK_S for events that began waiting since
                ready, writable, _ = select.select([self._requests_fd], [self._events_fd] if behind else [], [],
                                                   RECHECK_S)
                if writable:
                    with self._lock:
                        if not (self._gone or self._closing):
                            self._flush()
                if not ready:
                    continue
                frame = wire.recv(self._requests_fd)
                if frame is None:
                    with self._lock:
                        self._lost("its end of the link closed")
                    return
                request = json.loads(frame)
                reply = dict(self._answer(request), id=request.get("id"))
                wire.send(self._replies_fd, pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL))
        except (OSError, ValueError) as err:              # a broken pipe, or a request that is not JSON
            with self._lock:
                self._lost(f"{type(err).__name__}: {err}")
        finally:
            for fd in (self._requests_fd, self._replies_fd):
                os.close(fd)

    def _answer(self, request: dict) -> dict:
        op = request.get("op")
        if op == "control":
            event = request.get("event")
            return self.controls.request(event if isinstance(event, str) else repr(event)).to_dict()
        if op == "decision":
            with self._lock:
                newest, self._decision = self._decision, None
            return {"view": decision_view(*newest, self.recognizer, self.truth) if newest is not None else None}
        if op == "joints":
            with self._lock:
                world, scene = self._world, self._scene
            return {"scene": scene, "qpos": world.data.qpos.copy() if world is not None else None}
        if op == "scene":
            with self._lock:
                world, camera, scene = self._world, self._camera, self._scene
            return {"scene": scene, "spec": world.spec if world is not None else None, "camera": camera}
        return {"error": f"no request {op!r}; the link answers control, decision, joints and scene"}

    def close(self) -> None:
        """End the link: the console's process reads the end of its events and exits; the link's
        thread ends when that process's end closes."""
        with self._lock:
            if self._closing:
                return
            self._closing = True
            self._pending.clear()
        os.close(self._events_fd)

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)


def table_row(record: dict) -> dict:
    """A cycle record (cell.cycle) as one row of the page's cycle table (cell.records.summary_table's columns)."""
    return {"cycle": record["cycle"], "target": record.get("target_class"), "true": record.get("true_class"),
            "outcome": record["outcome"], "pointing_error_mm": record.get("pointing_error_mm"),
            "motion_s": record.get("motion_time_s"), "compute_s": record.get("compute_time_s"),
            "second_look": record.get("second_look", False)}
