"""The cell's end of the console link (cell/console/link.py) never waits for the console's process:
a stalled one (SIGSTOP) lets every observer call return, its events wait in order up to a bound
and then the oldest are dropped, and once it runs again the state and the controls come through;
a dead one (SIGKILL) is said once in the log and the cell's observer and controls go on."""
import os
import signal
import threading
import time

import httpx

from cell.console.link import PENDING_EVENTS
from cell.console.server import Console

STATES = ("HOME", "CAPTURE", "CLASSIFY", "SELECT")


def observe_many(link, n: int) -> threading.Thread:
    """n transitions sent through link.observe on a thread of their own (the runner's stand-in)."""
    def runner() -> None:
        for k in range(n):
            link.observe("state", {"state": STATES[(k + 1) % 4], "previous": STATES[k % 4], "event": "ok"})
        link.observe("fault", {"cycle": n, "why": "the last event"})

    thread = threading.Thread(target=runner, daemon=True)
    thread.start()
    return thread


def test_a_stalled_console_process_never_holds_up_the_observer():
    console = Console(port=0, log=lambda _m: None).start()
    url = console.url
    try:
        os.kill(console.process.pid, signal.SIGSTOP)
        sent = observe_many(console.link, 3 * PENDING_EVENTS)       # far more than a pipe holds
        sent.join(60.0)
        assert not sent.is_alive(), "the observer waited for a stopped console process"
        assert console.link.dropped > 0 and console.link.alive
        os.kill(console.process.pid, signal.SIGCONT)
        # the controls answer again, and what waited in the cell is delivered after the answer
        reply = httpx.post(f"{url}api/control/pause", json={}, timeout=30.0)
        assert reply.status_code == 200 and reply.json()["accepted"]
        for _ in range(100):
            state = httpx.get(f"{url}api/state", timeout=10.0).json()
            if state["faults"]:
                break
            time.sleep(0.1)
        assert state["faults"][-1]["why"] == "the last event"
        assert state["controls"]["paused"] and state["state"] in STATES
    finally:
        os.kill(console.process.pid, signal.SIGCONT)
        console.close()


def test_a_dead_console_process_is_logged_and_the_cell_goes_on():
    said: list[str] = []
    console = Console(port=0, log=said.append).start()
    try:
        os.kill(console.process.pid, signal.SIGKILL)
        console.process.wait(30.0)
        sent = observe_many(console.link, 200)
        sent.join(60.0)
        assert not sent.is_alive()
        console.link.join(30.0)                                      # its thread read the end of the link
        assert not console.link.alive
        assert len(said) == 1 and "the cell goes on without it" in said[0]
        assert console.controls.request("pause").accepted           # the cell's controls still decide
    finally:
        console.close()
