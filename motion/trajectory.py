"""Jerk-limited trajectories (ruckig) sampled at the controller's period, and multi-goal plans.

Every segment starts and ends at rest. Joint segments are ruckig's time-optimal, synchronised
rest-to-rest profiles with the duration rounded up to a whole number of control periods.
Linear segments move the TCP on a straight line with fixed orientation: ruckig
time-parameterises the path length s (limits derived from the joint limits through the Jacobian
and capped by TCP speed limits), IK gives q per sample, and the sampled q, qd, qdd, qddd are
re-checked against the joint limits (the path limits are tightened and the segment re-timed
until they hold).

Units: s, rad, rad/s, rad/s^2, rad/s^3, m. Arrays of joint values are (N, 6).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence, Union

import numpy as np
from ruckig import DurationDiscretization, InputParameter, Result, Ruckig, Trajectory

from motion.arm_spec import N_JOINTS, ArmSpec
from motion.errors import PlanRejected
from motion.kinematics import ArmModel, Unreachable
from motion.transforms import rotation_angle_between

CONTROL_PERIOD_S = {"e-series": 0.002, "cb3": 0.008}
"""Controller periods (s): UR e-Series 500 Hz, CB3 125 Hz."""

_OK = (Result.Working, Result.Finished)
_RETIME_ATTEMPTS = 12  # slow-downs of a linear segment before its limit violation is reported
_LIMIT_TOL = 1e-6  # relative slack on sampled limits (float round-off)
_IK_EPS = 1e-12    # rad, round-off of the per-sample IK of linear segments
_MAX_LINE_S = 60.0  # s; a line slower than this is next to a singularity
_MAX_STRETCH = 4.0  # a linear segment needing more re-timing than this jumps (singularity)


def validate_speed_fraction(speed_fraction: float) -> float:
    """The global speed fraction as a float in (0, 1]; raises ValueError otherwise."""
    f = float(speed_fraction)
    if not (math.isfinite(f) and 0.0 < f <= 1.0):
        raise ValueError(f"speed_fraction must be in (0, 1], got {speed_fraction!r}")
    return f


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits, each (6,): position (rad), velocity, acceleration, jerk (rad/s^k)."""

    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    qdd_max: np.ndarray
    qddd_max: np.ndarray

    @classmethod
    def from_spec(cls, spec: ArmSpec) -> "JointLimits":
        return cls(spec.q_min, spec.q_max, spec.qd_max, spec.qdd_max, spec.qddd_max)

    def scaled(self, speed_fraction: float) -> "JointLimits":
        """Limits of the same motion run f times slower: vel * f, acc * f^2, jerk * f^3."""
        f = validate_speed_fraction(speed_fraction)
        return replace(self, qd_max=self.qd_max * f, qdd_max=self.qdd_max * f**2,
                       qddd_max=self.qddd_max * f**3)

    def velocity_capped(self, velocity_scale: float) -> "JointLimits":
        """The same limits with only the velocity bound times `velocity_scale` in (0, 1]: a profile
        that cruises slower but ramps as fast (acceleration and jerk bounds unchanged)."""
        return replace(self, qd_max=self.qd_max * _velocity_scale(velocity_scale))


@dataclass(frozen=True)
class CartesianLimits:
    """TCP limits for linear segments: speed (m/s), acceleration (m/s^2), jerk (m/s^3).

    Defaults follow ur_rtde's moveL defaults (0.25 m/s, 1.2 m/s^2).
    """

    v_max: float = 0.25
    a_max: float = 1.2
    j_max: float = 12.0

    def scaled(self, speed_fraction: float) -> "CartesianLimits":
        f = validate_speed_fraction(speed_fraction)
        return CartesianLimits(self.v_max * f, self.a_max * f**2, self.j_max * f**3)

    def velocity_capped(self, velocity_scale: float) -> "CartesianLimits":
        """The speed bound times `velocity_scale` in (0, 1]; acceleration and jerk unchanged."""
        return CartesianLimits(self.v_max * _velocity_scale(velocity_scale), self.a_max, self.j_max)


def _velocity_scale(k: float) -> float:
    k = float(k)
    if not (math.isfinite(k) and 0.0 < k <= 1.0):
        raise ValueError(f"velocity_scale must be in (0, 1], got {k!r}")
    return k


@dataclass(frozen=True)
class Segment:
    """One segment of a plan: samples `start..stop` (inclusive) of the plan's arrays.

    `kind` is "joint" or "linear"; `duration` (s) is the sampled duration; `optimal_duration`
    (s) is ruckig's continuous time-optimal rest-to-rest duration between the segment's end
    points in joint space under the same limits (so duration / optimal_duration is 1 up to one
    control period for joint segments, and the cost of the straight line for linear ones).
    """

    label: str
    kind: str
    start: int
    stop: int
    duration: float
    optimal_duration: float


@dataclass(frozen=True, eq=False)
class Plan:
    """A time-parameterised joint trajectory sampled every `dt` seconds.

    t (N,) s from 0; q, qd, qdd (N, 6) rad, rad/s, rad/s^2; `segments` in order.
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    dt: float
    segments: tuple[Segment, ...]
    speed_fraction: float = 1.0

    def __post_init__(self) -> None:
        n = self.t.shape[0]
        for name in ("q", "qd", "qdd"):
            arr = getattr(self, name)
            if arr.shape != (n, N_JOINTS):
                raise ValueError(f"Plan.{name} must be ({n}, 6), got {arr.shape}")
        if n == 0:
            raise ValueError("a plan needs at least one sample")

    def __len__(self) -> int:
        return self.t.shape[0]

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    @property
    def optimal_duration(self) -> float:
        return float(sum(s.optimal_duration for s in self.segments))

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(s.label for s in self.segments)

    @property
    def q_start(self) -> np.ndarray:
        return self.q[0].copy()

    @property
    def q_goal(self) -> np.ndarray:
        return self.q[-1].copy()

    def segment_at(self, index: int) -> Segment:
        """The segment that sample `index` belongs to (a shared end sample goes to the earlier)."""
        for seg in self.segments:
            if seg.start <= index <= seg.stop:
                return seg
        raise IndexError(f"sample {index} outside the plan's {len(self)} samples")

    @staticmethod
    def concatenate(plans: Sequence["Plan"]) -> "Plan":
        """Plans joined end to start; each must start where the previous one ends (at rest)."""
        if not plans:
            raise ValueError("nothing to concatenate")
        dt = plans[0].dt
        ts, qs, qds, qdds, segs = [plans[0].t], [plans[0].q], [plans[0].qd], [plans[0].qdd], []
        segs.extend(plans[0].segments)
        offset_t, offset_i = plans[0].duration, len(plans[0]) - 1
        for p in plans[1:]:
            if p.dt != dt:
                raise ValueError(f"plans sampled at different periods ({dt} s and {p.dt} s)")
            if np.abs(p.q[0] - qs[-1][-1]).max() > 1e-9:
                raise ValueError("a plan does not start where the previous one ends")
            ts.append(p.t[1:] + offset_t)
            qs.append(p.q[1:])
            qds.append(p.qd[1:])
            qdds.append(p.qdd[1:])
            for s in p.segments:
                segs.append(replace(s, start=s.start + offset_i, stop=s.stop + offset_i))
            offset_t += p.duration
            offset_i += len(p) - 1
        return Plan(np.concatenate(ts), np.vstack(qs), np.vstack(qds), np.vstack(qdds), dt,
                    tuple(segs), plans[0].speed_fraction)


@dataclass(frozen=True)
class JointGoal:
    """Joint-space move to q (6,) rad."""

    q: np.ndarray
    label: str = "joint"


@dataclass(frozen=True)
class PoseGoal:
    """Joint-space move to the IK solution of T_base_tcp nearest the current q."""

    T_base_tcp: np.ndarray
    label: str = "pose"


@dataclass(frozen=True)
class LinearGoal:
    """Straight-line TCP move to T_base_tcp; its orientation must equal the current one."""

    T_base_tcp: np.ndarray
    label: str = "linear"


Goal = Union[JointGoal, PoseGoal, LinearGoal]


def cycle_goals(q_home: np.ndarray, T_base_tcp_hover: np.ndarray, approach_m: float,
                T_base_tcp_drop: np.ndarray) -> list[Goal]:
    """The pick-and-point cycle: home -> above -> approach -> retreat -> drop -> home.

    `above` is the hover pose backed off by `approach_m` (m) along the TCP's -z axis; approach
    and retreat are straight lines between the two.
    """
    if not (math.isfinite(approach_m) and approach_m >= 0.0):
        raise ValueError(f"approach_m must be a distance >= 0 m, got {approach_m!r}")
    T_above = np.array(T_base_tcp_hover, dtype=float)
    T_above[:3, 3] -= approach_m * T_above[:3, 2]
    return [PoseGoal(T_above, "above"), LinearGoal(np.asarray(T_base_tcp_hover, float), "approach"),
            LinearGoal(T_above, "retreat"), PoseGoal(np.asarray(T_base_tcp_drop, float), "drop"),
            JointGoal(np.asarray(q_home, float), "home")]


class TrajectoryPlanner:
    """Builds sampled plans for one arm model at control period `dt` (s)."""

    def __init__(self, model: ArmModel, dt: float = CONTROL_PERIOD_S["e-series"],
                 limits: JointLimits | None = None,
                 cartesian_limits: CartesianLimits | None = None,
                 path_step_m: float = 0.005) -> None:
        if not (math.isfinite(dt) and 0.0 < dt <= 0.1):
            raise ValueError(f"control period dt must be in (0, 0.1] s, got {dt!r}")
        self.model = model
        self.dt = float(dt)
        self.limits = limits if limits is not None else JointLimits.from_spec(model.spec)
        self.cartesian_limits = cartesian_limits if cartesian_limits is not None else CartesianLimits()
        self.path_step_m = float(path_step_m)
        self._otg6 = Ruckig(N_JOINTS, self.dt)
        self._otg1 = Ruckig(1, self.dt)

    # -- joint segments --------------------------------------------------------------------
    def _q_in_limits(self, q: np.ndarray, what: str) -> np.ndarray:
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)):
            raise ValueError(f"{what} must be 6 finite joint values (rad), got {q!r}")
        bad = np.flatnonzero((q < self.limits.q_min) | (q > self.limits.q_max))
        if bad.size:
            j = int(bad[0])
            raise PlanRejected("joint position", f"{what} q{j + 1} = {q[j]:.4f} rad is outside "
                               f"[{self.limits.q_min[j]:.4f}, {self.limits.q_max[j]:.4f}]",
                               joint=j + 1)
        return q

    def _ruckig(self, otg: Ruckig, p0, p1, v, a, j, p_min, p_max, discrete: bool) -> Trajectory:
        n = len(p0)
        inp = InputParameter(n)
        inp.current_position, inp.target_position = list(p0), list(p1)
        inp.current_velocity = inp.current_acceleration = [0.0] * n
        inp.target_velocity = inp.target_acceleration = [0.0] * n
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = list(v), list(a), list(j)
        inp.min_position, inp.max_position = list(p_min), list(p_max)
        inp.duration_discretization = (DurationDiscretization.Discrete if discrete
                                       else DurationDiscretization.Continuous)
        traj = Trajectory(n)
        try:
            result = otg.calculate(inp, traj)
        except (RuntimeError, ValueError) as err:  # ValueError: a result code the binding lacks
            raise PlanRejected("trajectory", f"ruckig refused the input: {err}") from err
        if result not in _OK:
            raise PlanRejected("trajectory", f"ruckig returned {result.name}")
        return traj

    def optimal_joint_duration(self, q_start: np.ndarray, q_goal: np.ndarray,
                               limits: JointLimits) -> float:
        """ruckig's continuous time-optimal rest-to-rest duration (s) between two joint vectors."""
        lim = limits
        return float(self._ruckig(self._otg6, q_start, q_goal, lim.qd_max, lim.qdd_max,
                                  lim.qddd_max, lim.q_min, lim.q_max, discrete=False).duration)

    def joint(self, q_start: np.ndarray, q_goal: np.ndarray, speed_fraction: float = 1.0,
              label: str = "joint", velocity_scale: float = 1.0) -> Plan:
        """Rest-to-rest joint move q_start -> q_goal (6,) rad, time-optimal under the limits
        scaled by `speed_fraction` (their velocity bound also by `velocity_scale`, see
        JointLimits.velocity_capped), sampled every dt; the last sample is exactly q_goal at rest."""
        lim = self.limits.scaled(speed_fraction).velocity_capped(velocity_scale)
        q0 = self._q_in_limits(q_start, "start")
        q1 = self._q_in_limits(q_goal, f"goal of {label!r}")
        optimal = self.optimal_joint_duration(q0, q1, lim)
        traj = self._ruckig(self._otg6, q0, q1, lim.qd_max, lim.qdd_max, lim.qddd_max,
                            lim.q_min, lim.q_max, discrete=True)
        n = int(round(traj.duration / self.dt))
        if n == 0 and np.any(q0 != q1):
            n = 1  # a move below ruckig's resolution still gets its own end sample
        t = np.arange(n + 1) * self.dt
        q = np.empty((n + 1, N_JOINTS))
        qd = np.empty_like(q)
        qdd = np.empty_like(q)
        for k in range(n + 1):
            q[k], qd[k], qdd[k] = traj.at_time(min(t[k], traj.duration))
        if np.abs(q[-1] - q1).max() > 1e-9 or np.abs(qd[-1]).max() > 1e-9:
            raise PlanRejected("trajectory", "ruckig's profile does not end at the goal at rest",
                               segment=label)
        q[-1], qd[-1], qdd[-1] = q1, 0.0, 0.0
        seg = Segment(label, "joint", 0, n, float(t[-1]), optimal)
        return Plan(t, q, qd, qdd, self.dt, (seg,), float(speed_fraction))

    # -- linear (Cartesian) segments -------------------------------------------------------
    def linear(self, q_start: np.ndarray, T_base_tcp_goal: np.ndarray,
               speed_fraction: float = 1.0, label: str = "linear", velocity_scale: float = 1.0) -> Plan:
        """Straight-line TCP move from FK(q_start) to T_base_tcp_goal with fixed orientation, under
        the limits scaled by `speed_fraction` (their speed bounds also by `velocity_scale`).

        Raises ValueError if the goal's orientation differs from the start's, PlanRejected if
        a point of the line is unreachable, the IK branch would change on the way, or the joint
        limits cannot be met.
        """
        f = validate_speed_fraction(speed_fraction)
        lim = self.limits.scaled(f).velocity_capped(velocity_scale)
        clim = self.cartesian_limits.scaled(f).velocity_capped(velocity_scale)
        q0 = self._q_in_limits(q_start, "start")
        T0 = self.model.fk_tcp(q0)
        T1 = np.asarray(T_base_tcp_goal, dtype=float)
        if rotation_angle_between(T0[:3, :3], T1[:3, :3]) > 1e-6:
            raise ValueError(f"linear segment {label!r} keeps the TCP orientation fixed; the goal's "
                             "orientation differs from the start's (use a PoseGoal to reorient)")
        p0, p1 = T0[:3, 3], T1[:3, 3]
        length = float(np.linalg.norm(p1 - p0))
        if length < 1e-9:
            seg = Segment(label, "linear", 0, 0, 0.0, 0.0)
            z = np.zeros((1, N_JOINTS))
            return Plan(np.zeros(1), q0[None].copy(), z, z.copy(), self.dt, (seg,), f)
        u = (p1 - p0) / length
        v_max, a_max, j_max = self._path_limits(q0, T0, u, length, lim, clim, label)
        if length / v_max > _MAX_LINE_S:
            raise PlanRejected("singularity", f"the joint speed limits allow only {v_max:.2e} m/s "
                               "along this line (it passes too close to a singularity); approach "
                               "from another direction", segment=label)
        for _ in range(_RETIME_ATTEMPTS):
            traj = self._ruckig(self._otg1, [0.0], [length], [v_max], [a_max], [j_max],
                                [-1e-9], [length + 1e-9], discrete=True)
            n = max(1, int(round(traj.duration / self.dt)))
            t = np.arange(n + 1) * self.dt
            s = np.array([traj.at_time(min(tk, traj.duration))[0][0] for tk in t])
            s[-1] = length
            q = self._ik_along(q0, T0, u, s, t, label)
            qd, qdd, qddd = _derivatives(q, self.dt)
            violation, stretch = _first_violation(q, qd, qdd, qddd, lim, self.dt)
            if violation is None:
                seg = Segment(label, "linear", 0, n, float(t[-1]),
                              self.optimal_joint_duration(q0, q[-1], lim))
                return Plan(t, q, qd, qdd, self.dt, (seg,), f)
            if not math.isfinite(stretch):
                break
            if stretch > _MAX_STRETCH:
                k, j, what, value, bound = violation
                raise PlanRejected("singularity", f"{what} {value:.4g} against {bound:.4g}: the line "
                                   "passes too close to a singularity (IK jumps between samples); "
                                   "approach from another direction", time_s=float(t[k]),
                                   joint=j + 1, segment=label)
            # Slow the path profile down in time by the factor the worst violation needs.
            k = 1.05 * stretch
            v_max, a_max, j_max = v_max / k, a_max / k**2, j_max / k**3
        k, j, what, value, bound = violation
        raise PlanRejected(what, f"{value:.4g} exceeds {bound:.4g} on the straight line",
                           time_s=float(t[k]), joint=j + 1, segment=label)

    def _path_limits(self, q0, T0, u, length, lim: JointLimits, clim: CartesianLimits,
                     label: str) -> tuple[float, float, float]:
        """Limits on s (m), ds/dt, d2s/dt2, d3s/dt3 from the joint limits along the line."""
        m = max(3, int(math.ceil(length / self.path_step_m)) + 1)
        s = np.linspace(0.0, length, m)
        q = self._ik_along(q0, T0, u, s, None, label, max_step_rad=0.25)
        twist = np.concatenate([u, np.zeros(3)])
        dq_ds = np.array([np.linalg.lstsq(self.model.jacobian(qk, "tcp"), twist, rcond=1e-12)[0]
                          for qk in q])
        d2q_ds2 = np.gradient(dq_ds, s, axis=0)
        g1 = np.abs(dq_ds).max(axis=0) + 1e-12
        g2 = np.abs(d2q_ds2).max(axis=0) + 1e-12
        # Half of the acceleration/jerk budget goes to the path's curvature terms.
        v = min(clim.v_max, float(np.min(lim.qd_max / g1)),
                float(np.min(np.sqrt(0.5 * lim.qdd_max / g2))))
        a = min(clim.a_max, float(np.min(0.5 * lim.qdd_max / g1)))
        j = min(clim.j_max, float(np.min(0.5 * lim.qddd_max / g1)))
        return v, a, j

    def _ik_along(self, q0, T0, u, s, t, label, max_step_rad: float | None = None) -> np.ndarray:
        """q (len(s), 6) at TCP positions p0 + s u (orientation of T0), each IK seeded by the last.

        With `max_step_rad` (the coarse geometric pass) each point gets the analytic IK nearest
        the previous q and a larger joint step is refused as a singularity / branch change; the
        dense pass tracks the branch with Newton steps (the re-check catches any jump)."""
        q = np.empty((len(s), N_JOINTS))
        q[0] = q0
        T = T0.copy()
        for k in range(1, len(s)):
            T[:3, 3] = T0[:3, 3] + s[k] * u
            time_s = None if t is None else float(t[k])
            try:
                q[k] = (self.model.ik_tcp(T, q[k - 1]) if max_step_rad is not None
                        else self.model.ik_track(T, q[k - 1]))
            except Unreachable as err:
                raise PlanRejected("unreachable", f"line point {np.round(T[:3, 3], 4).tolist()} m: "
                                   f"{err}", time_s=time_s, segment=label) from err
            step = np.abs(q[k] - q[k - 1])
            if max_step_rad is not None and step.max() > max_step_rad:
                j = int(np.argmax(step))
                raise PlanRejected("singularity", f"the line needs a {step[j]:.2f} rad jump of this "
                                   f"joint within {s[k] - s[k - 1]:.4f} m (near a singularity or IK "
                                   "branch change); approach from another direction", time_s=time_s,
                                   joint=j + 1, segment=label)
        return q

    # -- multi-goal plans ------------------------------------------------------------------
    def plan(self, q_start: np.ndarray, goals: Sequence[Goal], speed_fraction: float = 1.0) -> Plan:
        """Goals in order from q_start, joined into one plan (each segment rest-to-rest)."""
        validate_speed_fraction(speed_fraction)
        if not goals:
            raise ValueError("a plan needs at least one goal")
        q = np.asarray(q_start, dtype=float)
        parts = []
        for g in goals:
            if isinstance(g, JointGoal):
                part = self.joint(q, g.q, speed_fraction, g.label)
            elif isinstance(g, PoseGoal):
                try:
                    q_goal = self.model.ik_tcp(g.T_base_tcp, q)
                except Unreachable as err:
                    raise PlanRejected("unreachable", str(err), segment=g.label) from err
                part = self.joint(q, q_goal, speed_fraction, g.label)
            elif isinstance(g, LinearGoal):
                part = self.linear(q, g.T_base_tcp, speed_fraction, g.label)
            else:
                raise TypeError(f"unknown goal type {type(g).__name__}")
            parts.append(part)
            q = part.q[-1]
        return Plan.concatenate(parts)


def _derivatives(q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Central finite differences of sampled q (N, 6); the end samples are at rest."""
    qd = np.zeros_like(q)
    qdd = np.zeros_like(q)
    if len(q) >= 3:
        qd[1:-1] = (q[2:] - q[:-2]) / (2.0 * dt)
        qdd[1:-1] = (q[2:] - 2.0 * q[1:-1] + q[:-2]) / (dt * dt)
    qddd = np.zeros_like(q)
    if len(q) >= 2:
        qddd[:-1] = np.diff(qdd, axis=0) / dt
    return qd, qdd, qddd


def _first_violation(q, qd, qdd, qddd, lim: JointLimits, dt: float):
    """First sample over a limit as (sample, joint, what, value, bound), or None, and the time
    stretch factor (>= 1) that would bring the worst violation within its limit.

    The finite differences carry the IK's round-off (`_IK_EPS` rad), allowed for explicitly.
    """
    eps = _IK_EPS
    checks = (
        ("joint velocity", np.abs(qd), lim.qd_max, 1, 2 * eps / dt),
        ("joint acceleration", np.abs(qdd), lim.qdd_max, 2, 4 * eps / dt**2),
        ("joint jerk", np.abs(qddd), lim.qddd_max, 3, 8 * eps / dt**3),
    )
    first, stretch = None, 1.0
    for what, val, bound, order, noise in checks:
        over = val > bound * (1.0 + _LIMIT_TOL) + noise
        if over.any():
            k, j = np.argwhere(over)[0]
            stretch = max(stretch, float(np.max(val / bound)) ** (1.0 / order))
            if first is None or k < first[0]:
                first = (int(k), int(j), what, float(val[k, j]), float(bound[j]))
    pos_over = (q < lim.q_min) | (q > lim.q_max)
    if pos_over.any():
        k, j = np.argwhere(pos_over)[0]
        first = (int(k), int(j), "joint position", float(q[k, j]), float(lim.q_max[j]))
        stretch = np.inf  # re-timing cannot fix a position
    return first, stretch


def joint_path_deviation(points: np.ndarray, path: np.ndarray) -> float:
    """Max over `points` (N, 6) rad of the Euclidean distance (rad) to the polyline through
    `path` (M, 6) rad: how far a measured joint trajectory strays from the planned path's
    geometry, whatever its timing."""
    points = np.asarray(points, dtype=float).reshape(-1, 6)
    path = np.asarray(path, dtype=float).reshape(-1, 6)
    if len(points) == 0:
        return 0.0
    if len(path) == 1:
        return float(np.linalg.norm(points - path[0], axis=1).max())
    a, ab = path[:-1], np.diff(path, axis=0)
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
    worst = 0.0
    for p in points:
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / denom, 0.0, 1.0)
        worst = max(worst, float(np.linalg.norm(a + t[:, None] * ab - p, axis=1).min()))
    return worst
