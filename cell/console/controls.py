"""The operator's requests from the console, thread-safe, in the cell's process: what the runner
reads between states (cell.cycle.OperatorControls) and what the arm honours for a pause
(motion.arm.PausableArm). The console's process sends each request over the link
(cell/console/link.py), whose thread calls `request` and sends back the Reply.

Every request is checked against the transition table (cell.states.operator_refusal) in the
state the runner last reported, then against what is going on (a resume needs a pause, a
"recovery done" a fault that waits for one); a refusal says why and changes nothing. Accepted:

- start: INIT's wait ends with the event "start" (INIT -> HOME);
- pause: the arm slows to rest along its path and holds (arm.pause()), and the runner starts
  no new state; resume releases both; a fault ends a pause (FAULT has stopped the arm);
- stop: a streaming plan slows to rest and ends (arm.request_stop()); the runner's next event is
  "stop" (-> STOPPED, the arm stopped and the devices closed as on Ctrl-C);
- recovered: the FAULT handler's operator confirmation (`confirm_recovery`, the console's
  stand-in for the terminal's) returns True; a stop there returns False.

No request touches a device itself: the arm's three methods only set flags its streaming loop
reads, so the link's thread never calls into the controller or the physics.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

from cell.states import PAUSABLE, State, operator_refusal
from motion.arm import PausableArm

WAIT_POLL_S = 0.1        # how often a wait re-checks (a notify wakes it at once anyway)


@dataclass(frozen=True)
class Reply:
    """The answer to one request: accepted, or refused with the reason (for the operator)."""

    event: str
    accepted: bool
    reason: str = ""

    def to_dict(self) -> dict:
        return {"event": self.event, "accepted": self.accepted, "reason": self.reason}


class ConsoleControls:
    """The operator's requests for one run. `arm`: the run's arm, paused and stopped through its
    thread-safe flags (None: nothing to pause, the runner alone holds). `on_change()` is called
    after every accepted request and every change of what the controls wait for (the console
    pushes its state then); it must return at once."""

    def __init__(self, arm: PausableArm | None = None, on_change: Callable[[], None] | None = None):
        self.arm = arm
        self.on_change = on_change or (lambda: None)
        self._cond = threading.Condition()
        self._state = State.INIT
        self._started = self._stop = self._paused = self._recovered = False
        self._paused_since = 0.0
        self._waited_s = 0.0
        self._waiting_for: str | None = None     # "start" | "recovery" while the runner waits for the operator
        self._recovery_message = ""

    # ------------------------------------------------------------------ the console's side
    def request(self, event: str) -> Reply:
        """The operator's `event` (start, pause, resume, stop, recovered): accepted or refused."""
        with self._cond:
            why = operator_refusal(self._state, event) or self._refusal(event)
            if why:
                return Reply(event, False, why)
            if event == "start":
                self._started = True
            elif event == "pause":
                self._paused, self._paused_since = True, time.monotonic()
                if self.arm is not None:
                    self.arm.pause()
            elif event == "resume":
                self._release_pause()
            elif event == "stop":
                self._stop = True
                if self.arm is not None:
                    self.arm.request_stop()
                self._release_pause()      # a held arm must move (to rest) for its plan to end
            elif event == "recovered":
                self._recovered = True
            self._cond.notify_all()
        self.on_change()
        return Reply(event, True)

    def _refusal(self, event: str) -> str:
        """Why an event the table allows makes no sense now ('' when it does); under the lock."""
        if self._stop:
            return "the cell is already stopping"
        if event == "start" and self._started:
            return "the cell has already been started"
        if event == "pause" and self._paused:
            return "the cell is already paused"
        if event == "resume" and not self._paused:
            return "the cell is not paused"
        if event == "recovered" and self._waiting_for != "recovery":
            return "no fault waits for the operator's confirmation (in simulation the cell recovers by itself)"
        return ""

    def _release_pause(self) -> None:
        if self._paused:
            self._waited_s += time.monotonic() - self._paused_since
            self._paused = False
            if self.arm is not None:
                self.arm.resume()

    def status(self) -> dict:
        """What the controls hold now, for the page: paused, stopping, waiting_for (start /
        recovery / None), the recovery message, and per operator event the reason it would be
        refused ('' when it would be accepted)."""
        with self._cond:
            refusals = {e: operator_refusal(self._state, e) or self._refusal(e)
                        for e in ("start", "pause", "resume", "stop", "recovered")}
            return {"paused": self._paused, "stopping": self._stop, "waiting_for": self._waiting_for,
                    "recovery_message": self._recovery_message if self._waiting_for == "recovery" else "",
                    "refusals": refusals}

    # ------------------------------------------------------------------ the runner's side
    def observe(self, kind: str, payload: dict) -> None:
        """A CellRunner observer: follows the runner's state; entering FAULT ends a pause."""
        if kind != "state":
            return
        with self._cond:
            self._state = State(payload["state"])
            if self._state not in PAUSABLE:
                self._release_pause()
            self._cond.notify_all()

    def hold(self, state: State) -> bool:
        """Wait while paused (in a PAUSABLE state); True when a stop was asked for."""
        with self._cond:
            while self._paused and not self._stop and state in PAUSABLE:
                self._cond.wait(WAIT_POLL_S)
            return self._stop

    def wait_start(self) -> str:
        """INIT: wait for the operator's start ("start") or stop ("stop")."""
        return "start" if self._wait_for("start", lambda: self._started) else "stop"

    def confirm_recovery(self, message: str) -> bool:
        """CellDevices.confirm for FAULT on hardware: show `message` (what happened, what to clear)
        and wait for "recovery done" (True) or stop (False)."""
        with self._cond:
            self._recovered, self._recovery_message = False, message
        return self._wait_for("recovery", lambda: self._recovered)

    def _wait_for(self, what: str, done: Callable[[], bool]) -> bool:
        """Wait until done() (True) or a stop (False), counting the wait as the operator's."""
        t0 = time.monotonic()
        with self._cond:
            self._waiting_for = what
        self.on_change()
        try:
            with self._cond:
                while not done() and not self._stop:
                    self._cond.wait(WAIT_POLL_S)
                return done() and not self._stop
        finally:
            with self._cond:
                self._waiting_for = None
                self._waited_s += time.monotonic() - t0
            self.on_change()

    def stop_requested(self) -> bool:
        with self._cond:
            return self._stop

    def waited_s(self) -> float:
        """Seconds waited for the operator so far: before start, for a recovery, paused (s)."""
        with self._cond:
            return self._waited_s + (time.monotonic() - self._paused_since if self._paused else 0.0)
