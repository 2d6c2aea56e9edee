"""Pre-motion checks: limits, workspace box, table, obstacles and the camera body on the flange."""
import dataclasses

import numpy as np
import pytest

from motion import ArmModel
from motion.checks import Box, CameraBody, CellGeometry, PlanChecker
from motion.errors import PlanRejected
from motion.trajectory import JointGoal, PoseGoal, TrajectoryPlanner, cycle_goals
from motion.transforms import make_T, rot_x

MODEL = ArmModel.from_name("ur5e")
PLANNER = TrajectoryPlanner(MODEL)
Q_HOME = np.array([0.0, -1.571, 1.571, -1.571, -1.571, 0.0])
DOWN = rot_x(np.pi)  # flange z pointing down (-z of base)


def plan_to(p_base_flange, label="goal"):
    return PLANNER.plan(Q_HOME, [PoseGoal(make_T(DOWN, p_base_flange), label)], 1.0)


def test_cycle_plan_passes_and_reports_limit_use():
    plan = PLANNER.plan(Q_HOME, cycle_goals(Q_HOME, make_T(DOWN, [0.45, 0.15, 0.08]), 0.06,
                                            make_T(DOWN, [0.0, -0.45, 0.25])), 1.0)
    report = PlanChecker(MODEL).check(plan)
    assert report.samples == len(plan)
    assert 0.9 < report.max_velocity_fraction <= 1.0 + 1e-6


def test_goal_below_the_table_is_refused():
    plan = plan_to([0.45, 0.1, -0.05], "below")
    with pytest.raises(PlanRejected) as err:
        PlanChecker(MODEL).check(plan)
    e = err.value
    assert e.reason == "collision" and e.segment == "below"
    assert 0.0 < e.time_s < plan.duration
    assert "table" in str(e) and e.link in ("camera", "tcp", "wrist3", "wrist2", "wrist1")
    # The refusal is at the first sample that comes too close, not at the end.
    k = int(round(e.time_s / plan.dt))
    assert PlanChecker(MODEL).collisions(plan.q[k])
    assert not PlanChecker(MODEL).collisions(plan.q[k - 1])


def test_goal_outside_the_workspace_box_is_refused():
    cell = CellGeometry(workspace_min=(-0.5, -0.5, 0.0), workspace_max=(0.5, 0.5, 0.8))
    plan = plan_to([0.6, 0.0, 0.3], "far")
    with pytest.raises(PlanRejected) as err:
        PlanChecker(MODEL, cell).check(plan)
    assert err.value.reason == "workspace" and err.value.link == "tcp"
    assert "x = " in str(err.value)
    PlanChecker(MODEL).check(plan)  # inside the default box


def test_goal_through_the_camera_body_is_refused():
    # Flange 40 mm above the table, pointing down: the wrist clears the table, the D455 on its
    # 75 mm off-axis bracket (reaching 39.5 mm past the flange face) does not.
    plan = plan_to([0.45, 0.1, 0.04], "low")
    with pytest.raises(PlanRejected) as err:
        PlanChecker(MODEL).check(plan)
    assert err.value.reason == "collision" and err.value.link == "camera"
    # The same plan without a camera body passes: it is the camera that is in the way.
    PlanChecker(MODEL, CellGeometry(camera=None)).check(plan)


def test_obstacle_box_in_the_way_is_refused():
    wall = Box(make_T(p=[0.45, 0.1, 0.25]), (0.05, 0.05, 0.1), name="fixture")
    plan = plan_to([0.45, 0.1, 0.25], "into fixture")
    with pytest.raises(PlanRejected) as err:
        PlanChecker(MODEL, CellGeometry(obstacles=(wall,))).check(plan)
    assert err.value.reason == "collision" and "fixture" in str(err.value)


def test_camera_pose_is_configurable():
    # A camera mounted on the other side of the flange, further out, still hits the table.
    cam = CameraBody(make_T(rot_x(np.pi / 2), [0.0, -0.09, 0.06]), (0.124, 0.029, 0.026))
    checker = PlanChecker(MODEL, CellGeometry(camera=cam))
    q = MODEL.ik(make_T(DOWN, [0.45, 0.1, 0.065]), Q_HOME)
    hits = checker.collisions(q)
    assert hits and {h[0] for h in hits} == {"camera"}


def test_tampered_velocity_is_refused_with_time_and_joint():
    plan = PLANNER.joint(Q_HOME, Q_HOME + np.array([0, 0, 0, 1.0, 0, 0]))
    k = len(plan) // 2
    qd = plan.qd.copy()
    qd[k, 3] = 1.5 * MODEL.spec.qd_max[3]
    bad = dataclasses.replace(plan, qd=qd)
    with pytest.raises(PlanRejected) as err:
        PlanChecker(MODEL).check(bad)
    assert err.value.reason == "joint velocity" and err.value.joint == 4
    assert err.value.time_s == pytest.approx(plan.t[k])


def test_position_jump_and_limits_are_refused():
    plan = PLANNER.joint(Q_HOME, Q_HOME + 0.2)
    q = plan.q.copy()
    q[10:, 1] += 0.05  # a 50 mrad step in one period: 25 rad/s
    with pytest.raises(PlanRejected) as err:
        PlanChecker(MODEL).check(dataclasses.replace(plan, q=q))
    assert err.value.reason == "joint velocity" and err.value.joint == 2
    assert "successive positions" in str(err.value)
    q = plan.q.copy()
    q[5:, 2] = 3.2  # beyond the elbow's +-pi
    with pytest.raises(PlanRejected) as err:
        PlanChecker(MODEL).check(dataclasses.replace(plan, q=q))
    assert err.value.joint == 3 and err.value.time_s == pytest.approx(plan.t[5])
    qdd = plan.qdd.copy()
    qdd[3, 0] = np.nan
    with pytest.raises(PlanRejected) as err:
        PlanChecker(MODEL).check(dataclasses.replace(plan, qdd=qdd))
    assert err.value.reason == "joint acceleration"


def test_uneven_sampling_is_refused():
    plan = PLANNER.joint(Q_HOME, Q_HOME + 0.2)
    t = plan.t.copy()
    t[5:] += 0.001
    with pytest.raises(PlanRejected, match="control period"):
        PlanChecker(MODEL).check(dataclasses.replace(plan, t=t))


def test_cell_geometry_is_validated():
    with pytest.raises(ValueError, match="workspace"):
        CellGeometry(workspace_min=(0, 0, 0), workspace_max=(1, -1, 1))
    with pytest.raises(ValueError, match="clearance"):
        CellGeometry(clearance_m=-0.01)


def test_tcp_tool_is_checked():
    tool = ArmModel.from_name("ur5e", T_flange_tcp=make_T(p=[0, 0, 0.15]))
    checker = PlanChecker(tool)
    # Flange 0.12 m above the table: a 0.15 m tool pointing down goes through it.
    q = tool.ik(make_T(DOWN, [0.45, 0.1, 0.12]), Q_HOME)
    assert {"tool", "tcp"} & {h[0] for h in checker.collisions(q)}
    plan = PLANNER.plan(Q_HOME, [JointGoal(q, "tool down")])
    with pytest.raises(PlanRejected):
        checker.check(plan)
