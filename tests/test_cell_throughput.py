"""The throughput cycle (`[cycle] mode = "throughput"`) in MuJoCo: every sure part of one capture in
turn, each re-checked at rest above it before the approach; a part the operator moves between two
pointings is caught by its re-check and pointed at where a new capture finds it; no motion starts
before every move to and from its target is checked."""
import json

import numpy as np
import pytest

from cell.config import CellConfig
from cell.cycle import CellRunner
from cell.records import RunRecorder, new_run_dir
from cell.sim_cell import GroundTruth, build_sim_scene, sim_devices
from cell.sim_enroll import enroll_from_simulation
from cell.states import COMPUTING, MOVING, TRANSITIONS, State
from sim.d455 import TRUE_T_FLANGE_CAM

ENROLLED = ("nut_f", "nut_g", "screw_e", "screw_f", "screw_g", "screw_h")
# the head-less 4-view test inventory gives lower posteriors than the shipped one (test_cell_cycle.py)
CONFIG = CellConfig(min_posterior=0.5, cycle_mode="throughput", speed_fraction=1.0)
PARTS = ["nut_g", "screw_e", "screw_f"]
FIRST = ["INIT", "HOME", "CAPTURE", "CLASSIFY", "SELECT", "BACKPROJECT", "PLAN", "TRANSIT", "RECHECK", "HOVER",
         "RETREAT"]
NEXT = ["SELECT", "BACKPROJECT", "PLAN", "TRANSIT", "RECHECK", "HOVER", "RETREAT"]


@pytest.fixture(scope="module")
def recognizer(tmp_path_factory):
    return enroll_from_simulation(tmp_path_factory.mktemp("inv") / "inventory", ENROLLED, views=4, seed=3)


def read_cycles(summary):
    with open(f"{summary['run_dir']}/cycles.jsonl") as fh:
        return [json.loads(line) for line in fh]


class OperatorMovesTheRest(GroundTruth):
    """Ground truth whose operator, when taking the first pointed part away, also slides every
    other part `shift_m` along base +x (m) before the arm reaches it."""

    def __init__(self, scene, shift_m: float):
        super().__init__(scene)
        self.shift_m, self.moved = shift_m, []

    def take_away(self, instance: int) -> None:
        super().take_away(instance)
        if self.moved:
            return
        world = self.scene.world
        for k in range(len(self.scene.truths)):
            if k != instance and world.part_present(k):
                T = world.part_pose(k)
                T[:3, 3] += world.T_world_base()[:3, :3] @ np.array([self.shift_m, 0.0, 0.0])
                world.set_part_pose(k, T)
                self.moved.append(k)


class Log:
    """What the checker checked and the arm executed, in order: ("check" | "execute", plan)."""

    def __init__(self):
        self.events = []


class LoggingChecker:
    def __init__(self, checker, log):
        self._checker, self._log = checker, log

    def check(self, plan):
        report = self._checker.check(plan)
        self._log.events.append(("check", plan))
        return report

    def __getattr__(self, name):
        return getattr(self._checker, name)


class LoggingArm:
    def __init__(self, arm, log):
        self._arm, self._log = arm, log

    def execute(self, plan):
        self._log.events.append(("execute", plan))
        return self._arm.execute(plan)

    def __getattr__(self, name):
        return getattr(self._arm, name)


def run(tmp_path, recognizer, truth=None, log=None, seed=7):
    scene = build_sim_scene(PARTS, seed, CONFIG)
    devices, arm, _ = sim_devices(scene, CONFIG, recognizer, TRUE_T_FLANGE_CAM, seed=seed)
    if truth is not None:
        devices.truth = truth(scene)
    if log is not None:
        devices.checker, devices.arm = LoggingChecker(devices.checker, log), LoggingArm(devices.arm, log)
    runner = CellRunner(devices, CONFIG, RunRecorder(new_run_dir(tmp_path, "throughput")), log=lambda _m: None)
    return runner.run(), scene, devices


def test_the_throughput_rows_can_fault_or_stop_and_lead_back_to_a_capture():
    for state in (State.TRANSIT, State.RECHECK, State.RETREAT, State.EXIT):
        assert TRANSITIONS[state]["fault"] is State.FAULT and TRANSITIONS[state]["stop"] is State.STOPPED
    assert TRANSITIONS[State.RECHECK]["changed"] is State.EXIT
    assert TRANSITIONS[State.SELECT]["recapture"] is State.EXIT and TRANSITIONS[State.EXIT]["ok"] is State.CAPTURE


def test_one_capture_serves_every_part_each_rechecked_before_its_pointing(tmp_path, recognizer):
    log = Log()
    summary, scene, devices = run(tmp_path, recognizer, log=log)
    assert summary["final_state"] == "DONE" and summary["faults"] == []
    assert summary["identified"] == 3 and summary["wrong"] == 0 and summary["missed"] == 0
    assert summary["pointing_error_mm_max"] <= 3.0 and summary["limit_violations"] == 0
    cycles = read_cycles(summary)
    assert [c["outcome"] for c in cycles] == ["identified"] * 3 + ["empty"]
    assert [s["state"] for s in cycles[0]["states"]] == FIRST
    for c in cycles[1:3]:
        assert [s["state"] for s in c["states"]] == NEXT and c["capture_cycle"] == 1
    # no part left in this capture: home (the capture pose, also the exit), one new capture, an empty table
    assert [s["state"] for s in cycles[3]["states"]] == ["SELECT", "EXIT", "CAPTURE", "CLASSIFY"]
    assert [s["event"] for s in cycles[3]["states"]][0] == "recapture"
    assert all(len(c["rechecks"]) == 1 and c["rechecks"][0]["unchanged"] for c in cycles[:3])
    assert not scene.present()
    assert np.abs(scene.world.arm_q() - CONFIG.home_q).max() < 1e-2   # home at the end
    # a cycle's time: the motion (simulated), the computing's wall less the simulated camera's
    # renders, and the D455's latency (two frame periods) for each frame rendered for a capture
    camera = devices.camera
    for c in cycles:
        computing = [s for s in c["states"] if State(s["state"]) in COMPUTING]
        assert c["compute_time_s"] == pytest.approx(sum(s["t_wall_s"] - s["t_render_s"] for s in computing))
        assert c["cycle_time_s"] == pytest.approx(c["motion_time_s"] + c["compute_time_s"] + c["camera_time_s"])
        for s in computing:
            assert 0.0 <= s["t_render_s"] <= s["t_wall_s"]
            assert s["t_camera_s"] / camera.frame_latency_s == pytest.approx(round(s["t_camera_s"] / camera.frame_latency_s))
            assert (s["t_camera_s"] > 0) == (s["state"] in ("CAPTURE", "RECHECK")), s
    assert camera.frame_latency_s == pytest.approx(2 / 30)
    assert summary["camera_time_s"] == pytest.approx(camera.latency_s)
    assert summary["sim_render_s"] == pytest.approx(camera.render_wall_s, rel=1e-6) and camera.render_wall_s > 0
    # every plan was checked before it was executed, and a pointing's three moves (to above the
    # part, the approach, the retreat) were all checked before the first of them started
    executed = [p for kind, p in log.events if kind == "execute"]
    assert [p.labels for p in executed] == [("above",), ("approach",), ("retreat",)] * 3 + [("exit",)]
    for n, (kind, plan) in enumerate(log.events):
        if kind == "execute":
            checked_before = [p for k, p in log.events[:n] if k == "check"]
            assert any(p is plan for p in checked_before)
            if plan.labels == ("above",):
                k = executed.index(plan)
                assert all(any(p is q for p in checked_before) for q in executed[k + 1:k + 3])


def test_a_part_moved_between_pointings_is_caught_before_its_pointing(tmp_path, recognizer):
    truth = {}

    def moving_operator(scene):
        truth["t"] = OperatorMovesTheRest(scene, shift_m=0.04)
        return truth["t"]

    summary, scene, _ = run(tmp_path, recognizer, truth=moving_operator)
    assert len(truth["t"].moved) == 2                  # the operator moved both parts left on the table
    cycles = read_cycles(summary)
    second = cycles[1]
    events = [(s["state"], s["event"]) for s in second["states"]]
    # the re-check above the moved part's old place refuses it before any approach, and the cell
    # captures and classifies again
    assert events[:6] == [("SELECT", "ok"), ("BACKPROJECT", "ok"), ("PLAN", "transit"), ("TRANSIT", "ok"),
                          ("RECHECK", "changed"), ("EXIT", "ok")]
    assert second["rechecks"][0]["unchanged"] is False and "changed" in second["rechecks"][0]["why"]
    assert [s for s, _ in events[6:8]] == ["CAPTURE", "CLASSIFY"]
    assert second["capture_cycle"] == 2
    # the cycle's time counts every move it made: the refused transit and the way home included
    for c in cycles:     # (each move's record leaves out the arm's ~20 ms of settling at its end)
        moves = [s["t_sim_s"] for s in c["states"] if State(s["state"]) in MOVING and s["t_sim_s"] > 0]
        assert 0.0 <= sum(moves) - c["motion_time_s"] <= 0.03 * len(moves)
    # both moved parts are then pointed at where they lie now, within the pointing tolerance
    assert summary["identified"] == 3 and summary["wrong"] == 0 and summary["missed"] == 0
    assert summary["pointing_error_mm_max"] <= 3.0 and summary["limit_violations"] == 0
    assert not scene.present()


def test_a_part_its_recheck_cannot_confirm_is_pointed_at_on_a_fresh_capture_not_recaptured_for_ever(
        tmp_path, recognizer, monkeypatch):
    monkeypatch.setattr("cell.recheck.MIN_SCORE", 1.01)     # no re-check can pass: every part looks moved
    summary, scene, _ = run(tmp_path, recognizer)
    assert summary["final_state"] == "DONE" and summary["identified"] == 3 and summary["wrong"] == 0
    cycles = read_cycles(summary)
    for c in cycles[:3]:
        # refused on the capture it was chosen from, then pointed at as the first part of a new capture
        assert [r["unchanged"] for r in c["rechecks"]] == [False, False]
        assert "pointed_anyway" not in c["rechecks"][0] and "pointed_anyway" in c["rechecks"][1]
        assert c["capture_cycle"] == c["cycle"]
    assert not scene.present()


def test_a_recorded_run_writes_one_frame_per_tenth_of_a_second_of_motion(tmp_path, recognizer):
    import cv2

    from cell.video import SceneRecorder

    scene = build_sim_scene(["nut_g"], 7, CONFIG)
    devices, arm, _ = sim_devices(scene, CONFIG, recognizer, TRUE_T_FLANGE_CAM, seed=7)
    runner = CellRunner(devices, CONFIG, RunRecorder(new_run_dir(tmp_path, "video")), log=lambda _m: None)
    video = SceneRecorder(tmp_path / "run.mp4")
    video.attach(scene.world, runner, arm)
    t0 = scene.world.data.time
    try:
        summary = runner.run()
    finally:
        video.close()
    assert summary["identified"] == 1 and summary["limit_violations"] == 0
    motion_s = scene.world.data.time - t0
    assert abs(video.frames - motion_s * video.fps) <= 3 + 0.05 * motion_s * video.fps
    reader = cv2.VideoCapture(str(tmp_path / "run.mp4"))
    frames = []
    while True:
        ok, img = reader.read()
        if not ok:
            break
        frames.append(img)
    assert len(frames) == video.frames and frames[0].shape == (720, 1280, 3)
    assert np.abs(frames[0].astype(int) - frames[len(frames) // 2].astype(int)).mean() > 1.0   # the arm moved
