"""The console's pause on the real driver: UrRtdeArm through the ur-rtde client and the loopback
controller. pause() mid-plan slows the stream to rest along its path and holds (the measured joints
stop, no setpoint far from them), resume() completes the plan at its goal, every measured position
and speed within the joint limits; request_stop() while held ends the plan at rest with ArmFault."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytest.importorskip("rtde_control")
ur_rtde_arm = pytest.importorskip("motion.ur_rtde_arm")

from motion import ArmModel  # noqa: E402
from motion.arm import ArmFault, ArmState  # noqa: E402
from motion.executed import executed_violations  # noqa: E402
from motion.trajectory import JointLimits, TrajectoryPlanner  # noqa: E402
from sim.layout import HOME_Q  # noqa: E402
import loopback_helpers as loopback  # noqa: E402

HOST = "127.0.0.1"
MODEL = ArmModel.from_name("ur5e")


@pytest.fixture(scope="module")
def controller():
    with loopback.relaunching_controller(HOST, []) as ensure:
        yield ensure


@pytest.fixture
def arm(controller):
    with loopback.hang_guard(55.0), loopback.controller_log_on_failure(controller()):
        a = ur_rtde_arm.UrRtdeArm(HOST, MODEL)
        a.connect()
        try:
            yield a
        finally:
            a.close()


def _held_q(arm, after_s: float, over_s: float) -> tuple[np.ndarray, float]:
    """Wait `after_s`, then the joints (rad) and how far they moved over the next `over_s` (rad)."""
    time.sleep(after_s)
    q0 = arm.q()
    time.sleep(over_s)
    return q0, float(np.abs(arm.q() - q0).max())


def test_operator_pause_holds_mid_plan_and_resume_completes_it(arm):
    goal = HOME_Q + np.array([0.9, -0.3, 0.4, 0.0, 0.0, 0.0])
    plan = TrajectoryPlanner(MODEL).joint(arm.q(), goal, 0.5)
    assert loopback.dashboard_one(HOST, "sim servo gap reset") == "Servo gap reset"
    held = {}

    def operator() -> None:
        time.sleep(0.5)
        arm.pause()
        held["q"], held["moved"] = _held_q(arm, 1.5, 1.0)       # the slow-down takes <= 1 s (scaling ramp)
        arm.resume()

    t = threading.Thread(target=operator)
    t0 = time.monotonic()
    t.start()
    report = arm.execute(plan)
    took = time.monotonic() - t0
    t.join()
    assert held["moved"] < 1e-3                                  # held still for 1 s
    assert 0.05 < np.abs(held["q"] - plan.q[0]).max() and np.abs(held["q"] - goal).max() > 0.05   # mid-plan
    assert took > plan.duration + 2.0                            # the plan waited out the pause
    assert np.abs(arm.q() - goal).max() < 1e-3 and report.final_error_rad < 1e-3
    gap, _count = loopback.dashboard_one(HOST, "sim servo gap").split()
    assert float(gap) <= ur_rtde_arm.MAX_SETPOINT_GAP_RAD
    # positions and speeds as measured on the controller's clock; its accelerations are not asserted
    # here: on a loaded host they read over the limit for an unpaused plan too (timestamp jitter);
    # the in-process arm's pause is held to all limits in test_console_api / test_console_browser
    found = executed_violations(report.measured, JointLimits.from_spec(MODEL.spec))
    assert found.position == 0 and found.velocity == 0
    arm.move_to(HOME_Q, speed_fraction=0.3)


def test_a_stop_while_paused_ends_the_plan_at_rest(arm):
    q0 = arm.q()
    plan = TrajectoryPlanner(MODEL).joint(q0, q0 + np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]), 0.5)
    threading.Timer(0.5, arm.pause).start()
    threading.Timer(2.0, arm.request_stop).start()
    with pytest.raises(ArmFault, match="stopped on request"):
        arm.execute(plan)
    q_end = arm.q()
    time.sleep(0.3)
    assert np.abs(arm.q() - q_end).max() < 1e-3 and 0.02 < q_end[0] - q0[0] < 0.9
    assert arm.status().state is ArmState.OK
    arm.resume()
    arm.move_to(HOME_Q, speed_fraction=0.3)
