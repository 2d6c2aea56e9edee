"""The cell's state machine in simulation: a dry run, and every fault ending in a defined state
with a record and the arm at rest within its limits."""
import json
from dataclasses import replace

import numpy as np
import pytest

from cell.config import CellConfig
from cell.cycle import CellRunner
from cell.records import RunRecorder, new_run_dir
from cell.sim_cell import build_sim_scene, sim_devices
from cell.sim_enroll import enroll_from_simulation
from cell.states import TRANSITIONS, State
from sim.d455 import TRUE_T_FLANGE_CAM

ENROLLED = ("nut_f", "nut_g", "screw_e", "screw_f", "screw_g", "screw_h")
# The 4-view, head-less test inventory gives lower posteriors than the shipped one, whose
# deployment runs set the default floor (0.8); these tests are about the cycle, the floors
# themselves are tested in test_cell_selection.py.
TEST_CONFIG = CellConfig(min_posterior=0.5)


@pytest.fixture(scope="module")
def recognizer(tmp_path_factory):
    return enroll_from_simulation(tmp_path_factory.mktemp("inv") / "inventory", ENROLLED, views=4, seed=3)


def run_cell(tmp_path, recognizer, classes, seed=7, config=TEST_CONFIG, **device_kwargs):
    scene = build_sim_scene(classes, seed, config)
    devices, arm, camera = sim_devices(scene, config, recognizer, TRUE_T_FLANGE_CAM, seed=seed, **device_kwargs)
    runner = CellRunner(devices, config, RunRecorder(new_run_dir(tmp_path, "test")), log=lambda _m: None)
    return runner, arm, camera, scene


def assert_at_rest_within_limits(arm):
    w = arm.world
    assert np.abs(w.arm_qd()).max() < 1e-2
    spec = w.arm_spec
    assert np.all(w.arm_q() >= spec.q_min) and np.all(w.arm_q() <= spec.q_max)


def read_cycles(summary):
    with open(f"{summary['run_dir']}/cycles.jsonl") as fh:
        return [json.loads(line) for line in fh]


def test_every_state_row_can_fault_or_stop():
    for state, row in TRANSITIONS.items():
        if state not in (State.DONE, State.STOPPED, State.FAULT):
            assert row["fault"] is State.FAULT and row["stop"] is State.STOPPED


def test_dry_run_points_at_every_part(tmp_path, recognizer):
    runner, arm, _, scene = run_cell(tmp_path, recognizer, ["nut_g", "screw_e", "screw_f"])
    summary = runner.run()
    assert summary["final_state"] == "DONE"
    assert summary["identified"] == 3 and summary["wrong"] == 0
    assert summary["pointing_error_mm_max"] <= 3.0
    assert summary["limit_violations"] == 0 and summary["faults"] == []
    cycles = read_cycles(summary)
    assert [c["outcome"] for c in cycles] == ["identified"] * 3 + ["empty"]
    for c in cycles[:3]:
        states = [s["state"] for s in c["states"]]
        assert states[-6:] == ["SELECT", "BACKPROJECT", "PLAN", "HOVER", "DROP", "RETURN_HOME"]
        assert c["plan_duration_s"]["hover"] > 0 and c["tracking_error_rad_max"] < 1e-3
    assert not scene.present()                     # the operator took every part away
    assert_at_rest_within_limits(arm)


def test_protective_stop_mid_trajectory_faults_and_recovers(tmp_path, recognizer):
    runner, arm, _, _ = run_cell(tmp_path, recognizer, ["nut_g", "screw_f"])
    arm.inject_protective_stop(at_plan_time_s=0.6)
    summary = runner.run()
    assert len(summary["faults"]) == 1 and "ProtectiveStop" in summary["faults"][0]["why"]
    cycles = read_cycles(summary)
    assert cycles[0]["outcome"] == "fault"
    assert summary["identified"] == 2 and summary["final_state"] == "DONE"   # recovered, then finished
    assert_at_rest_within_limits(arm)


def test_camera_without_frames_gives_up_stopped(tmp_path, recognizer):
    runner, arm, camera, _ = run_cell(tmp_path, recognizer, ["nut_g"], camera_stall_after=0)
    q0 = arm.world.arm_q()
    summary = runner.run()
    assert summary["final_state"] == "STOPPED"
    assert all("no usable frame" in f["why"] for f in summary["faults"][:-1])
    assert summary["pointed"] == 0
    np.testing.assert_allclose(arm.world.arm_q(), q0, atol=1e-3)       # it never left home
    assert not camera._started


def test_empty_table_is_done_with_a_record(tmp_path, recognizer):
    runner, arm, _, _ = run_cell(tmp_path, recognizer, [])
    summary = runner.run()
    assert summary["final_state"] == "DONE" and summary["parts_total"] == 0
    assert [c["outcome"] for c in read_cycles(summary)] == ["empty"]


def test_part_outside_the_workspace_is_skipped_not_pointed(tmp_path, recognizer):
    config = replace(TEST_CONFIG, workspace_max_m=np.array([0.0, 0.30, 1.10]))     # nothing at x > 0 m
    runner, arm, _, scene = run_cell(tmp_path, recognizer, ["nut_g", "screw_e", "screw_f"], seed=9, config=config)
    summary = runner.run()
    outside = [t for t in scene.truths if t.T_world_part[0, 3] > 0.02]
    assert outside, "the seed should put a part at x > 0"
    cycles = read_cycles(summary)
    skipped = [s for c in cycles for s in c["skipped"]]
    assert skipped and all("workspace" in s["reason"] or "unreachable" in s["reason"] for s in skipped)
    assert summary["wrong"] == 0 and summary["limit_violations"] == 0
    assert all(scene.world.part_present(t.index) for t in outside)      # never pointed at, never removed
    assert_at_rest_within_limits(arm)


def test_unknown_part_is_not_sure_not_pointed(tmp_path, recognizer):
    """screw_i is not enrolled; it looks like screw_h but is 1.4x its size."""
    runner, _, _, scene = run_cell(tmp_path, recognizer, ["screw_i", "nut_g"], seed=4)
    summary = runner.run()
    assert summary["wrong"] == 0 and summary["identified"] == 1
    assert summary["not_sure"] == 1 and summary["not_sure_parts"][0]["why"]
    assert summary["second_looks"] == 1 and summary["second_look_resolved"] == 0   # looked again, once
    assert summary["not_sure_parts"][0]["why"].startswith("after a second look:")
    assert scene.world.part_present(0)                                    # screw_i still on the table


def test_ctrl_c_mid_move_stops_gracefully(tmp_path, recognizer):
    state = {"calls": 0}

    def operator_presses_ctrl_c(_t):
        state["calls"] += 1
        if state["calls"] == 40:
            raise KeyboardInterrupt

    runner, arm, camera, _ = run_cell(tmp_path, recognizer, ["nut_g"], observer=operator_presses_ctrl_c)
    summary = runner.run()
    assert summary["final_state"] == "STOPPED"
    assert "Ctrl-C" in summary["faults"][-1]["why"]
    assert read_cycles(summary)[-1]["outcome"] == "stopped"
    assert_at_rest_within_limits(arm)
    assert not camera._started


def test_a_refused_home_move_is_a_fault_not_a_crash(tmp_path, recognizer):
    """HOME's plan refused by the checks (home pose outside the configured workspace): the cell
    faults, cannot recover either, and stops with a record instead of raising."""
    config = CellConfig(workspace_max_m=np.array([0.70, 0.30, 0.30]))   # home TCP is higher than 0.3 m
    runner, arm, _, scene = run_cell(tmp_path, recognizer, ["nut_g"], config=config)
    arm.world.set_arm_q(config.drop_q)                                     # start away from home
    summary = runner.run()
    assert summary["final_state"] == "STOPPED"
    assert any("PlanRejected" in f["why"] for f in summary["faults"])
    assert_at_rest_within_limits(arm)


def test_hover_goal_is_compensated_for_the_robots_own_kinematics():
    """The planner's IK is nominal; the simulated robot has a factory-calibration delta. Through
    the controller's FK the compensated goal lands within microns, the nominal one does not."""
    from cell.backproject import compensate_goal
    from motion.trajectory import JointGoal, TrajectoryPlanner

    config = CellConfig()
    scene = build_sim_scene([], 0, config)
    devices, arm, _ = sim_devices(scene, config, None, TRUE_T_FLANGE_CAM)
    arm.connect()
    model, planner = devices.model, TrajectoryPlanner(devices.model)
    goal = model.fk_tcp(config.home_q)
    goal[:3, 3] += (0.06, -0.04, -0.35)
    errors = {}
    for name, T_cmd in (("nominal", goal), ("compensated", compensate_goal(goal, model, arm, config.home_q))):
        q = model.ik_tcp(T_cmd, config.home_q)
        arm.execute(planner.plan(arm.q(), [JointGoal(q)], 0.5))
        errors[name] = 1000 * np.linalg.norm(devices.truth.true_tcp()[:3, 3] - goal[:3, 3])
    assert errors["nominal"] > 0.2, errors            # the delta is real, so the test can fail
    assert errors["compensated"] < 0.05, errors
