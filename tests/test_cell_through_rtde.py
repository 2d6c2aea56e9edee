"""The same cell cycle through `SimArm` and through `UrRtdeArm` + the loopback UR controller
(`caliper-cell sim --through-rtde`'s wiring, cell/rtde_cell.py): same targets in the same order,
all identified, pointing errors under 3 mm, and the joint path streamed through RTDE on the
planned path.

The streamed path is measured by a second RTDE client recording `actual_q` at 500 Hz (ur-rtde's
C++ file recording, no GIL) and compared with each executed plan by geometry (max distance to
the planned joint polyline), as tests/test_ur_controller.py does: on this shared 2-core machine
the Python streaming loop runs slower than 500 Hz at times, and the controller queues every
setpoint, so the arm stalls along the path (the timing error against the plan clock measures the
host, not the tracking). The timing figure is printed, not asserted.

Fixed ports (30004/29999/30003): never run beside another controller test session. Guarded by
faulthandler like the other controller tests; the controller is stopped in `finally`.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("rtde_control")
rtde_receive = pytest.importorskip("rtde_receive")

from cell.config import CellConfig  # noqa: E402
from cell.cycle import CellRunner  # noqa: E402
from cell.records import RunRecorder, new_run_dir  # noqa: E402
from cell.rtde_cell import (HOST, ControllerGroundTruth, ControllerSyncedCamera,  # noqa: E402
                            launch_cell_controller, rtde_devices)
from motion.trajectory import joint_path_deviation  # noqa: E402
from cell.sim_cell import GroundTruth, build_sim_scene, sim_devices  # noqa: E402
from cell.sim_enroll import enroll_from_simulation  # noqa: E402
from sim.d455 import TRUE_T_FLANGE_CAM  # noqa: E402
from loopback_helpers import hang_guard  # noqa: E402

ENROLLED = ("nut_f", "nut_g", "screw_e", "screw_f", "screw_g", "screw_h")
CLASSES = ("nut_g", "screw_f")
SEED = 7
# The 4-view test inventory gives lower posteriors than the shipped one that set the default
# floor (0.8); this test compares the two arms' cycles, the floors are tested in test_cell_selection.py.
CONFIG = CellConfig(min_posterior=0.5)
TEST_TIMEOUT_S = 55.0


def read_cycles(summary: dict) -> list[dict]:
    with open(f"{summary['run_dir']}/cycles.jsonl") as fh:
        return [json.loads(line) for line in fh]


def record_executions(arm) -> list:
    """Wrap arm.execute to keep every executed plan (instance attribute; the runner calls it)."""
    plans = []
    execute = arm.execute

    def recording(plan):
        plans.append(plan)
        return execute(plan)

    arm.execute = recording
    return plans


@pytest.fixture(scope="module")
def recognizer(tmp_path_factory):
    with hang_guard(TEST_TIMEOUT_S):
        return enroll_from_simulation(tmp_path_factory.mktemp("inv") / "inventory", ENROLLED, views=4, seed=3)


@pytest.fixture(scope="module")
def through_simarm(recognizer, tmp_path_factory):
    with hang_guard(TEST_TIMEOUT_S):
        scene = build_sim_scene(CLASSES, SEED, CONFIG)
        devices, arm, _ = sim_devices(scene, CONFIG, recognizer, TRUE_T_FLANGE_CAM, seed=SEED)
        plans = record_executions(arm)
        runner = CellRunner(devices, CONFIG, RunRecorder(new_run_dir(tmp_path_factory.mktemp("simarm"), "sim")),
                            log=lambda _m: None)
        summary = runner.run()
        return summary, read_cycles(summary), plans


def test_cell_cycle_through_rtde_matches_simarm(recognizer, through_simarm, tmp_path):
    with hang_guard(TEST_TIMEOUT_S):
        sim_summary, sim_cycles, sim_plans = through_simarm
        proc = launch_cell_controller(CONFIG, idle_timeout_s=60.0)
        try:
            scene = build_sim_scene(CLASSES, SEED, CONFIG)
            devices, arm, _ = rtde_devices(scene, CONFIG, recognizer, TRUE_T_FLANGE_CAM, seed=SEED)
            assert isinstance(devices.camera, ControllerSyncedCamera) and devices.camera.arm is arm
            assert isinstance(devices.truth, ControllerGroundTruth) and devices.truth.arm is arm
            # the controller's arm is the scene robot: same factory calibration, so the TCP the
            # controller reports is the local world's TCP at the same joints (the nominal model
            # the cell plans with is millimetres off)
            arm.connect()
            scene.world.set_arm_q(arm.q())
            p_local = GroundTruth(scene).true_tcp()[:3, 3]
            p_controller = arm.tcp_pose()[:3, 3]
            assert np.linalg.norm(p_controller - p_local) < 2e-5
            assert np.linalg.norm(devices.model.fk_tcp(arm.q())[:3, 3] - p_local) > 2e-4
            recorder = rtde_receive.RTDEReceiveInterface(HOST, 500.0, ["timestamp", "actual_q"])
            csv = tmp_path / "actual_q.csv"
            try:
                assert recorder.startFileRecording(str(csv), ["timestamp", "actual_q"])
                windows = []
                execute = arm.execute

                def recording(plan):
                    t0 = recorder.getTimestamp()           # controller clock (s)
                    try:
                        return execute(plan)
                    finally:
                        windows.append((plan, t0, recorder.getTimestamp()))

                arm.execute = recording
                runner = CellRunner(devices, CONFIG, RunRecorder(new_run_dir(tmp_path, "rtde")), log=lambda _m: None)
                summary = runner.run()
            finally:
                recorder.stopFileRecording()
                recorder.disconnect()
        finally:
            proc.stop()
        assert not proc.alive()
        cycles = read_cycles(summary)

        # the same outcome: all identified, the same targets in the same order
        for s in (sim_summary, summary):
            assert s["final_state"] == "DONE" and s["faults"] == []
            assert s["identified"] == len(CLASSES) and s["wrong"] == 0
            assert s["pointing_error_mm_max"] < 3.0
        assert sim_summary["limit_violations"] == 0
        # counted on the measured motion: through RTDE the host's streaming stalls stop and restart
        # the loopback arm (see the module docstring), at up to ~1.3x the acceleration limit on this
        # host, so acceleration is printed; position, velocity and workspace are asserted
        by_kind = summary["limit_violations_by_kind"]
        print(f"\nthrough RTDE: executed-motion violations {by_kind}")
        assert by_kind["position"] == by_kind["velocity"] == by_kind["workspace"] == 0
        assert [c["outcome"] for c in cycles] == [c["outcome"] for c in sim_cycles]
        # every frame a decision used was exposed after the controller's arm came to rest, on one clock
        for c in cycles:
            if c["outcome"] != "empty":
                assert c["frame_rest_check"].startswith("exposed") and "after the arm came to rest" in c["frame_rest_check"], c

        assert [c.get("target_class") for c in cycles] == [c.get("target_class") for c in sim_cycles]
        assert [c.get("true_class") for c in cycles] == [c.get("true_class") for c in sim_cycles]
        pointed = [(a, b) for a, b in zip(sim_cycles, cycles) if a.get("target_point_base_m") is not None]
        assert len(pointed) == len(CLASSES)
        target_gap_mm = max(1e3 * float(np.linalg.norm(np.subtract(a["target_point_base_m"], b["target_point_base_m"])))
                            for a, b in pointed)
        assert target_gap_mm < 2.0                     # the same part point, seen from the same pose
        # the same motions: one plan per hover / drop / home, of (nearly) the same duration
        assert len(windows) == len(sim_plans)
        for (plan, _, _), sim_plan in zip(windows, sim_plans):
            assert abs(plan.duration - sim_plan.duration) < 0.05

        # the joint path streamed through RTDE, against each plan
        data = np.loadtxt(csv, delimiter=",", skiprows=1)
        ts, q = data[:, 0], data[:, 1:7]
        deviations, stretches, timing = [], [], []
        for plan, t0, t1 in windows:
            sel = (ts >= t0) & (ts <= t1)
            # the window spans the whole plan in controller time (each setpoint takes one 2 ms
            # tick); the count of recorded packages may be much lower: a controller that fell
            # behind catches up without publishing every tick (rtde_server's "do not burst"), and
            # since it keeps real time while servoJ streams (pace_action) it catches up more often:
            # 36 % of the ticks were published in one run on 2 cores, 75 % at load average 8 when
            # it let its clock slip instead. It is host load; at least one package per servoJ span
            # is asked for, enough for the path check below
            assert t1 - t0 >= plan.duration - plan.dt and sel.sum() >= len(plan) / arm.servo_periods
            deviations.append(joint_path_deviation(q[sel], plan.q))
            stretches.append((t1 - t0) / plan.duration)
            t_plan = np.arange(len(plan)) * plan.dt
            planned = np.column_stack([np.interp(ts[sel] - t0, t_plan, plan.q[:, j]) for j in range(6)])
            timing.append(float(np.abs(q[sel] - planned).max()))
        print(f"\nthrough RTDE: pointing error max {summary['pointing_error_mm_max']:.2f} mm (SimArm "
              f"{sim_summary['pointing_error_mm_max']:.2f} mm), target points agree within {target_gap_mm:.3f} mm; "
              f"{len(windows)} plans streamed: max distance of actual q to the planned joint path "
              f"{max(deviations) * 1e3:.3f} mrad (per plan {[round(d * 1e3, 3) for d in deviations]}); "
              f"stream took {min(stretches):.2f}-{max(stretches):.2f} x the plan duration; error against "
              f"the plan clock {max(timing) * 1e3:.1f} mrad (host timing, not asserted)")
        assert max(deviations) <= 1e-3


def test_sim_through_rtde_reports_the_loopback_controllers_timing(tmp_path, capsys):
    from cell.cli import main

    report = tmp_path / "report.json"
    with hang_guard(TEST_TIMEOUT_S):
        rc = main(["sim", "--parts", "nut_g", "--through-rtde", "--runs-dir", str(tmp_path / "runs"),
                   "--report", str(report)])
    assert rc == 0
    timing = json.loads(report.read_text())["loopback_controller_timing"]
    assert timing["period_s"] == 0.002 and timing["cycles"] > 0
    assert 0 <= timing["very_late"] <= timing["late"] <= timing["cycles"]
    assert f"of {timing['cycles']} control cycles" in capsys.readouterr().out
