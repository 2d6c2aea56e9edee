"""The console process's end of the link to the cell (cell/console/link.py is the cell's end):
the cell's events, read on one thread and handed to the hub, and requests to the cell, one at a
time, each answered or given up on after `REPLY_TIMEOUT_S` (a late answer is recognised by its
number and skipped).
"""
from __future__ import annotations

import itertools
import json
import os
import pickle
import threading
import time
from typing import Callable

from cell.console import wire

REPLY_TIMEOUT_S = 5.0


class CellGone(RuntimeError):
    """The cell did not answer: its end of the link closed, or it took longer than the timeout."""


class CellClient:
    """Requests over `requests_fd` answered on `replies_fd`; events read from `events_fd`."""

    def __init__(self, events_fd: int, requests_fd: int, replies_fd: int):
        self.events_fd, self._requests_fd, self._replies_fd = events_fd, requests_fd, replies_fd
        self._lock = threading.Lock()
        self._ids = itertools.count(1)

    def call(self, op: str, timeout_s: float = REPLY_TIMEOUT_S, **fields) -> dict:
        """The cell's answer to request `op` with `fields` (JSON-able). Raises CellGone."""
        with self._lock:
            n = next(self._ids)
            try:
                wire.send(self._requests_fd, json.dumps({"id": n, "op": op, **fields}).encode())
                deadline = time.monotonic() + timeout_s
                while True:
                    if not wire.readable(self._replies_fd, deadline - time.monotonic()):
                        raise CellGone(f"the cell did not answer {op!r} within {timeout_s:g} s")
                    frame = wire.recv(self._replies_fd)
                    if frame is None:
                        raise CellGone("the cell's end of the link closed")
                    reply = pickle.loads(frame)
                    if reply.get("id") == n:
                        return reply
            except OSError as err:
                raise CellGone(f"the link to the cell broke ({err})") from err

    def control(self, event: str) -> dict:
        """The cell's answer to the operator's `event`: {"event", "accepted", "reason"}."""
        try:
            reply = self.call("control", event=event)
        except CellGone as err:
            return {"event": event, "accepted": False, "reason": str(err)}
        return {k: reply[k] for k in ("event", "accepted", "reason")}

    def read_events(self, handle: Callable[[dict], None]) -> None:
        """Hand each event of the cell to `handle` until the cell's end closes (then return)."""
        while True:
            frame = wire.recv(self.events_fd)
            if frame is None:
                return
            handle(pickle.loads(frame))

    def close(self) -> None:
        for fd in (self.events_fd, self._requests_fd, self._replies_fd):
            try:
                os.close(fd)
            except OSError:
                pass
