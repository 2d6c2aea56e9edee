"""SimArm: the Arm protocol on the MuJoCo arm, tracking, and injected faults."""
import numpy as np
import pytest

from motion import ArmModel
from motion.arm import Arm, ArmDisconnected, ArmFault, ArmState, ProtectiveStop
from motion.transforms import make_T
from motion.trajectory import JointGoal, LinearGoal, PoseGoal, TrajectoryPlanner
from sim.layout import HOME_Q
from sim.sim_arm import SimArm
from sim.world import WorldSpec, build_world

TCP = make_T(p=(0.0, 0.0, 0.12))


@pytest.fixture
def arm():
    world = build_world(WorldSpec(resolution=(320, 180), T_flange_tcp=TCP))
    world.set_arm_q(HOME_Q)
    a = SimArm(world, ArmModel.from_name("ur5e", T_flange_tcp=TCP))
    a.connect()
    yield a
    a.close()
    world.close()


def _target_plan(arm, speed=0.5):
    model = arm.model
    T_home = model.fk_tcp(HOME_Q)
    T_hover = T_home.copy()
    T_hover[:3, 3] += (0.08, -0.05, -0.45)
    T_hover[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ np.eye(3)  # tool pointing down
    T_above = T_hover.copy()
    T_above[:3, 3] += (0, 0, 0.04)
    planner = TrajectoryPlanner(model)
    plan = planner.plan(HOME_Q, [PoseGoal(T_above, "above"), LinearGoal(T_hover, "approach")], speed)
    back = planner.plan(plan.q[-1], [LinearGoal(T_above, "retreat"), JointGoal(HOME_Q, "home")], speed)
    return plan, back, T_hover


def test_sim_arm_implements_the_protocol(arm):
    assert isinstance(arm, Arm)
    assert arm.status().state is ArmState.OK
    np.testing.assert_allclose(arm.q(), HOME_Q, atol=1e-9)


def test_home_target_home_ends_on_the_commanded_tcp(arm):
    plan, back, T_hover = _target_plan(arm)
    report = arm.execute(plan)
    err_mm = 1000 * np.linalg.norm(arm.tcp_pose()[:3, 3] - T_hover[:3, 3])
    assert err_mm < 0.5
    assert 0 < report.max_tracking_error_rad < 1e-3      # reported and bounded
    assert report.final_error_rad < 1e-5
    arm.execute(back)
    np.testing.assert_allclose(arm.q(), HOME_Q, atol=1e-5)


def test_protective_stop_mid_plan_latches_until_unlocked(arm):
    plan, _, _ = _target_plan(arm)
    arm.inject_protective_stop(at_plan_time_s=plan.duration / 2)
    with pytest.raises(ProtectiveStop, match="protective stop"):
        arm.execute(plan)
    assert arm.status().state is ArmState.PROTECTIVE_STOP
    q_stopped = arm.q()
    assert np.abs(arm.world.arm_qd()).max() < 1e-3           # at rest
    assert np.abs(q_stopped - plan.q[-1]).max() > 0.05        # did not finish the move
    with pytest.raises(ProtectiveStop, match="unlock"):
        arm.move_to(HOME_Q)
    np.testing.assert_allclose(arm.q(), q_stopped, atol=1e-6)   # nothing moved
    arm.unlock_protective_stop()
    arm.move_to(HOME_Q, speed_fraction=0.2)
    np.testing.assert_allclose(arm.q(), HOME_Q, atol=1e-5)


def test_disconnection_mid_plan_is_reported(arm):
    plan, _, _ = _target_plan(arm)
    arm.inject_disconnect(at_plan_time_s=0.3)
    with pytest.raises(ArmDisconnected):
        arm.execute(plan)
    assert arm.status().state is ArmState.DISCONNECTED
    with pytest.raises(ArmDisconnected):
        arm.q()


def test_frozen_joint_is_a_following_error_fault(arm):
    plan, _, _ = _target_plan(arm)
    arm.inject_frozen_joint(0, from_plan_time_s=0.1)
    with pytest.raises(ArmFault, match="following error"):
        arm.execute(plan)
    assert arm.status().state is ArmState.FAULT


def test_setpoints_outside_limits_are_never_sent(arm):
    plan, _, _ = _target_plan(arm)
    bad_q = plan.q.copy()
    bad_q[len(bad_q) // 2, 2] = 3.5                 # elbow beyond +-pi
    from dataclasses import replace

    with pytest.raises(ArmFault, match="outside its limits"):
        arm.execute(replace(plan, q=bad_q))
    fast = plan.qd.copy()
    fast[5, 0] = 4.0
    with pytest.raises(ArmFault, match="rad/s"):
        arm.execute(replace(plan, qd=fast))
    nan = plan.q.copy()
    nan[3, 1] = np.nan
    with pytest.raises(ArmFault, match="NaN"):
        arm.execute(replace(plan, q=nan))
    np.testing.assert_allclose(arm.q(), HOME_Q, atol=1e-9)     # nothing moved


def test_plan_must_start_where_the_arm_is(arm):
    planner = TrajectoryPlanner(arm.model)
    plan = planner.joint(HOME_Q + 0.1, HOME_Q)
    with pytest.raises(ArmFault, match="re-plan"):
        arm.execute(plan)


def test_collision_with_the_table_stops_the_arm(arm):
    """A plan driving the TCP into the table (the planner's checks bypassed) ends in a stop."""
    planner = TrajectoryPlanner(arm.model)
    T = arm.model.fk_tcp(HOME_Q)
    T[:3, 3] += (0.0, 0.0, -T[2, 3] - 0.05)        # 5 cm below the table top
    with pytest.raises((ProtectiveStop, ArmFault)):
        arm.execute(planner.plan(HOME_Q, [LinearGoal(T, "into table")], 0.3))
    assert arm.status().state in (ArmState.PROTECTIVE_STOP, ArmState.FAULT)
