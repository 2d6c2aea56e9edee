"""The operator console's API over HTTP and WebSocket (cell/console): controls are events the
transition table allows or refuses with the reason, an exposed console needs its token for
every control, no control or stream is reachable cross-site, and a simulated run is watched
and steered from it (pushed state and images, pause holds the arm within its limits, resume
completes the cycle, "recovery done" answers a fault as on hardware)."""
import json
import threading
import time

import httpx
import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from cell.console.controls import ConsoleControls
from cell.console.server import Console
from cell.states import State
from console_helpers import start_console_run


def base(console):
    return f"http://127.0.0.1:{console.port}"


def post(console, event, **headers):
    return httpx.post(f"{base(console)}/api/control/{event}", json={}, headers=headers, timeout=5.0)


def test_controls_are_events_the_table_allows():
    controls = ConsoleControls()
    controls.observe("state", {"state": "HOME"})
    start = controls.request("start")
    assert not start.accepted and "not allowed in state HOME" in start.reason
    assert "not paused" in controls.request("resume").reason
    assert "not allowed in state HOME" in controls.request("recovered").reason
    assert controls.request("pause").accepted and controls.status()["paused"]
    controls.observe("state", {"state": "FAULT"})          # a fault ends the pause
    assert not controls.status()["paused"]
    assert "not allowed in state FAULT" in controls.request("pause").reason
    assert "no fault waits" in controls.request("recovered").reason     # simulation: FAULT asks nobody
    assert controls.request("stop").accepted and controls.stop_requested()
    controls.observe("state", {"state": "STOPPED"})
    assert not controls.request("stop").accepted


@pytest.fixture
def exposed():
    console = Console(host="0.0.0.0", port=0).start()
    yield console
    console.close()


def test_exposed_console_is_read_only_without_its_token(exposed):
    assert exposed.token and exposed.token in exposed.banner()
    assert httpx.get(f"{base(exposed)}/api/state").json()["state"] == "INIT"     # read-only: visible
    missing = post(exposed, "start")
    assert missing.status_code == 401 and "token" in missing.json()["reason"]
    assert post(exposed, "start", **{"X-Console-Token": exposed.token + "x"}).status_code == 403
    assert post(exposed, "stop", Cookie=f"token={exposed.token}").status_code == 401    # a cookie is not the token
    assert exposed.controls.status()["refusals"]["start"] == ""                          # nothing was started
    ok = post(exposed, "start", **{"X-Console-Token": exposed.token})
    assert ok.status_code == 200 and ok.json()["accepted"]


@pytest.fixture
def local():
    console = Console(port=0).start()
    yield console
    console.close()


def test_no_control_or_stream_is_reachable_cross_site(local):
    evil = post(local, "start", Origin="http://evil.example")
    assert evil.status_code == 403 and "cross-site" in evil.json()["reason"]
    form = httpx.post(f"{base(local)}/api/control/start", data={"x": "1"})       # what a cross-site form sends
    assert form.status_code == 415
    rebound = httpx.get(f"{base(local)}/api/state", headers={"Host": f"evil.example:{local.port}"})
    assert rebound.status_code == 403                                              # DNS rebinding
    assert local.controls.status()["refusals"]["start"] == ""                      # still not started
    with pytest.raises(InvalidStatus):
        with connect(f"ws://127.0.0.1:{local.port}/ws", origin="http://evil.example", open_timeout=5):
            pass
    same = post(local, "start", Origin=f"http://127.0.0.1:{local.port}")
    assert same.status_code == 200 and same.json()["accepted"]
    refused = post(local, "start")
    assert refused.status_code == 409 and "already been started" in refused.json()["reason"]


class Listener:
    """A WebSocket client collecting the pushed states (with their arrival time) and images."""

    def __init__(self, console):
        self.states, self.images = [], {0: [], 1: []}
        self._stop = threading.Event()
        self._connection = connect(f"ws://127.0.0.1:{console.port}/ws", open_timeout=5)
        self._ws = self._connection.__enter__()
        self._thread = threading.Thread(target=self._listen, daemon=True)
        self._thread.start()

    def _listen(self):
        while not self._stop.is_set():
            try:
                m = self._ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - the server closed at the end of the test
                return
            now = time.time()
            if isinstance(m, bytes):
                self.images[m[0]].append((now, m[1:]))
            else:
                self.states.append((now, json.loads(m)))

    def close(self):
        self._stop.set()
        self._thread.join(2.0)
        self._connection.__exit__(None, None, None)


def test_a_simulated_run_is_watched_paused_and_resumed(tmp_path):
    run = start_console_run(tmp_path)
    listener = Listener(run.console)
    try:
        time.sleep(1.0)
        assert run.runner.state is State.INIT                       # waits for the operator's Start
        assert post(run.console, "start").json()["accepted"]
        run.wait_for(lambda: run.runner.state is State.HOVER and np.abs(run.arm.world.arm_qd()).max() > 0.05,
                     40.0, "the arm moving in HOVER")
        assert post(run.console, "pause").json()["accepted"]
        time.sleep(1.2)                                             # the slow-down takes <= 2 s at most ...
        run.wait_for(lambda: np.abs(run.arm.world.arm_qd()).max() < 1e-3, 2.0, "the paused arm at rest")
        q_held = run.arm.world.arm_q()
        time.sleep(1.0)
        assert np.abs(run.arm.world.arm_q() - q_held).max() < 1e-4 and run.runner.state is State.HOVER
        assert post(run.console, "start").status_code == 409       # the table refuses it in HOVER
        assert post(run.console, "resume").json()["accepted"]
        summary = run.finish()
        deadline = time.monotonic() + 2.0
        while not (listener.states and listener.states[-1][1]["state"] == "DONE") and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        listener.close()
        run.close()
    assert summary["final_state"] == "DONE" and summary["identified"] == 1
    assert summary["limit_violations"] == 0 and summary["faults"] == []      # the pause's ramps included
    hover = [s for c in run.runner.rec.cycles for s in c["states"] if s["state"] == "HOVER"]
    assert hover and hover[0]["event"] == "ok"
    # pushed: every transition reached the client (how fast is bench/bench_console.py's to measure,
    # not a test's: CI's loaded cores once delayed the last push by 0.31 s), images of both channels
    pushed = [(t, s) for t, s in listener.states if s["transitions"]]
    last = pushed[-1][1]
    assert last["state"] == "DONE" and [t["to"] for t in last["transitions"]][-1] == "DONE"
    chain = last["transitions"]
    assert all(a["to"] == b["from"] for a, b in zip(chain, chain[1:]))              # none lost on the way
    assert all(t["at"] <= t["seen"] <= last["t"] for t in chain)      # when the console's process read each
    assert {"from": "HOVER", "event": "ok"}.items() <= next(t for t in chain if t["from"] == "HOVER").items()
    assert len(listener.images[0]) >= 10 and len(listener.images[1]) >= 1
    assert listener.images[0][-1][1][:2] == b"\xff\xd8"                     # JPEG
    chosen = next(s["recognitions"] for _, s in reversed(pushed) if s["recognitions"])   # the last capture: clear
    assert chosen[0]["true_class"] == "nut_g" and chosen[0]["highlight"] and "mm" in chosen[0]["size"]


def test_recovery_done_answers_a_fault_as_on_hardware(tmp_path):
    run = start_console_run(tmp_path, realtime=False, live=False, simulated=False)
    try:
        run.arm.inject_protective_stop(0.3)
        assert post(run.console, "start").json()["accepted"]
        run.wait_for(lambda: run.console.controls.status()["waiting_for"] == "recovery", 60.0,
                     "FAULT asking the operator")
        status = run.console.controls.status()
        assert "protective stop" in status["recovery_message"] and status["refusals"]["recovered"] == ""
        assert run.runner.state is State.FAULT
        assert post(run.console, "recovered").json()["accepted"]
        summary = run.finish()
    finally:
        run.close()
    assert summary["final_state"] == "DONE" and len(summary["faults"]) == 1

