"""The cell's states and the one transition table of the pick-and-point cycle.

    INIT -> HOME -> CAPTURE -> CLASSIFY -> SELECT -> BACKPROJECT -> PLAN -> HOVER -> DROP
         -> RETURN_HOME -> CAPTURE (next part) ... -> DONE                    (mode stop_and_go)
    ... SELECT -> BACKPROJECT -> PLAN --transit--> TRANSIT -> RECHECK -> HOVER --retreat--> RETREAT
         -> SELECT (the next sure part of the same capture) ... --recapture--> EXIT -> CAPTURE
    RECHECK --changed--> EXIT (re-capture, re-classify)   RETREAT, EXIT --finished--> DONE   (mode throughput)
    SELECT --look_again--> LOOK_AGAIN -> CAPTURE_AGAIN -> CLASSIFY_AGAIN --ok--> BACKPROJECT ...
                           (skip: SELECT)                (still_not_sure, skip: SELECT)
    any state --fault--> FAULT --recovered--> HOME      any state --stop--> STOPPED

The second look (cell/second_look.py): when SELECT finds no sure part but a not-sure one that
has not had its second look this run, LOOK_AGAIN plans and checks a view centred over it (an
unreachable view is a skipped second look: back to SELECT), CAPTURE_AGAIN moves there,
captures and returns home, CLASSIFY_AGAIN recognises the second frame and decides over both
views: sure -> BACKPROJECT (point at it from the second view's mask); still not sure -> SELECT
(the next part); sure but not the class asked for (requested_class policy) -> skip -> SELECT.
SELECT ends the run (none_sure -> DONE) only when every part left is not sure and has had its
second look.

The throughput cycle (`[cycle] mode = "throughput"`, cell/cycle.py): one capture serves every
sure part in it. PLAN plans and checks, from wherever the arm is (home, or above the last part),
the move to above the target (TRANSIT), the approach (HOVER) and the retreat (RETREAT) before the
first of them starts; RECHECK, at rest above the target, compares a fresh frame with the capture
around the target (cell/recheck.py) and sends a moved part back to a new capture; RETREAT ends the
part's cycle (the operator takes it away in simulation) and goes on to SELECT over the same
capture. When no sure part of it is left SELECT says "recapture": EXIT moves to home, the capture
pose, which is also the exit pose (no drop pose in this cycle), and a new capture follows. A
second look starts only from home (a capture's first SELECT).

Events: "ok" (the state's work succeeded), "retry" (try the same state again), "empty" (no part
on the table), "none_sure" (parts seen but none the cell is sure of / may point at, and none
left to look at again), "look_again" (a not-sure part gets its second look), "still_not_sure"
(not sure after the second look either), "skip" (this target or view cannot be reached, or is
not the class asked for: try the next one), "finished" (the selection policy is satisfied),
"transit" / "retreat" (the throughput cycle's PLAN and HOVER), "changed" (RECHECK: the target is
not where its capture saw it), "recapture" (no sure part of this capture left: capture again),
"fault", "recovered", "stop" (operator / Ctrl-C), "give_up" (too many faults). A fault during
FAULT's own recovery stops the cell.

Operator events (the terminal, or the browser console's buttons, cell/console/) are checked
against this table like any other (`operator_refusal`): "start" leaves INIT (a cell with a
console waits there for it), "stop" is in every row, "recovered" only in FAULT's (the operator's
"recovery done" on hardware). "pause" and "resume" change no state: they hold the cell where it is
(the arm decelerates along its path and holds, no state advances) and release it, in every state
of PAUSABLE.
"""
from __future__ import annotations

import enum


class State(enum.Enum):
    INIT = "INIT"
    HOME = "HOME"
    CAPTURE = "CAPTURE"
    CLASSIFY = "CLASSIFY"
    SELECT = "SELECT"
    BACKPROJECT = "BACKPROJECT"
    PLAN = "PLAN"
    HOVER = "HOVER"
    DROP = "DROP"
    RETURN_HOME = "RETURN_HOME"
    TRANSIT = "TRANSIT"
    RECHECK = "RECHECK"
    RETREAT = "RETREAT"
    EXIT = "EXIT"
    LOOK_AGAIN = "LOOK_AGAIN"
    CAPTURE_AGAIN = "CAPTURE_AGAIN"
    CLASSIFY_AGAIN = "CLASSIFY_AGAIN"
    DONE = "DONE"
    FAULT = "FAULT"
    STOPPED = "STOPPED"


S = State
_ALWAYS = {"fault": S.FAULT, "stop": S.STOPPED}

TRANSITIONS: dict[State, dict[str, State]] = {
    S.INIT: {"ok": S.HOME, "start": S.HOME, **_ALWAYS},
    S.HOME: {"ok": S.CAPTURE, **_ALWAYS},
    S.CAPTURE: {"ok": S.CLASSIFY, "retry": S.CAPTURE, **_ALWAYS},
    S.CLASSIFY: {"ok": S.SELECT, "empty": S.DONE, **_ALWAYS},
    S.SELECT: {"ok": S.BACKPROJECT, "look_again": S.LOOK_AGAIN, "none_sure": S.DONE, "recapture": S.EXIT,
               **_ALWAYS},
    S.LOOK_AGAIN: {"ok": S.CAPTURE_AGAIN, "skip": S.SELECT, **_ALWAYS},
    S.CAPTURE_AGAIN: {"ok": S.CLASSIFY_AGAIN, **_ALWAYS},
    S.CLASSIFY_AGAIN: {"ok": S.BACKPROJECT, "still_not_sure": S.SELECT, "skip": S.SELECT, **_ALWAYS},
    S.BACKPROJECT: {"ok": S.PLAN, "skip": S.SELECT, **_ALWAYS},
    S.PLAN: {"ok": S.HOVER, "transit": S.TRANSIT, "skip": S.SELECT, **_ALWAYS},
    S.TRANSIT: {"ok": S.RECHECK, **_ALWAYS},
    S.RECHECK: {"ok": S.HOVER, "changed": S.EXIT, **_ALWAYS},
    S.HOVER: {"ok": S.DROP, "retreat": S.RETREAT, **_ALWAYS},
    S.RETREAT: {"ok": S.SELECT, "finished": S.EXIT, **_ALWAYS},
    S.EXIT: {"ok": S.CAPTURE, "finished": S.DONE, **_ALWAYS},
    S.DROP: {"ok": S.RETURN_HOME, **_ALWAYS},
    S.RETURN_HOME: {"ok": S.CAPTURE, "finished": S.DONE, **_ALWAYS},
    S.FAULT: {"recovered": S.HOME, "give_up": S.STOPPED, "stop": S.STOPPED,
              "fault": S.STOPPED},          # the recovery itself failed: stop, do not retry
    S.DONE: {},
    S.STOPPED: {},
}

TERMINAL = frozenset({S.DONE, S.STOPPED})
# States whose time is the arm's motion (simulated time in a dry run), and those that compute
# (wall time): a cycle's time is the sum of both (cell.cycle, bench/bench_cell.py).
MOVING = frozenset({S.HOME, S.HOVER, S.DROP, S.RETURN_HOME, S.CAPTURE_AGAIN, S.TRANSIT, S.RETREAT, S.EXIT})
COMPUTING = frozenset({S.CAPTURE, S.CLASSIFY, S.SELECT, S.BACKPROJECT, S.PLAN, S.LOOK_AGAIN, S.CLASSIFY_AGAIN,
                       S.RECHECK})
PAUSABLE = frozenset(set(State) - TERMINAL - {S.FAULT})   # FAULT has stopped the arm: "recovered" or "stop"
OPERATOR_EVENTS = ("start", "pause", "resume", "stop", "recovered")


class IllegalTransition(RuntimeError):
    """A state produced an event its row of the table does not allow (a bug, not a cell fault)."""


def next_state(state: State, event: str) -> State:
    """The state that `event` leads to from `state` (see TRANSITIONS)."""
    try:
        return TRANSITIONS[state][event]
    except KeyError as err:
        allowed = ", ".join(TRANSITIONS[state]) or "none (terminal)"
        raise IllegalTransition(f"event {event!r} is not allowed in state {state.value}; allowed: {allowed}") from err


def operator_refusal(state: State, event: str) -> str:
    """Why the operator's `event` (one of OPERATOR_EVENTS) is refused in `state` ('' when the
    table allows it; "pause" / "resume" are allowed in PAUSABLE states, see the module docstring)."""
    if event not in OPERATOR_EVENTS:
        return f"{event!r} is not an operator event; the operator's are {', '.join(OPERATOR_EVENTS)}"
    if event in ("pause", "resume"):
        return "" if state in PAUSABLE else f"{event!r} is not allowed in state {state.value} (nothing moves there)"
    if event in TRANSITIONS[state]:
        return ""
    allowed = ", ".join(e for e in OPERATOR_EVENTS if e in TRANSITIONS[state]
                        or (e in ("pause", "resume") and state in PAUSABLE)) or "none (terminal)"
    return f"event {event!r} is not allowed in state {state.value}; the operator's allowed there: {allowed}"
