"""Joint reference generators the controller runs at 500 Hz: hold, moveJ, moveL, servoJ, speedJ, stop.

Each generator advances by a (speed-scaled) time step and returns the joint reference position
(6,) rad; the controller differentiates it for velocity and acceleration feed-forward. Generators
raise `MotionFault` when a command cannot be executed within the arm's limits.
"""
from __future__ import annotations

import collections
import math

import numpy as np

from motion.transforms import make_T

SAFETY_VEL_MARGIN = 1.0 + 1e-6


class MotionFault(Exception):
    """A motion that would violate a limit; `protective` says whether the controller must enter a
    protective stop (a violation during motion) or only refuse the command (checked up front)."""

    def __init__(self, message: str, protective: bool) -> None:
        super().__init__(message)
        self.protective = protective


class Motion:
    """A joint reference generator. `done` becomes True when the motion has finished."""

    done = False
    blocking = True

    def step(self, dt: float, q_ref: np.ndarray, qd_ref: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class Hold(Motion):
    done = True

    def __init__(self, q: np.ndarray) -> None:
        self.q = np.array(q, dtype=float)

    def step(self, dt, q_ref, qd_ref):
        return self.q


def trapezoid_times(distance: float, v: float, a: float) -> tuple[float, float]:
    """(t_acc, t_total) of a rest-to-rest trapezoidal profile over `distance` with peak speed v and
    acceleration a (triangular when the distance is too short to reach v)."""
    if distance <= 0.0:
        return 0.0, 0.0
    if distance >= v * v / a:
        t_acc = v / a
        return t_acc, 2 * t_acc + (distance - v * v / a) / v
    t_acc = math.sqrt(distance / a)
    return t_acc, 2 * t_acc


def trapezoid_position(t: float, distance: float, v: float, a: float, t_acc: float, t_total: float) -> float:
    """Distance travelled at time t along the trapezoid of `trapezoid_times`."""
    if t <= 0.0:
        return 0.0
    if t >= t_total:
        return distance
    v_peak = a * t_acc
    if t < t_acc:
        return 0.5 * a * t * t
    d_acc = 0.5 * a * t_acc * t_acc
    if t < t_total - t_acc:
        return d_acc + v_peak * (t - t_acc)
    tr = t_total - t
    return distance - 0.5 * a * tr * tr


class JointMove(Motion):
    """moveJ: linear in joint space, synchronised trapezoid on the leading axis (speed v rad/s,
    acceleration a rad/s^2), the leading speed capped so that no joint exceeds its speed limit."""

    def __init__(self, q0: np.ndarray, q1: np.ndarray, v: float, a: float, qd_max: np.ndarray) -> None:
        self.q0, self.q1 = np.array(q0, dtype=float), np.array(q1, dtype=float)
        delta = self.q1 - self.q0
        self.distance = float(np.max(np.abs(delta)))
        self.unit = delta / self.distance if self.distance > 0 else np.zeros(6)
        moving = np.abs(self.unit) > 1e-12
        v_cap = float(np.min(qd_max[moving] / np.abs(self.unit[moving]))) if moving.any() else v
        self.v, self.a = min(v, v_cap), a
        self.t_acc, self.t_total = trapezoid_times(self.distance, self.v, self.a)
        self.t = 0.0
        self.done = self.distance == 0.0

    @property
    def duration(self) -> float:
        return self.t_total

    def step(self, dt, q_ref, qd_ref):
        self.t += dt
        s = trapezoid_position(self.t, self.distance, self.v, self.a, self.t_acc, self.t_total)
        self.done = self.t >= self.t_total
        return self.q1.copy() if self.done else self.q0 + self.unit * s


class LinearMove(Motion):
    """moveL: the TCP moves on a straight line (orientation by slerp), trapezoid on the path length
    (v m/s, a m/s^2; for a pure rotation v and a are read as rad/s and rad/s^2). Joint references
    come from IK nearest to the previous reference; a joint that would exceed its speed limit
    raises a protective MotionFault."""

    def __init__(self, model, q0: np.ndarray, T1: np.ndarray, v: float, a: float, qd_max: np.ndarray,
                 check_samples: int = 40) -> None:
        from scipy.spatial.transform import Rotation, Slerp

        self.model, self.qd_max = model, qd_max
        self.T0 = model.fk_tcp(q0)
        self.T1 = np.array(T1, dtype=float)
        self.dp = self.T1[:3, 3] - self.T0[:3, 3]
        rots = Rotation.from_matrix(np.stack([self.T0[:3, :3], self.T1[:3, :3]]))
        self.slerp = Slerp([0.0, 1.0], rots)
        angle = float((rots[0].inv() * rots[1]).magnitude())
        self.length = float(np.linalg.norm(self.dp)) if np.linalg.norm(self.dp) > 1e-6 else angle
        self.v, self.a = v, a
        self.t_acc, self.t_total = trapezoid_times(self.length, v, a)
        self.t = 0.0
        self.q_last = np.array(q0, dtype=float)
        self.done = self.length == 0.0
        # refuse up front (like a controller's "inverse kinematics failed") if the line leaves the
        # workspace: the final pose and samples along the line must have IK solutions
        q = self.q_last
        for s in np.linspace(0.0, 1.0, check_samples + 1)[1:]:
            q = self._ik(s, q, refuse=True)
        self.q_goal = q

    def _pose(self, s: float) -> np.ndarray:
        return make_T(self.slerp([s]).as_matrix()[0], self.T0[:3, 3] + s * self.dp)

    def _ik(self, s: float, q_near: np.ndarray, refuse: bool) -> np.ndarray:
        from motion import Unreachable

        try:
            return self.model.ik_tcp(self._pose(s), q_near)
        except Unreachable as err:
            raise MotionFault(f"moveL: no IK solution at {s:.0%} of the line ({err})", protective=not refuse) from err

    def step(self, dt, q_ref, qd_ref):
        self.t += dt
        if self.t >= self.t_total:
            self.done = True
            s = 1.0
        else:
            s = trapezoid_position(self.t, self.length, self.v, self.a, self.t_acc, self.t_total) / self.length
        q = self._ik(s, self.q_last, refuse=False)
        qd = (q - self.q_last) / max(dt, 1e-9)
        over = np.abs(qd) > self.qd_max * SAFETY_VEL_MARGIN
        if over.any():
            j = int(np.argmax(np.abs(qd) / self.qd_max))
            raise MotionFault(f"moveL: joint {j + 1} would need {abs(qd[j]):.2f} rad/s (limit "
                              f"{self.qd_max[j]:.2f}); the line passes near a singularity", protective=True)
        self.q_last = q
        return q


class Servo(Motion):
    """servoJ: each setpoint is reached by linear interpolation over its `time` argument, in the
    order the client sent them (the controller queues every setpoint its RTDE server received, so a
    stall of the simulation host delays the arm but never skips part of the path). When a
    setpoint's time has run out and no newer one has come, the same setpoint runs again for its
    time, as ur-rtde's control script does (`servoj(servo_target, t=servo_time)` in a loop): the
    controller takes setpoints on a fixed grid of their time, and one that arrives late waits for
    the grid's next take (at t = one period, as before: the next tick). The interpolated
    target is smoothed by a first-order filter whose time constant is our approximation of UR's
    lookahead/gain semantics, tau = lookahead_time * 100 / gain (s): a longer lookahead smooths (and
    lags) more, a higher gain follows more stiffly. A setpoint that needs more than 1.5x a joint's
    speed limit to be reached from the previous one in `time` raises a protective MotionFault; the
    reference itself never exceeds the speed limits."""

    blocking = False

    def __init__(self, q0: np.ndarray, qd_max: np.ndarray) -> None:
        self.q_interp = np.array(q0, dtype=float)
        self.q_filt = np.array(q0, dtype=float)
        self.last_setpoint = np.array(q0, dtype=float)
        self.pending: collections.deque = collections.deque()
        self.remaining = 0.0
        self.horizon = 0.0             # the running setpoint's time (s); 0 before the first
        self.tau = 0.0
        self.qd_max = qd_max

    def set_target(self, q: np.ndarray, time_s: float, lookahead_s: float, gain: float) -> None:
        """Queue a setpoint q (6,) rad to be reached time_s after the previous one."""
        q = np.asarray(q, dtype=float)
        horizon = max(time_s, 0.002)
        need = np.abs(q - self.last_setpoint) / horizon
        over = need > self.qd_max * 1.5
        if over.any():
            j = int(np.argmax(need / self.qd_max))
            raise MotionFault(f"servoJ: setpoint needs {need[j]:.2f} rad/s on joint {j + 1} (limit "
                              f"{self.qd_max[j]:.2f}) to be reached in {horizon * 1e3:.1f} ms", protective=True)
        self.last_setpoint = q
        self.pending.append((q, horizon))
        self.tau = max(lookahead_s, 0.0) * 100.0 / max(gain, 1.0)

    def step(self, dt, q_ref, qd_ref):
        budget = dt
        while budget > 1e-12:
            if self.remaining <= 0.0:
                if self.pending:
                    self.target, self.remaining = self.pending.popleft()
                    self.horizon = self.remaining
                elif self.horizon > 0.0:         # none newer: the same setpoint runs again
                    self.remaining = self.horizon
                else:
                    break
            use = min(budget, self.remaining)
            self.q_interp = self.q_interp + (use / self.remaining) * (self.target - self.q_interp)
            self.remaining -= use
            budget -= use
        alpha = 1.0 if self.tau <= 0.0 else 1.0 - math.exp(-dt / self.tau)
        cap = self.qd_max * dt
        self.q_filt = self.q_filt + np.clip(alpha * (self.q_interp - self.q_filt), -cap, cap)
        return self.q_filt.copy()


class Speed(Motion):
    """speedJ: joint velocity target (rad/s) approached with acceleration a (rad/s^2); with
    time > 0 the target expires after `time` s and the arm decelerates to rest."""

    blocking = False

    def __init__(self, q0: np.ndarray, qd0: np.ndarray, qd_max: np.ndarray) -> None:
        self.q = np.array(q0, dtype=float)
        self.v = np.array(qd0, dtype=float)
        self.target = np.zeros(6)
        self.a = 1.0
        self.expires = math.inf
        self.qd_max = qd_max

    def set_target(self, qd: np.ndarray, a: float, time_s: float) -> None:
        qd = np.asarray(qd, dtype=float)
        over = np.abs(qd) > self.qd_max * SAFETY_VEL_MARGIN
        if over.any():
            j = int(np.argmax(np.abs(qd) / self.qd_max))
            raise MotionFault(f"speedJ: {abs(qd[j]):.2f} rad/s on joint {j + 1} exceeds its limit "
                              f"{self.qd_max[j]:.2f}", protective=True)
        self.target, self.a = qd, max(a, 1e-6)
        self.expires = time_s if time_s > 0 else math.inf

    def step(self, dt, q_ref, qd_ref):
        self.expires -= dt
        goal = self.target if self.expires > 0 else np.zeros(6)
        dv = goal - self.v
        peak = float(np.max(np.abs(dv)))
        if peak > 0:
            self.v = self.v + dv * min(1.0, self.a * dt / peak)   # synchronised ramp
        self.q = self.q + self.v * dt
        return self.q.copy()


class Stop(Motion):
    """Decelerate the joint velocities to rest along their current direction at `decel` rad/s^2
    (stopJ, speedStop, servoStop, the braking of a protective stop)."""

    def __init__(self, q0: np.ndarray, qd0: np.ndarray, decel: float) -> None:
        self.q = np.array(q0, dtype=float)
        self.v = np.array(qd0, dtype=float)
        self.decel = max(decel, 1e-6)
        self.done = not np.any(np.abs(self.v) > 1e-9)

    def step(self, dt, q_ref, qd_ref):
        peak = float(np.max(np.abs(self.v)))
        if peak <= self.decel * dt:
            self.q = self.q + 0.5 * self.v * dt
            self.v = np.zeros(6)
            self.done = True
        else:
            v_new = self.v * (1.0 - self.decel * dt / peak)
            self.q = self.q + 0.5 * (self.v + v_new) * dt
            self.v = v_new
        return self.q.copy()


class Chain(Motion):
    """Run motions one after the other (e.g. brake to rest, then moveJ). A part may be a factory
    `f(q_ref) -> Motion`, built when its turn comes, so it starts from where the arm then is."""

    def __init__(self, *parts) -> None:
        self.parts = list(parts)
        self.done = False

    def step(self, dt, q_ref, qd_ref):
        while self.parts:
            if not isinstance(self.parts[0], Motion):
                self.parts[0] = self.parts[0](q_ref)
            if not self.parts[0].done:
                break
            self.parts.pop(0)
        if not self.parts:
            self.done = True
            return q_ref
        q = self.parts[0].step(dt, q_ref, qd_ref)
        self.done = len(self.parts) == 1 and self.parts[0].done
        return q
