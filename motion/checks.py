"""Pre-motion checks: every sample of a plan against limits, the workspace box and collisions.

Collision geometry (coal, through Pinocchio's GeometryModel, so one C++ call checks all pairs of a
sample): each DH link k (origin of frame k-1 to origin of frame k) is a capsule of
`ArmSpec.link_radius[k]`; the camera body is a box on the flange; the tool is a capsule from the
flange to the TCP plus a sphere at the TCP. They are checked against the table (a half-space
or a box below `table_top_z`) and configured obstacle boxes, with a clearance margin, and the
camera/tool/wrist against the base column, upper arm and forearm. We use coal rather than a
home-made capsule model because it gives exact capsule-box and box-box distances at ~1 us a
pair, and it ships with `pin`.

Tool speed: the Cartesian speed of every tool point (the flange origin, the TCP / pointer tip,
the camera housing's centre and corners, and any point the cell adds, e.g. the camera's optical
centre) is bounded by `CellGeometry.max_tool_speed_mps`. The UR safety system limits the tool speed
only at the flange and at the (up to two) tool positions configured in the pendant's safety
settings (UR user manual, Safety > Robot Limits: "limited at the tool flange and the center of
the two user-defined tool positions"): `setTcp` from a program does not move them, so a pointer or
camera the pendant does not know about is not speed-limited by the robot at all. The speed is taken from successive sampled positions (what servoJ streams),
through the nominal kinematics (a calibrated robot differs by well under 1 %).

What is not modelled: the real UR's lateral link offsets (the capsules follow the DH polyline),
link-link self-collision between neighbouring links. Frames: base (m).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import coal
import numpy as np
import pinocchio as pin

from motion.arm_spec import N_JOINTS
from motion.errors import PlanRejected
from motion.kinematics import ArmModel
from motion.trajectory import CONTROL_PERIOD_S, JointLimits, Plan, TrajectoryPlanner
from motion.transforms import make_T

_LIMIT_TOL = 1e-6  # relative slack for float round-off on velocity/acceleration limits
_POS_TOL = 1e-9    # rad
DEFAULT_MAX_TOOL_SPEED_MPS = 0.25
"""A tool-point speed for collaborative work (m/s): the reduced speed of ISO 10218-1 (250 mm/s at
the TCP), which UR also uses as its fixed Recovery-mode TCP speed limit. ISO/TS 15066 itself states no speed: it bounds
transferred energy, force and pressure per body region, from which a speed follows only with the
moving mass and a risk assessment; 0.25 m/s is the conservative value to start from."""


@dataclass(frozen=True)
class Box:
    """A box: centre pose T_base_box (4x4, axes = box axes) and full edge lengths `size` (3,) m."""

    T_base_box: np.ndarray
    size: tuple[float, float, float]
    name: str = "obstacle"


@dataclass(frozen=True)
class CameraBody:
    """The camera's body as a box rigidly on the flange: pose T_flange_cambody (4x4), full size
    (m) along the box's own axes. No default: the cell's camera is cell.camera_mount.camera_body."""

    T_flange_cambody: np.ndarray
    size: tuple[float, float, float]


@dataclass(frozen=True)
class ToolPoint:
    """A point rigidly on the flange whose Cartesian speed is bounded: `p_flange` (3,) m."""

    name: str
    p_flange: tuple[float, float, float]


@dataclass(frozen=True)
class CellGeometry:
    """What the checks know of the cell; base frame, metres.

    `workspace_min`/`workspace_max` bound the TCP; the table's top face is the plane
    z = `table_top_z` (a half-space, or a box of `table_size_xy` centred under the base);
    `camera` is the camera body on the flange (None: no camera is checked; the cell passes
    cell.camera_mount.camera_body); `clearance_m` is the minimum distance every body must keep
    from the table, obstacles and (for camera/tool/wrist) the arm's base column, upper arm and
    forearm.
    `max_tool_speed_mps` (m/s) bounds the speed of every tool point (flange, TCP, camera housing
    centre and corners, and `tool_points`); None leaves tool speed unbounded (library default;
    the cell always sets it, `cell.safety.plan_checker`).
    """

    workspace_min: tuple[float, float, float] = (-0.85, -0.85, 0.0)
    workspace_max: tuple[float, float, float] = (0.85, 0.85, 1.0)
    table_top_z: float = 0.0
    table_size_xy: tuple[float, float] | None = None
    obstacles: tuple[Box, ...] = ()
    camera: CameraBody | None = None
    tool_radius: float = 0.01
    clearance_m: float = 0.005
    max_tool_speed_mps: float | None = None
    tool_points: tuple[ToolPoint, ...] = ()

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace_min, float), np.asarray(self.workspace_max, float)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
            raise ValueError(f"workspace box must have min < max per axis (m), got {lo} .. {hi}")
        if not self.clearance_m >= 0.0:
            raise ValueError(f"clearance_m must be >= 0 m, got {self.clearance_m!r}")
        if not self.tool_radius > 0.0:
            raise ValueError(f"tool_radius must be > 0 m, got {self.tool_radius!r}")
        v = self.max_tool_speed_mps
        if v is not None and (isinstance(v, bool) or not np.isfinite(v) or not 0.0 < v <= 5.0):
            raise ValueError(f"max_tool_speed_mps must be in (0, 5] m/s (or None), got {v!r}; "
                             f"{DEFAULT_MAX_TOOL_SPEED_MPS} m/s is the collaborative default")
        for tp in self.tool_points:
            p = np.asarray(tp.p_flange, float)
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                raise ValueError(f"tool point {tp.name!r} must be 3 finite coordinates (m), got {tp.p_flange!r}")


@dataclass(frozen=True)
class CheckReport:
    """Outcome of a passed check: samples checked and the largest fraction of each limit used."""

    samples: int
    max_velocity_fraction: float
    max_acceleration_fraction: float
    max_tool_speed_mps: dict[str, float] = field(default_factory=dict)
    """Peak speed (m/s) of each tool point over the plan (empty when tool speed is unbounded)."""


def _segment_placement(p_a: np.ndarray, p_b: np.ndarray) -> pin.SE3:
    """SE3 whose origin is the midpoint of a-b and whose z axis points from a to b."""
    axis = p_b - p_a
    length = np.linalg.norm(axis)
    z = axis / length if length > 1e-12 else np.array([0.0, 0.0, 1.0])
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(z, x), z])
    return pin.SE3(R, 0.5 * (p_a + p_b))


class PlanChecker:
    """Checks plans for one arm model (with its TCP) in one cell geometry."""

    ARM_LINKS = ("base_column", "upper_arm", "forearm", "wrist1", "wrist2", "wrist3")

    def __init__(self, model: ArmModel, cell: CellGeometry | None = None,
                 limits: JointLimits | None = None) -> None:
        self.model = model
        self.cell = cell if cell is not None else CellGeometry()
        self.limits = limits if limits is not None else JointLimits.from_spec(model.spec)
        self._build_geometry()
        self.tool_point_names, self._tool_points = self._collect_tool_points()

    @property
    def max_tool_speed_mps(self) -> float | None:
        """The tool-point speed bound (m/s), or None when unbounded."""
        return self.cell.max_tool_speed_mps

    def _collect_tool_points(self) -> tuple[tuple[str, ...], np.ndarray]:
        """Names and flange-frame coordinates (M, 3) m of every speed-bounded point (the TCP is
        index 1: check() reads the workspace from it)."""
        names = ["flange", "pointer tip (TCP)"]
        pts = [np.zeros(3), self.model.tcp[:3, 3]]
        cam = self.cell.camera
        if cam is not None:
            T = np.asarray(cam.T_flange_cambody, float)
            half = 0.5 * np.asarray(cam.size, float)
            names.append("camera housing centre")
            pts.append(T[:3, 3])
            for k, signs in enumerate(np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T):
                names.append(f"camera housing corner {k + 1}")
                pts.append(T[:3, :3] @ (signs * half) + T[:3, 3])
        for tp in self.cell.tool_points:
            names.append(tp.name)
            pts.append(np.asarray(tp.p_flange, float))
        return tuple(names), np.array(pts)

    def tool_point_positions(self, q: np.ndarray) -> np.ndarray:
        """(N, M, 3) base-frame positions (m) of the M tool points at the N joint vectors q (N, 6)."""
        T = self.model.fk_many(np.atleast_2d(np.asarray(q, float)))
        return np.einsum("nij,mj->nmi", T[:, :3, :3], self._tool_points) + T[:, None, :3, 3]

    def tool_speeds(self, plan: Plan, positions: np.ndarray | None = None) -> np.ndarray:
        """(N, M) speed (m/s) of each tool point at each sample, from the sampled positions:
        |p_k - p_(k-1)| / dt (the first sample, at rest, is 0). `positions`: tool_point_positions
        of plan.q, when already computed."""
        p = self.tool_point_positions(plan.q) if positions is None else positions
        v = np.zeros(p.shape[:2])
        if len(p) > 1:
            v[1:] = np.linalg.norm(np.diff(p, axis=0), axis=2) / plan.dt
        return v

    # -- geometry --------------------------------------------------------------------------
    def _build_geometry(self) -> None:
        spec, cell = self.model.spec, self.cell
        gm = pin.GeometryModel()
        arm = []
        for k in range(N_JOINTS):
            end = np.array([spec.a[k], 0.0, spec.d[k]])  # origin of DH frame k+1 in joint k+1's frame
            shape = coal.Capsule(float(spec.link_radius[k]), float(np.linalg.norm(end)))
            arm.append(gm.addGeometryObject(pin.GeometryObject(
                self.ARM_LINKS[k], k + 1, _segment_placement(np.zeros(3), end), shape)))
        M_j6_flange = pin.SE3(spec.fixed_link_transform(N_JOINTS - 1))
        tool = []
        p_tcp = self.model.tcp[:3, 3]
        if np.linalg.norm(p_tcp) > 1e-9:
            shape = coal.Capsule(cell.tool_radius, float(np.linalg.norm(p_tcp)))
            tool.append(gm.addGeometryObject(pin.GeometryObject(
                "tool", N_JOINTS, M_j6_flange * _segment_placement(np.zeros(3), p_tcp), shape)))
        tool.append(gm.addGeometryObject(pin.GeometryObject(
            "tcp", N_JOINTS, M_j6_flange * pin.SE3(np.eye(3), p_tcp), coal.Sphere(cell.tool_radius))))
        cam = []
        if cell.camera is not None:
            cam.append(gm.addGeometryObject(pin.GeometryObject(
                "camera", N_JOINTS, M_j6_flange * pin.SE3(cell.camera.T_flange_cambody),
                coal.Box(*map(float, cell.camera.size)))))
        if cell.table_size_xy is None:
            table_shape, table_pose = coal.Halfspace(np.array([0.0, 0.0, 1.0]), cell.table_top_z), \
                pin.SE3.Identity()
        else:
            sx, sy = cell.table_size_xy
            table_shape = coal.Box(float(sx), float(sy), 0.1)
            table_pose = pin.SE3(np.eye(3), np.array([0.0, 0.0, cell.table_top_z - 0.05]))
        table = gm.addGeometryObject(pin.GeometryObject("table", 0, table_pose, table_shape))
        obstacles = [gm.addGeometryObject(pin.GeometryObject(
            ob.name, 0, pin.SE3(np.asarray(ob.T_base_box, float)), coal.Box(*map(float, ob.size))))
            for ob in cell.obstacles]
        movers = arm + tool + cam
        # The base column stands on the table; every other body keeps clear of it.
        for g in movers[1:]:
            gm.addCollisionPair(pin.CollisionPair(g, table))
        for ob in obstacles:
            for g in movers:
                gm.addCollisionPair(pin.CollisionPair(g, ob))
        # Self-collision: camera, tool and the outer wrist against the big proximal links.
        for g in cam + tool + arm[4:]:
            for proximal in arm[:3] if g not in arm else arm[:2]:
                gm.addCollisionPair(pin.CollisionPair(g, proximal))
        self.geometry_model = gm
        self.geometry_data = pin.GeometryData(gm)
        for req in self.geometry_data.collisionRequests:
            req.security_margin = cell.clearance_m
        self._data = self.model.model.createData()

    def collisions(self, q: np.ndarray) -> list[tuple[str, str, float]]:
        """(body, other, distance m) for every pair closer than the clearance at q (6,) rad."""
        m, d, gm, gd = self.model.model, self._data, self.geometry_model, self.geometry_data
        if not pin.computeCollisions(m, d, gm, gd, np.asarray(q, float), False):
            return []
        out = []
        for k, res in enumerate(gd.collisionResults):
            if res.isCollision():
                pair = gm.collisionPairs[k]
                dist = pin.computeDistance(gm, gd, k).min_distance
                out.append((gm.geometryObjects[pair.first].name,
                            gm.geometryObjects[pair.second].name, float(dist)))
        return out

    # -- the check -------------------------------------------------------------------------
    def check(self, plan: Plan) -> CheckReport:
        """Check every sample of `plan`; raise PlanRejected at the earliest failing sample.

        Checks: uniform time step, joint position, velocity and acceleration limits (the arrays
        and the velocity implied by successive positions), TCP inside the workspace box, the
        speed of every tool point (when `max_tool_speed_mps` is set), collisions with the
        clearance margin.
        """
        lim, t, q = self.limits, plan.t, plan.q
        _check_sampling(plan)
        first = _first_limit_violation(plan, lim)
        # geometry only before the first limit violation: a later one cannot be the earliest,
        # and from a non-finite joint vector on there is no pose (FK refuses it)
        n = first[0] if first is not None else len(plan)
        points = self.tool_point_positions(q[:n])      # one FK per sample; [:, 1] is the TCP
        ws = self._first_workspace_violation(points[:, 1])
        if ws is not None and (first is None or ws[0] < first[0]):
            first = ws
        speeds = None
        if self.cell.max_tool_speed_mps is not None:
            speeds = self.tool_speeds(plan, points)
            fast = self._first_tool_speed_violation(speeds)
            if fast is not None and (first is None or fast[0] < first[0]):
                first = fast
        stop = first[0] if first is not None else len(plan)
        for k in range(stop):
            self._refuse_collision(q[k], time_s=float(t[k]), segment=plan.segment_at(k).label)
        if first is not None:
            k, joint, link, reason, detail = first
            raise PlanRejected(reason, detail, time_s=float(t[k]), joint=joint, link=link,
                               segment=plan.segment_at(k).label)
        peaks = {} if speeds is None else {n: float(v) for n, v in zip(self.tool_point_names, speeds.max(axis=0))}
        return CheckReport(len(plan), float(np.max(np.abs(plan.qd) / lim.qd_max)),
                           float(np.max(np.abs(plan.qdd) / lim.qdd_max)), peaks)

    def check_configuration(self, q: np.ndarray) -> None:
        """Check one resting configuration q (6,) rad as `check` checks every sample of a plan, less
        what needs motion: TCP inside the workspace box, no body within the clearance; raises
        PlanRejected ("workspace" or "collision")."""
        ws = self._first_workspace_violation(self.tool_point_positions(np.asarray(q, float)[None])[:, 1])
        if ws is not None:
            _, joint, link, reason, detail = ws
            raise PlanRejected(reason, detail, joint=joint, link=link)
        self._refuse_collision(q)

    def _refuse_collision(self, q: np.ndarray, **where) -> None:
        """PlanRejected("collision", ...) naming the closest pair when a body at q is within the
        clearance; `where` (time_s, segment) locates the sample in a plan."""
        hits = self.collisions(q)
        if hits:
            body, other, dist = min(hits, key=lambda h: h[2])
            raise PlanRejected("collision", f"{body} is {dist * 1e3:.1f} mm from {other} "
                               f"(clearance {self.cell.clearance_m * 1e3:.1f} mm)", link=body, **where)

    def _first_tool_speed_violation(self, speeds: np.ndarray):
        """(sample, None, point name, "tool speed", detail) of the earliest sample where a tool
        point moves faster than the bound (or is not finite), or None."""
        v_max = self.cell.max_tool_speed_mps
        bad = ~(speeds <= v_max * (1 + _LIMIT_TOL))
        if not bad.any():
            return None
        k = int(np.argmax(bad.any(axis=1)))
        m = int(np.argmax(np.where(bad[k], speeds[k], -np.inf))) if np.isfinite(speeds[k]).all() \
            else int(np.argmax(~np.isfinite(speeds[k])))
        name = self.tool_point_names[m]
        return (k, None, name, "tool speed",
                f"the {name} would move at {speeds[k, m]:.4f} m/s (peak {np.nanmax(speeds[:, m]):.4f} m/s), over "
                f"the {v_max:.4f} m/s tool speed limit; the robot's safety system does not limit this point: "
                "lower speed_fraction or plan with motion.checks.ToolSpeedPlanner")

    def _first_workspace_violation(self, p_tcp: np.ndarray):
        """The earliest sample whose TCP position (row of p_tcp (N, 3), m) leaves the box, or None."""
        lo = np.asarray(self.cell.workspace_min, float)
        hi = np.asarray(self.cell.workspace_max, float)
        out = (p_tcp < lo) | (p_tcp > hi)
        if not out.any():
            return None
        k = int(np.argmax(out.any(axis=1)))
        axis = int(np.argmax(out[k]))
        p = p_tcp[k]
        return (k, None, "tcp", "workspace",
                f"TCP {'xyz'[axis]} = {p[axis]:.4f} m is outside the workspace box "
                f"[{lo[axis]:.3f}, {hi[axis]:.3f}] m")


def check_limits(plan: Plan, limits: JointLimits) -> None:
    """The limit part of `PlanChecker.check` (no geometry): uniform sampling, joint position,
    velocity (arrays and successive positions) and acceleration; raises PlanRejected."""
    _check_sampling(plan)
    first = _first_limit_violation(plan, limits)
    if first is not None:
        k, joint, link, reason, detail = first
        raise PlanRejected(reason, detail, time_s=float(plan.t[k]), joint=joint, link=link,
                           segment=plan.segment_at(k).label)


def _check_sampling(plan: Plan) -> None:
    if len(plan) > 1 and np.abs(np.diff(plan.t) - plan.dt).max() > 1e-9:
        raise PlanRejected("sampling", f"samples are not spaced by the control period {plan.dt} s")


def _first_limit_violation(plan: Plan, lim: JointLimits):
    """(sample, joint 1-based, None, reason, detail) of the earliest limit violation, or None."""
    q, qd, qdd = plan.q, plan.qd, plan.qdd
    step_v = np.zeros_like(q)
    if len(q) > 1:
        step_v[1:] = np.abs(np.diff(q, axis=0)) / plan.dt
    tests = (
        ("joint position", (q < lim.q_min - _POS_TOL) | (q > lim.q_max + _POS_TOL), q,
         lambda j: f"[{lim.q_min[j]:.4f}, {lim.q_max[j]:.4f}] rad"),
        ("joint velocity", np.abs(qd) > lim.qd_max * (1 + _LIMIT_TOL), qd,
         lambda j: f"+-{lim.qd_max[j]:.4f} rad/s"),
        ("joint velocity", step_v > lim.qd_max * (1 + _LIMIT_TOL), step_v,
         lambda j: f"+-{lim.qd_max[j]:.4f} rad/s (from successive positions)"),
        ("joint acceleration", np.abs(qdd) > lim.qdd_max * (1 + _LIMIT_TOL), qdd,
         lambda j: f"+-{lim.qdd_max[j]:.4f} rad/s^2"),
    )
    first = None
    for reason, bad, values, bound in tests:
        nonfinite = ~np.isfinite(values)
        bad = bad | nonfinite
        if bad.any():
            k, j = (int(i) for i in np.argwhere(bad)[0])
            if first is None or k < first[0]:
                first = (k, j + 1, None, reason,
                         f"q{j + 1} value {values[k, j]:.4f} is outside {bound(j)}")
    return first


class ToolSpeedPlanner(TrajectoryPlanner):
    """A `TrajectoryPlanner` whose every segment keeps the tool points of `checker` under its
    tool speed bound, so the checker's "tool speed" refusal is a fault, not the normal case.

    A segment planned at `speed_fraction` f whose fastest tool point would exceed `margin` x the
    bound is re-planned with its velocity bound (joint speeds, and a line's TCP speed) capped by
    k = margin x bound / peak, repeatedly, its acceleration and jerk bounds left at f's: the profile
    cruises at the tool speed bound instead of creeping, so it takes about half the time of slowing
    the whole profile down (scaling all of f's bounds, which time-scales it). Should the cap not
    bring the peak under the bound (a profile whose peak is not at cruise), the whole profile is
    slowed down instead: speed fraction f x margin x bound / peak, repeatedly. A line stays a line
    either way; a joint segment keeps its end points (ruckig re-synchronises the joints).
    """

    def __init__(self, model: ArmModel, checker: PlanChecker, dt: float = CONTROL_PERIOD_S["e-series"],
                 margin: float = 0.98, **kwargs) -> None:
        super().__init__(model, dt=dt, **kwargs)
        if not 0.5 <= margin <= 1.0:
            raise ValueError(f"margin must be in [0.5, 1], got {margin!r}")
        self.checker, self.margin = checker, float(margin)

    def joint(self, q_start: np.ndarray, q_goal: np.ndarray, speed_fraction: float = 1.0,
              label: str = "joint", velocity_scale: float = 1.0) -> Plan:
        return self._bounded(super().joint, q_start, q_goal, speed_fraction, label, velocity_scale)

    def linear(self, q_start: np.ndarray, T_base_tcp_goal: np.ndarray, speed_fraction: float = 1.0,
               label: str = "linear", velocity_scale: float = 1.0) -> Plan:
        return self._bounded(super().linear, q_start, T_base_tcp_goal, speed_fraction, label, velocity_scale)

    def _bounded(self, make, start, goal, speed_fraction: float, label: str, velocity_scale: float) -> Plan:
        plan = make(start, goal, speed_fraction, label, velocity_scale)
        v_max = self.checker.max_tool_speed_mps
        if v_max is None:
            return plan
        aim = v_max * self.margin
        for retime in ("velocity", "whole profile"):
            f, k = float(speed_fraction), float(velocity_scale)
            for _ in range(8):
                peak = float(self.checker.tool_speeds(plan).max())
                if peak <= aim:
                    return plan
                if retime == "velocity":
                    k *= aim / peak
                else:
                    f *= aim / peak
                plan = make(start, goal, f, label, k)
            # the peak need not fall in proportion (a profile limited by another bound): the
            # margin is the aim, the limit the checker enforces is the bound
            peak = float(self.checker.tool_speeds(plan).max())
            if peak <= v_max:
                return plan
            plan = make(start, goal, speed_fraction, label, velocity_scale)
        raise PlanRejected("tool speed", f"segment {label!r} still moves a tool point at {peak:.3f} m/s after "
                           f"re-timing to speed fraction {f:.3g} (limit {v_max:.3f} m/s)", segment=label)


def planner_for(model: ArmModel, checker, dt: float) -> TrajectoryPlanner:
    """The planner for plans that `checker` will check: a ToolSpeedPlanner when the checker
    bounds tool speed (has a `max_tool_speed_mps` that is not None: a PlanChecker, or a wrapper
    that passes its attributes through), else a plain TrajectoryPlanner."""
    if getattr(checker, "max_tool_speed_mps", None) is not None:
        return ToolSpeedPlanner(model, checker, dt=dt)
    return TrajectoryPlanner(model, dt=dt)
