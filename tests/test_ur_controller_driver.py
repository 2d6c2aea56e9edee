"""`motion.ur_rtde_arm.UrRtdeArm` (the real driver, unmodified) against the loopback controller,
through the real ur-rtde client: connect, read q, stream a ruckig plan, moveJ home, protective
stop mid-plan and recovery, controller killed mid-move, reconnect.

Skipped while the driver module does not exist. Same rules as tests/test_ur_controller.py: one
controller at a time on the fixed ports, faulthandler guards every test against hangs.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytest.importorskip("rtde_control")
ur_rtde_arm = pytest.importorskip("motion.ur_rtde_arm")

from motion import ArmModel  # noqa: E402
from motion.arm import ArmDisconnected, ArmFault, ArmState, EmergencyStop, ProtectiveStop  # noqa: E402
from motion.trajectory import TrajectoryPlanner  # noqa: E402
from sim.layout import HOME_Q  # noqa: E402
import loopback_helpers as loopback  # noqa: E402

HOST = "127.0.0.1"
PSTOP_HOLD_S = 0.5
MODEL = ArmModel.from_name("ur5e")


@pytest.fixture(autouse=True)
def hang_guard():
    with loopback.hang_guard(55.0):
        yield


@pytest.fixture(scope="module")
def controller():
    with loopback.relaunching_controller(HOST, ["--protective-stop-hold", str(PSTOP_HOLD_S), "-v"]) as ensure:
        yield ensure


@pytest.fixture
def arm(controller):
    with loopback.controller_log_on_failure(controller()):
        a = ur_rtde_arm.UrRtdeArm(HOST, MODEL)
        a.connect()
        try:
            yield a
        finally:
            a.close()


def _dashboard(cmd: str) -> str:
    return loopback.dashboard_one(HOST, cmd)


def test_driver_connects_and_reads_q(arm):
    assert arm.status().state is ArmState.OK
    assert np.abs(arm.q() - HOME_Q).max() < 2e-3
    assert np.allclose(arm.flange_pose(), MODEL.fk(arm.q()), atol=1e-4)


def test_driver_streams_a_ruckig_plan_and_homes(arm):
    planner = TrajectoryPlanner(MODEL)
    goal = HOME_Q + np.array([0.3, -0.2, 0.25, 0.2, -0.3, 0.4])
    plan = planner.joint(arm.q(), goal, speed_fraction=0.5)
    report = arm.execute(plan)
    print(f"\nUrRtdeArm.execute: {report}")
    assert np.abs(arm.q() - goal).max() < 1e-3
    assert report.final_error_rad < 1e-3
    assert report.max_tracking_error_rad < 0.05
    arm.move_to(HOME_Q, speed_fraction=0.2)
    assert np.abs(arm.q() - HOME_Q).max() < 1e-3


def test_driver_protective_stop_mid_plan_and_recovery(arm):
    plan = TrajectoryPlanner(MODEL).joint(arm.q(), HOME_Q + np.array([0.8, 0, 0, 0, 0, 0]), 0.3)
    threading.Timer(0.5, lambda: _dashboard("sim protective stop test injection")).start()
    with pytest.raises(ProtectiveStop):
        arm.execute(plan)
    assert arm.status().state is ArmState.PROTECTIVE_STOP
    q_stop = arm.q()
    time.sleep(0.3)
    assert np.abs(arm.q() - q_stop).max() < 1e-3                 # nothing moves while stopped
    time.sleep(PSTOP_HOLD_S)
    arm.unlock_protective_stop()
    assert arm.status().state is ArmState.OK
    arm.move_to(HOME_Q, speed_fraction=0.2)
    assert np.abs(arm.q() - HOME_Q).max() < 1e-3


def test_driver_pause_held_2s_mid_plan_then_play_never_lurches(arm):
    """Issue 13 acceptance: a pendant pause held 2 s in the middle of a plan, then play. On the
    controller side, no servoJ setpoint received is more than 0.05 rad (plus the setpoint's own
    step, one servoJ span of the plan) from the measured joints; the move completes (or faults
    cleanly with a typed error) and the arm ends at rest."""
    from motion.arm import ArmError

    goal = HOME_Q + np.array([0.9, -0.3, 0.4, 0.0, 0.0, 0.0])
    plan = TrajectoryPlanner(MODEL).joint(arm.q(), goal, 0.5)
    assert _dashboard("sim servo gap reset") == "Servo gap reset"
    threading.Timer(0.5, lambda: _dashboard("sim pendant pause")).start()
    threading.Timer(2.5, lambda: _dashboard("sim pendant play")).start()
    t0 = time.monotonic()
    try:
        report = arm.execute(plan)
        completed = True
    except ArmError as err:                                  # a clean, typed fault is allowed
        print(f"\npause/play: faulted cleanly: {type(err).__name__}: {err}")
        completed = False
    took = time.monotonic() - t0
    gap, count = _dashboard("sim servo gap").split()
    print(f"\npause 2 s then play: {count} setpoints, max |setpoint - actual q| {float(gap):.4f} rad "
          f"(bound {ur_rtde_arm.MAX_SETPOINT_GAP_RAD}); took {took:.2f} s for a {plan.duration:.2f} s plan")
    assert int(count) > 100
    assert float(gap) <= ur_rtde_arm.MAX_SETPOINT_GAP_RAD + _span_step(arm, plan)
    assert took > plan.duration + 1.5                       # the plan really waited out the pause
    if completed:
        assert np.abs(arm.q() - goal).max() < 1e-3 and report.final_error_rad < 1e-3
    arm.move_to(HOME_Q, speed_fraction=0.2)


def test_driver_program_stopped_mid_plan_is_a_fault_and_recover_restarts_it(arm):
    plan = TrajectoryPlanner(MODEL).joint(arm.q(), HOME_Q + np.array([0.8, 0, 0, 0, 0, 0]), 0.3)
    threading.Timer(0.5, lambda: _dashboard("sim pendant stop")).start()
    with pytest.raises(ur_rtde_arm.ProgramStopped):
        arm.execute(plan)
    assert arm.status().state is ArmState.FAULT
    assert np.abs(arm.q() - plan.q[-1]).max() > 0.1          # it really did not get there
    arm.recover()
    assert arm.status().state is ArmState.OK
    assert np.allclose(arm._control.getTCPOffset(), ur_rtde_arm.pose_vector_from_T(MODEL.tcp), atol=1e-9)
    arm.move_to(HOME_Q, speed_fraction=0.2)
    assert np.abs(arm.q() - HOME_Q).max() < 1e-3


def test_driver_safeguard_stop_is_reported_as_such_and_needs_the_safeguard_reset(arm):
    plan = TrajectoryPlanner(MODEL).joint(arm.q(), HOME_Q + np.array([0.8, 0, 0, 0, 0, 0]), 0.3)
    threading.Timer(0.5, lambda: _dashboard("sim safeguard stop light curtain")).start()
    try:
        with pytest.raises(ur_rtde_arm.SafeguardStop, match="safeguard"):
            arm.execute(plan)
        st = arm.status()
        assert st.state is ArmState.FAULT and "safeguard" in st.fault
        with pytest.raises(ur_rtde_arm.SafeguardStop, match="reset the safeguard"):
            arm.recover()                                   # no operator: instructions, no unlock
        assert "SAFEGUARD_STOP" in _dashboard("safetymode")
    except BaseException:
        _dashboard("sim safeguard reset")                   # leave the controller usable for the rest
        raise
    arm.operator = lambda prompt: _dashboard("sim safeguard reset") == "Safeguard reset"
    arm.recover()
    assert arm.status().state is ArmState.OK
    arm.move_to(HOME_Q, speed_fraction=0.2)


def test_recover_returns_with_the_arm_at_rest_after_a_program_stop_at_full_speed(arm):
    # a stopped program's arm brakes on its own (the loopback: 4 rad/s^2, 0.75 s from 3 rad/s);
    # the cell plans its way home from q() right after recover(), so q() must not move on
    plan = TrajectoryPlanner(MODEL).joint(arm.q(), HOME_Q + np.array([2.5, 0, 0, 0, 0, 0]), 1.0)
    threading.Timer(0.6, lambda: _dashboard("sim pendant stop")).start()
    with pytest.raises(ur_rtde_arm.ProgramStopped):
        arm.execute(plan)
    arm.recover()
    assert np.abs(arm._receive.getActualQd()).max() < ur_rtde_arm.REST_SPEED_RAD_S
    q_after = arm.q()
    time.sleep(0.3)
    assert np.abs(arm.q() - q_after).max() < ur_rtde_arm.START_TOLERANCE_RAD
    arm.move_to(HOME_Q, speed_fraction=0.5)                  # a plan from q() is accepted
    assert np.abs(arm.q() - HOME_Q).max() < 1e-3


def test_driver_local_control_stops_the_program_and_recovery_says_remote(arm):
    plan = TrajectoryPlanner(MODEL).joint(arm.q(), HOME_Q + np.array([0.5, 0, 0, 0, 0, 0]), 0.3)
    threading.Timer(0.4, lambda: _dashboard("sim local")).start()
    try:
        with pytest.raises(ur_rtde_arm.ProgramStopped):
            arm.execute(plan)
        arm.recovery_timeout_s = 3.0
        with pytest.raises(ArmFault, match="Remote"):
            arm.recover()                                   # the upload is ignored in Local control
    finally:
        _dashboard("sim remote")
    arm.recover()
    assert arm.status().state is ArmState.OK
    arm.move_to(HOME_Q, speed_fraction=0.2)


def test_driver_watchdog_stops_the_robot_when_the_host_stalls(arm):
    """The streaming host stalls (1.5 / WATCHDOG_HZ + 0.2 s) in the middle of a plan: the controller's
    watchdog (armed by execute) stops the program; the driver reports a typed error."""
    plan = TrajectoryPlanner(MODEL).joint(arm.q(), HOME_Q + np.array([0.8, 0, 0, 0, 0, 0]), 0.3)
    real = arm._control

    class Stalling:                                         # the host freezes at the 200th servoJ
        def __init__(self):
            self.n = 0

        def servoJ(self, *args):
            self.n += 1
            if self.n == 200:
                time.sleep(1.5 / ur_rtde_arm.WATCHDOG_HZ + 0.2)
            return real.servoJ(*args)

        def __getattr__(self, name):
            return getattr(real, name)

    arm._control = Stalling()
    try:
        with pytest.raises(ur_rtde_arm.ProgramStopped):
            arm.execute(plan)
    finally:
        arm._control = real
    assert "watchdog" in _dashboard("sim fault")
    arm.recover()
    assert arm.status().state is ArmState.OK
    arm.move_to(HOME_Q, speed_fraction=0.2)


def _span_step(arm, plan) -> float:
    """The largest step (rad) between two of the plan's samples one servoJ span apart: how far a
    setpoint may lead the one the arm is pursuing."""
    return float(np.max(np.abs(np.diff(plan.q, axis=0)))) * arm.servo_periods


def _servo_received() -> tuple[float, int]:
    """(largest |setpoint - actual q| at receipt, rad; setpoints received) since the last reset."""
    gap, count = _dashboard("sim servo gap").split()
    return float(gap), int(count)


def test_driver_speed_slider_slows_the_stream_and_every_setpoint_stays_near_the_arm(arm):
    rtde_io = pytest.importorskip("rtde_io")
    goal = HOME_Q + np.array([0.6, -0.2, 0.3, 0.0, 0.0, 0.0])
    plan = TrajectoryPlanner(MODEL).joint(arm.q(), goal, 0.5)
    io = rtde_io.RTDEIOInterface(HOST)
    try:
        assert io.setSpeedSlider(0.5)
        deadline = time.monotonic() + 2.0
        while abs(arm.status().speed_scaling - 0.5) > 1e-9 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert arm.status().speed_scaling == pytest.approx(0.5)
        assert _dashboard("sim servo gap reset") == "Servo gap reset"
        t0 = time.monotonic()
        report = arm.execute(plan)
        took = time.monotonic() - t0
        gap, count = _servo_received()
        print(f"\nslider 0.5: {took:.2f} s for a {plan.duration:.2f} s plan, {count} setpoints, max gap {gap:.4f} rad")
        assert took > 1.6 * plan.duration                      # the plan clock followed the slider
        assert count > 1.6 * (len(plan) - 1) / arm.servo_periods   # every span got a (slower) setpoint
        assert gap <= ur_rtde_arm.MAX_SETPOINT_GAP_RAD + _span_step(arm, plan)
        assert np.abs(arm.q() - goal).max() < 1e-3 and report.final_error_rad < 1e-3
    finally:
        io.setSpeedSlider(1.0)
        io.disconnect()
    arm.move_to(HOME_Q, speed_fraction=0.3)


def test_driver_refused_plans_send_the_controller_nothing(arm):
    planner = TrajectoryPlanner(MODEL)
    q = arm.q()
    assert _dashboard("sim servo gap reset") == "Servo gap reset"
    with pytest.raises(ArmFault, match="re-plan from arm.q"):          # does not start at the arm
        arm.execute(planner.joint(q + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.01]), q))
    past = MODEL.spec.q_max.copy()
    past[0] += 0.05                                                   # one joint past its limit
    start = np.clip(q, MODEL.spec.q_min, MODEL.spec.q_max)
    bad = planner.joint(start, start, 0.5)
    bad.q[len(bad) // 2:, 0] = past[0]
    with pytest.raises(ArmFault, match="nothing was sent"):
        arm.execute(bad)
    cb3 = TrajectoryPlanner(MODEL, dt=0.008).joint(q, q + 0.05)
    with pytest.raises(ArmFault, match="0.008"):                     # wrong control period
        arm.execute(cb3)
    assert _servo_received()[1] == 0
    assert np.abs(arm.q() - q).max() < 1e-4 and arm.status().state is ArmState.OK


def test_driver_with_the_cells_checker_refuses_a_collision_and_sends_nothing(arm):
    from motion.checks import PlanChecker
    from motion.trajectory import PoseGoal
    from motion.transforms import make_T, rot_x

    arm.close()                                    # one control interface at a time
    checked = ur_rtde_arm.UrRtdeArm(HOST, MODEL, checker=PlanChecker(MODEL))
    checked.connect()
    try:
        assert _dashboard("sim servo gap reset") == "Servo gap reset"
        into_table = TrajectoryPlanner(MODEL).plan(checked.q(), [PoseGoal(make_T(rot_x(np.pi), [0.45, 0.1, -0.05]))])
        with pytest.raises(ArmFault, match="nothing was sent") as err:
            checked.execute(into_table)
        assert "collision" in str(err.value)
        assert _servo_received()[1] == 0
    finally:
        checked.close()


def test_driver_stop_decelerates_along_the_path_on_the_controller(arm):
    q0 = arm.q()
    goal = q0 + np.array([1.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    plan = TrajectoryPlanner(MODEL).joint(q0, goal, 0.6)
    threading.Timer(0.6, arm.stop).start()
    with pytest.raises(ArmFault, match="stopped on request"):
        arm.execute(plan)
    q_end = arm.q()
    time.sleep(0.2)
    assert np.abs(arm.q() - q_end).max() < 1e-3                       # at rest
    assert 0.05 < q_end[0] - q0[0] < 1.2 - 0.1                        # under way, well short of the goal
    assert np.abs(q_end[1:] - q0[1:]).max() < 1e-3                    # on the path: only joint 1 moved
    assert arm.status().state is ArmState.OK                          # a controlled stop, not a fault
    arm.move_to(HOME_Q, speed_fraction=0.3)


def test_driver_emergency_stop_mid_plan_is_reported_and_nothing_moves(controller, arm):
    plan = TrajectoryPlanner(MODEL).joint(arm.q(), HOME_Q + np.array([0.8, 0, 0, 0, 0, 0]), 0.3)
    threading.Timer(0.5, lambda: _dashboard("sim emergency stop test injection")).start()
    try:
        with pytest.raises(EmergencyStop):
            arm.execute(plan)
        assert arm.status().state is ArmState.EMERGENCY_STOP
        q_stop = arm.q()
        time.sleep(0.3)
        assert np.abs(arm.q() - q_stop).max() < 1e-3
        with pytest.raises(EmergencyStop):
            arm.execute(TrajectoryPlanner(MODEL).joint(q_stop, HOME_Q, 0.3))
    finally:
        controller().stop()                     # the next test gets a fresh, powered controller


# last: its abandoned control interface may reconnect to the next controller inside ur-rtde
def test_driver_reports_a_killed_controller_and_reconnects(controller, arm):
    proc = controller()
    plan = TrajectoryPlanner(MODEL).joint(arm.q(), HOME_Q + np.array([0.6, 0, 0, 0, 0, 0]), 0.3)
    threading.Timer(0.5, proc.kill).start()
    t = time.monotonic()
    with pytest.raises(ArmDisconnected):
        arm.execute(plan)
    print(f"\nUrRtdeArm reported the disconnection {time.monotonic() - t - 0.5:.3f} s after the kill")
    assert arm.status().state is ArmState.DISCONNECTED
    controller()
    arm.connect()
    assert arm.status().state is ArmState.OK
    assert np.abs(arm.q() - HOME_Q).max() < 2e-3
    # the abandoned stream's servoJ returns once ur-rtde's own reconnect ends; its thread then
    # disconnects that interface (wait, so it cannot reach into a later test's controller)
    for t in [t for t in threading.enumerate() if t.name == "ur_rtde:stream"]:
        t.join(15.0)
        assert not t.is_alive()
