"""ruckig joint segments, straight-line TCP segments and multi-goal plans: limits and end state."""
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from motion import ArmModel
from motion.errors import PlanRejected
from motion.trajectory import (CONTROL_PERIOD_S, JointGoal, LinearGoal, Plan, PoseGoal,
                               TrajectoryPlanner, cycle_goals, validate_speed_fraction)
from motion.transforms import make_T, rot_x

MODEL = ArmModel.from_name("ur5e", T_flange_tcp=make_T(p=[0.0, 0.0, 0.1]))
PLANNER = TrajectoryPlanner(MODEL)
SPEC = MODEL.spec
Q_HOME = np.array([0.0, -1.571, 1.571, -1.571, -1.571, 0.0])
TOL = 1 + 1e-6

joint_vectors = st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6).map(
    lambda u: np.where(np.array(u) >= 0, np.array(u) * SPEC.q_max, -np.array(u) * SPEC.q_min))
fractions = st.floats(0.05, 1.0)
SETTINGS = settings(max_examples=40, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


def assert_within(plan: Plan, f: float, jerk_slack: float = 0.0) -> None:
    lim = PLANNER.limits.scaled(f)
    assert np.all(plan.q >= lim.q_min - 1e-9) and np.all(plan.q <= lim.q_max + 1e-9)
    assert np.all(np.abs(plan.qd) <= lim.qd_max * TOL)
    assert np.all(np.abs(plan.qdd) <= lim.qdd_max * TOL)
    # Velocity implied by successive positions (what servoJ sees) and jerk implied by acceleration.
    assert np.all(np.abs(np.diff(plan.q, axis=0)) / plan.dt <= lim.qd_max * TOL)
    assert np.all(np.abs(np.diff(plan.qdd, axis=0)) / plan.dt <= lim.qddd_max * TOL + jerk_slack)
    np.testing.assert_allclose(np.diff(plan.t), plan.dt, atol=1e-12)


@SETTINGS
@given(q0=joint_vectors, q1=joint_vectors, f=fractions)
def test_joint_segment_property(q0, q1, f):
    plan = PLANNER.joint(q0, q1, f)
    assert_within(plan, f)
    assert np.array_equal(plan.q[-1], q1) and np.array_equal(plan.q[0], q0)
    assert np.all(plan.qd[-1] == 0.0) and np.all(plan.qdd[-1] == 0.0)
    seg = plan.segments[0]
    # Time-optimal up to rounding the duration to whole control periods.
    assert seg.optimal_duration - 1e-9 <= plan.duration <= seg.optimal_duration + plan.dt + 1e-9


@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(q0=joint_vectors, direction=st.lists(st.floats(-1, 1), min_size=3, max_size=3),
       length=st.floats(0.005, 0.08), f=st.floats(0.2, 1.0))
def test_linear_segment_property(q0, direction, length, f):
    direction = np.array(direction)
    assume(np.linalg.norm(direction) > 0.1)
    T0 = MODEL.fk_tcp(q0)
    T1 = T0.copy()
    T1[:3, 3] += length * direction / np.linalg.norm(direction)
    try:
        plan = PLANNER.linear(q0, T1, f)
    except PlanRejected as err:
        assume(err.reason not in ("unreachable", "singularity"))  # geometric refusals are fine
        raise
    # Jerk from third differences of per-sample IK carries ~8e-12 rad / dt^3 of round-off.
    assert_within(plan, f, jerk_slack=8e-12 / plan.dt**3)
    assert np.all(plan.qd[-1] == 0.0)
    np.testing.assert_allclose(MODEL.fk_tcp(plan.q[-1]), T1, atol=1e-9)
    u = (T1[:3, 3] - T0[:3, 3]) / max(np.linalg.norm(T1[:3, 3] - T0[:3, 3]), 1e-12)
    for q in plan.q[:: max(1, len(plan) // 25)]:
        T = MODEL.fk_tcp(q)
        off = T[:3, 3] - T0[:3, 3]
        assert np.linalg.norm(off - (off @ u) * u) < 1e-9          # on the line
        assert np.abs(T[:3, :3] - T0[:3, :3]).max() < 1e-9           # orientation fixed
    # The TCP speed cap holds too.
    v_tcp = np.linalg.norm(np.diff([MODEL.fk_tcp(q)[:3, 3] for q in plan.q], axis=0), axis=1)
    assert v_tcp.max() / plan.dt <= PLANNER.cartesian_limits.v_max * f * 1.001


def test_cycle_plan_segments_and_end_state():
    T_hover = make_T(rot_x(np.pi), [0.45, 0.15, 0.08])
    T_drop = make_T(rot_x(np.pi), [0.0, -0.45, 0.25])
    plan = PLANNER.plan(Q_HOME, cycle_goals(Q_HOME, T_hover, 0.06, T_drop), 0.5)
    assert plan.labels == ("above", "approach", "retreat", "drop", "home")
    assert [s.kind for s in plan.segments] == ["joint", "linear", "linear", "joint", "joint"]
    assert_within(plan, 0.5)
    assert np.array_equal(plan.q[-1], Q_HOME) and np.all(plan.qd[-1] == 0)
    approach = plan.segments[1]
    np.testing.assert_allclose(MODEL.fk_tcp(plan.q[approach.stop]), T_hover, atol=1e-9)
    # Segments tile the plan and each starts and ends at rest.
    assert plan.segments[0].start == 0 and plan.segments[-1].stop == len(plan) - 1
    for a, b in zip(plan.segments, plan.segments[1:]):
        assert a.stop == b.start
        assert np.all(plan.qd[a.stop] == 0.0) or np.abs(plan.qd[a.stop]).max() < 1e-12
    assert plan.duration == pytest.approx(sum(s.duration for s in plan.segments))
    # The straight lines cost time against a joint move between the same end points.
    assert approach.duration > approach.optimal_duration


def test_cb3_control_period():
    planner = TrajectoryPlanner(MODEL, dt=CONTROL_PERIOD_S["cb3"])
    plan = planner.joint(Q_HOME, Q_HOME + 0.3, 1.0)
    np.testing.assert_allclose(np.diff(plan.t), 0.008, atol=1e-12)
    assert np.array_equal(plan.q[-1], Q_HOME + 0.3)


def test_speed_fraction_scales_time():
    fast = PLANNER.joint(Q_HOME, Q_HOME + 0.8, 1.0)
    slow = PLANNER.joint(Q_HOME, Q_HOME + 0.8, 0.25)
    # Limits scaled (v f, a f^2, j f^3) stretch time by 1/f exactly (before rounding to dt).
    assert slow.segments[0].optimal_duration == pytest.approx(4 * fast.segments[0].optimal_duration,
                                                              rel=1e-6)


@pytest.mark.parametrize("bad", [0.0, -0.5, 1.01, float("nan"), float("inf")])
def test_speed_fraction_is_validated(bad):
    with pytest.raises(ValueError, match="speed_fraction"):
        validate_speed_fraction(bad)
    with pytest.raises(ValueError, match="speed_fraction"):
        PLANNER.joint(Q_HOME, Q_HOME + 0.1, bad)


def test_goals_outside_limits_or_unreachable_are_rejected():
    q_bad = Q_HOME.copy()
    q_bad[2] = 3.5  # elbow limit is +-pi
    with pytest.raises(PlanRejected) as err:
        PLANNER.joint(Q_HOME, q_bad)
    assert err.value.reason == "joint position" and err.value.joint == 3
    with pytest.raises(PlanRejected) as err:
        PLANNER.plan(Q_HOME, [PoseGoal(make_T(p=[2.0, 0, 0.3]), "far")])
    assert err.value.reason == "unreachable" and err.value.segment == "far"


def test_linear_goal_must_keep_orientation():
    T = MODEL.fk_tcp(Q_HOME) @ make_T(rot_x(0.2))
    with pytest.raises(ValueError, match="orientation"):
        PLANNER.plan(Q_HOME, [LinearGoal(T)])


def test_linear_segment_through_the_base_axis_is_refused():
    # A line through the cylinder around the base axis that the shoulder offset cannot reach.
    q0 = MODEL.ik_tcp(make_T(rot_x(np.pi), [0.3, 0.0, 0.4]), Q_HOME)
    T1 = MODEL.fk_tcp(q0)
    T1[:3, 3] = [-0.3, 0.0, 0.4]
    with pytest.raises(PlanRejected) as err:
        PLANNER.linear(q0, T1)
    assert err.value.reason in ("unreachable", "singularity")


def test_concatenate_refuses_gaps():
    a = PLANNER.joint(Q_HOME, Q_HOME + 0.1)
    b = PLANNER.joint(Q_HOME + 0.2, Q_HOME)
    with pytest.raises(ValueError, match="does not start"):
        Plan.concatenate([a, b])
    joined = PLANNER.plan(Q_HOME, [JointGoal(Q_HOME + 0.1, "a"), JointGoal(Q_HOME, "b")])
    assert len(joined) == len(a) + len(PLANNER.joint(Q_HOME + 0.1, Q_HOME)) - 1


def test_random_sweep_joint_and_linear_segments():
    """Seeded sweep over the whole joint range (hypothesis favours small, simple examples)."""
    rng = np.random.default_rng(7)
    linear_ok = 0
    for _ in range(15):
        q0, q1 = rng.uniform(SPEC.q_min, SPEC.q_max, size=(2, 6))
        f = rng.uniform(0.05, 1.0)
        plan = PLANNER.joint(q0, q1, f)
        assert_within(plan, f)
        assert np.array_equal(plan.q[-1], q1) and np.all(plan.qd[-1] == 0)
        T1 = MODEL.fk_tcp(q0)
        T1[:3, 3] += rng.uniform(-0.05, 0.05, 3)
        try:
            line = PLANNER.linear(q0, T1, max(f, 0.3))
        except PlanRejected as err:
            assert err.reason in ("unreachable", "singularity"), err
            continue
        assert_within(line, max(f, 0.3), jerk_slack=8e-12 / line.dt**3)
        np.testing.assert_allclose(MODEL.fk_tcp(line.q[-1]), T1, atol=1e-9)
        linear_ok += 1
    assert linear_ok >= 5
