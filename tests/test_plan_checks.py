"""Pre-motion checks: limits, workspace box, table, obstacles and the camera body on the flange."""
import dataclasses

import numpy as np
import pytest

from cell.camera_mount import DESIGN_T_FLANGE_CAM, camera_body
from motion import ArmModel
from motion.checks import Box, CameraBody, CellGeometry, PlanChecker
from motion.errors import PlanRejected
from motion.trajectory import JointGoal, LinearGoal, PoseGoal, TrajectoryPlanner, cycle_goals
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
    # Flange 40 mm above the table, pointing down: the wrist clears the table, the D455 on the
    # cell's bracket (its lens 35 mm past the flange face, cell/camera_mount.py) does not.
    plan = plan_to([0.45, 0.1, 0.04], "low")
    with pytest.raises(PlanRejected) as err:
        PlanChecker(MODEL, CellGeometry(camera=camera_body(DESIGN_T_FLANGE_CAM))).check(plan)
    assert err.value.reason == "collision" and err.value.link == "camera"
    # The same plan without a camera body passes: it is the camera that is in the way.
    PlanChecker(MODEL, CellGeometry(camera=None)).check(plan)


def test_a_resting_configuration_is_checked_as_a_plans_samples_are():
    low = plan_to([0.45, 0.1, 0.04], "low").q[-1]             # the camera body in the table
    checker = PlanChecker(MODEL, CellGeometry(camera=camera_body(DESIGN_T_FLANGE_CAM)))
    with pytest.raises(PlanRejected) as err:
        checker.check_configuration(low)
    assert err.value.reason == "collision" and err.value.link == "camera"
    PlanChecker(MODEL, CellGeometry(camera=None)).check_configuration(low)
    box = PlanChecker(MODEL, CellGeometry(workspace_min=(-0.5, -0.5, 0.0), workspace_max=(0.4, 0.5, 0.8)))
    with pytest.raises(PlanRejected, match=r"workspace: TCP x = 0.4500 m is outside the workspace box") as err:
        box.check_configuration(low)
    assert err.value.reason == "workspace" and err.value.link == "tcp"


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


# -- tool speed (issue 13, defect 10) --------------------------------------------------------
# setTcp does not move the UR safety system's tool positions, so the checker bounds the speed of
# every point the cell carries. Each case moves one joint so that a known point is the fastest;
# its speed is computed here independently (forward kinematics of each sample, finite differences).
from cell.config import CellConfig, ConfigError, parse_config  # noqa: E402
from cell.safety import cell_planner, plan_checker  # noqa: E402
from motion.checks import DEFAULT_MAX_TOOL_SPEED_MPS, ToolPoint, ToolSpeedPlanner  # noqa: E402

TIP = ArmModel.from_name("ur5e", T_flange_tcp=make_T(p=[0.0, 0.0, 0.12]))
TIP_PLANNER = TrajectoryPlanner(TIP)
T_FLANGE_CAM = CellConfig().camera_mount_design
EX, EY, EZ = np.eye(3)


def _turn(joint, dq, R=None, p=None):
    """A joint move of one joint by dq rad at speed fraction 0.3, from IK(R, p) or Q_HOME."""
    q0 = Q_HOME.copy() if R is None else TIP.ik(make_T(R, p), Q_HOME)
    q1 = q0.copy()
    q1[joint] += dq
    return TIP_PLANNER.joint(q0, q1, 0.3, label=f"turn q{joint + 1}")


def _speeds(plan, point_in_flange):
    """(N,) speed (m/s) of a flange-frame point from the sampled positions, 0 at the first sample."""
    p = np.array([TIP.fk(q) @ np.append(point_in_flange, 1.0) for q in plan.q])[:, :3]
    v = np.zeros(len(p))
    v[1:] = np.linalg.norm(np.diff(p, axis=0), axis=1) / plan.dt
    return v


# (case, plan, geometry without a limit, the point that must bind: name and flange-frame position)
TOOL_CASES = {
    # tool pointing radially outward, base turning: the pointer tip is farthest from the axis
    "pointer tip": (lambda: _turn(0, 0.6, np.column_stack([EY, EZ, EX]), [0.45, 0.0, 0.5]),
                    lambda: CellGeometry(camera=camera_body(T_FLANGE_CAM)),
                    "pointer tip (TCP)", np.array([0.0, 0.0, 0.12])),
    # tool pointing radially inward: the flange is farthest out
    "flange": (lambda: _turn(0, 0.6, np.column_stack([EY, -EZ, -EX]), [0.6, 0.0, 0.5]),
               lambda: CellGeometry(camera=camera_body(T_FLANGE_CAM)),
               "flange", np.zeros(3)),
    # wrist 3 turning: flange and tip stay on its axis, only the off-axis camera moves
    "camera optical centre": (lambda: _turn(5, 1.0),
                              lambda: CellGeometry(camera=None, tool_points=(
                                  ToolPoint("camera optical centre", tuple(T_FLANGE_CAM[:3, 3])),)),
                              "camera optical centre", T_FLANGE_CAM[:3, 3]),
}


@pytest.mark.parametrize("case", list(TOOL_CASES))
def test_tool_speed_just_over_the_limit_is_refused_just_under_accepted(case):
    make_plan, make_geometry, name, point = TOOL_CASES[case]
    plan = make_plan()
    v = _speeds(plan, point)
    peak = float(v.max())
    assert 0.05 < peak < 1.0   # a real motion, not a point standing still
    geometry = make_geometry()
    over = PlanChecker(TIP, dataclasses.replace(geometry, max_tool_speed_mps=peak * 0.997))
    with pytest.raises(PlanRejected) as err:
        over.check(plan)
    e = err.value
    assert e.reason == "tool speed" and e.link == name and e.segment == plan.segments[0].label
    first = int(np.argmax(v > peak * 0.997))
    assert e.time_s == pytest.approx(plan.t[first])       # at the first sample over the limit
    assert f"{peak:.4f} m/s" in str(e) and name in str(e)
    under = PlanChecker(TIP, dataclasses.replace(geometry, max_tool_speed_mps=peak * 1.003))
    report = under.check(plan)
    assert report.max_tool_speed_mps[name] == pytest.approx(peak, rel=1e-9)
    assert max(report.max_tool_speed_mps.values()) == pytest.approx(peak, rel=1e-9)


def test_camera_housing_corners_are_bounded_too():
    # wrist 3 turning with the D455 housing on the flange: a housing corner is the fastest point
    plan = _turn(5, 1.0)
    checker = PlanChecker(TIP, CellGeometry(camera=camera_body(T_FLANGE_CAM), max_tool_speed_mps=1.0))
    peaks = checker.check(plan).max_tool_speed_mps
    corner = max(peaks, key=peaks.get)
    assert corner.startswith("camera housing corner")
    assert peaks["flange"] < 1e-6 and peaks["pointer tip (TCP)"] < 1e-6
    with pytest.raises(PlanRejected) as err:
        PlanChecker(TIP, CellGeometry(camera=camera_body(T_FLANGE_CAM),
                                      max_tool_speed_mps=peaks[corner] * 0.997)).check(plan)
    assert err.value.link == corner


def test_tool_speed_taken_from_positions_catches_a_tampered_step():
    # qd left as planned, one position sample moved 3 mm sideways: 1.5 m/s at the tip for a period
    plan = TIP_PLANNER.joint(Q_HOME, Q_HOME + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.001]), 0.3)
    q = plan.q.copy()
    k = len(q) // 2
    q[k, 3] += 0.003 / 0.22    # wrist 1 by 3 mm at the tip, 0.22 m from its axis
    checker = PlanChecker(TIP, CellGeometry(camera=None, max_tool_speed_mps=0.25))
    checker.check(plan)
    with pytest.raises(PlanRejected) as err:
        checker.check(dataclasses.replace(plan, q=q))
    assert err.value.reason in ("tool speed", "joint velocity")
    only_speed = PlanChecker(TIP, CellGeometry(camera=None, max_tool_speed_mps=0.25),
                             limits=dataclasses.replace(PlanChecker(TIP).limits, qd_max=np.full(6, 100.0)))
    with pytest.raises(PlanRejected) as err:
        only_speed.check(dataclasses.replace(plan, q=q))
    assert err.value.reason == "tool speed" and err.value.time_s == pytest.approx(plan.t[k])


def test_tool_speed_limit_is_validated():
    for bad in (0.0, -0.1, float("nan"), 6.0):
        with pytest.raises(ValueError, match="max_tool_speed_mps"):
            CellGeometry(max_tool_speed_mps=bad)


def test_tool_speed_planner_retimes_to_the_limit_and_keeps_the_path():
    checker = PlanChecker(TIP, CellGeometry(camera=camera_body(T_FLANGE_CAM), max_tool_speed_mps=0.25))
    fast = _turn(0, 0.6, np.column_stack([EY, EZ, EX]), [0.45, 0.0, 0.5])
    fast = TIP_PLANNER.joint(fast.q[0], fast.q[-1], 1.0, "turn q1")
    with pytest.raises(PlanRejected, match="tool speed"):
        checker.check(fast)
    planner = ToolSpeedPlanner(TIP, checker)
    slow = planner.plan(fast.q[0], [JointGoal(fast.q[-1], "turn q1")], 1.0)
    peaks = checker.check(slow).max_tool_speed_mps
    assert 0.9 * 0.25 < max(peaks.values()) <= 0.98 * 0.25 * (1 + 1e-9)
    assert slow.duration > 2.0 * fast.duration
    assert np.allclose(slow.q[-1], fast.q[-1]) and np.allclose(slow.q[0], fast.q[0])
    # the same joint path: only q1 moves, monotonically (a time-scaled profile)
    assert np.array_equal(slow.q[:, 1:], np.broadcast_to(slow.q[0, 1:], slow.q[:, 1:].shape))
    assert np.all(np.diff(slow.q[:, 0]) >= -1e-12)
    # a straight line keeps its line: re-timed, not re-routed
    T0 = TIP.fk_tcp(Q_HOME)
    T1 = T0.copy()
    T1[:3, 3] += [0.0, 0.15, 0.0]
    slow_line = ToolSpeedPlanner(TIP, PlanChecker(TIP, CellGeometry(camera=None, max_tool_speed_mps=0.1)))
    line = slow_line.plan(Q_HOME, [LinearGoal(T1, "line")], 1.0)
    tips = np.array([TIP.fk_tcp(q)[:3, 3] for q in line.q])
    assert np.abs(tips[:, [0, 2]] - T0[[0, 2], 3]).max() < 1e-6
    assert _speeds(line, np.array([0.0, 0.0, 0.12])).max() <= 0.1 * 0.98 * (1 + 1e-6)


class PeakFloorChecker:
    """The real checker, except that its tool speeds never fall below `floor` (m/s): a profile
    whose peak does not drop in proportion to the speed fraction (seen on a cell's 'above'
    segment: 0.246 m/s after eight re-timings aimed at 0.98 x 0.25 m/s)."""

    def __init__(self, checker: PlanChecker, floor: float) -> None:
        self.checker, self.floor = checker, floor
        self.max_tool_speed_mps = checker.max_tool_speed_mps

    def tool_speeds(self, plan):
        return np.maximum(self.checker.tool_speeds(plan), self.floor)


@pytest.mark.parametrize("floor,accepted", [(0.246, True), (0.2501, False)])
def test_tool_speed_planner_accepts_a_peak_under_the_limit_it_could_not_bring_under_its_margin(floor, accepted):
    checker = PeakFloorChecker(PlanChecker(TIP, CellGeometry(camera=None, max_tool_speed_mps=0.25)), floor)
    planner = ToolSpeedPlanner(TIP, checker)
    goal = Q_HOME + np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0])
    if accepted:
        plan = planner.joint(Q_HOME, goal, 1.0, "above")
        assert np.allclose(plan.q[-1], goal)
    else:
        with pytest.raises(PlanRejected, match=r"segment 'above' still moves a tool point at 0.250 m/s .*"
                                               r"\(limit 0.250 m/s\)"):
            planner.joint(Q_HOME, goal, 1.0, "above")


def test_the_cells_checker_bounds_every_tool_point_by_the_configured_speed():
    cfg = parse_config("[robot]\nmax_tool_speed_mm_s = 180.0\n")
    assert cfg.max_tool_speed_mps == pytest.approx(0.18)
    assert CellConfig().max_tool_speed_mps == DEFAULT_MAX_TOOL_SPEED_MPS == 0.25
    checker = plan_checker(cfg, TIP, T_FLANGE_CAM)
    assert checker.max_tool_speed_mps == pytest.approx(0.18)
    assert {"flange", "pointer tip (TCP)", "camera optical centre"} <= set(checker.tool_point_names)
    planner = cell_planner(cfg, TIP, checker)
    assert isinstance(planner, ToolSpeedPlanner) and planner.dt == pytest.approx(0.002)
    q1 = cfg.home_q + np.array([0.8, 0.0, 0.0, 0.0, 0.0, 0.0])
    plan = planner.plan(cfg.home_q, [JointGoal(q1, "home turn")], cfg.speed_fraction)
    assert max(checker.check(plan).max_tool_speed_mps.values()) <= 0.18
    with pytest.raises(ConfigError, match="max_tool_speed_mm_s"):
        parse_config("[robot]\nmax_tool_speed_mm_s = 2000.0\n")


def test_tool_speed_planner_caps_the_velocity_not_the_whole_profile():
    """Re-timing caps the cruise speed and keeps the ramps: the segment takes less time than the
    same segment slowed down as a whole (all of its bounds scaled) to the same tool speed peak."""
    checker = PlanChecker(TIP, CellGeometry(camera=camera_body(T_FLANGE_CAM), max_tool_speed_mps=0.25))
    q0 = TIP.ik(make_T(np.column_stack([EY, EZ, EX]), [0.45, 0.0, 0.5]), Q_HOME)
    q1 = q0 + np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0])
    capped = ToolSpeedPlanner(TIP, checker).joint(q0, q1, 1.0, "turn q1")
    peak = float(checker.tool_speeds(capped).max())
    assert 0.9 * 0.25 < peak <= 0.25
    f = 1.0
    whole = TIP_PLANNER.joint(q0, q1, f, "turn q1")
    for _ in range(12):             # the whole profile slowed down until its peak is the capped one's
        f *= peak / float(checker.tool_speeds(whole).max())
        whole = TIP_PLANNER.joint(q0, q1, f, "turn q1")
    assert float(checker.tool_speeds(whole).max()) == pytest.approx(peak, rel=0.01)
    assert capped.duration < 0.8 * whole.duration
    checker.check(capped)
