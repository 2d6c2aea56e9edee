"""`SimArm`: the `motion.arm.Arm` protocol on the MuJoCo arm, stepped in lock-step with the plan.

Each plan sample (q, qd, qdd at the control period) is one servo setpoint; physics steps at 2 ms
(several substeps for CB3's 8 ms period). The arm reports the TCP pose from its own (calibrated)
kinematics, as a UR controller does, and joint angles with optional encoder noise.

Faults can be injected for tests (`inject_*`): a protective stop at plan time t, a
disconnection at t, a frozen joint from t, an overspeeding joint drive from t. A protective stop
decelerates the arm to rest at the joint acceleration limit and latches: nothing moves until
`unlock_protective_stop()`.
Pause (the operator's, from another thread: `pause()` / `resume()`) and a stop asked for from
another thread while a plan streams (`request_stop()`) slow the plan's clock to zero, at a rate that keeps
every joint's commanded acceleration within PAUSE_ACCEL_FRACTION of its limit, along the planned
path (no setpoint jump); a pause then holds the last setpoint (the servos keep holding) until
`resume()` ramps the clock back to full speed from there, and a stop raises ArmFault at rest.
The streamed setpoints are validated against joint position/velocity limits sample by sample
(the last line of defence after the planner's checks): the arm never receives a setpoint
outside its limits. Every report (and every ArmError of `execute`) carries the joints measured
each control period (`motion.executed.MeasuredMotion`, simulation time from the plan's start)
up to the end of the settling, or up to the fault: the braking after a fault is not recorded.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

import mujoco
import numpy as np

from motion.arm import (ArmDisconnected, ArmError, ArmFault, ArmState, ArmStatus, ExecutionReport, ProtectiveStop)
from motion.executed import MeasuredMotion
from motion.kinematics import ArmModel
from motion.trajectory import Plan, TrajectoryPlanner
from sim.world import PHYSICS_DT, SimWorld

FOLLOWING_ERROR_LIMIT_RAD = 0.05     # a joint this far behind its setpoint is a fault (UR: "position deviates")
START_TOLERANCE_RAD = 2e-3           # a plan must start where the arm is
PAUSE_ACCEL_FRACTION = 0.8           # a pause's slow-down keeps each joint under this x its acceleration limit
PAUSE_RAMP_S = (0.2, 2.0)            # ... taking at least / at most this long to reach zero (or full) speed (s)


@dataclass
class _Faults:
    protective_stop_at: float | None = None
    disconnect_at: float | None = None
    frozen_joint: int | None = None
    frozen_from: float = 0.0
    overspeed_joint: int | None = None
    overspeed_scale: float = 1.0
    overspeed_from: float = 0.0


class SimArm:
    """Simulated UR arm on `world` (with_arm=True). Units: rad, rad/s, s; poses T_base_*.

    `model` is the NOMINAL kinematic model the cell plans with (for `move_to`); the physics
    follows `world.arm_spec` (possibly factory-calibrated). `observer(t_sim)` is called every
    `observe_every` setpoints (for recording video).
    """

    def __init__(self, world: SimWorld, model: ArmModel | None = None, control_period_s: float = 0.002,
                 encoder_noise_rad: float = 0.0, rng: np.random.Generator | None = None,
                 realtime: bool = False, observer: Callable[[float], None] | None = None,
                 observe_every: int = 20):
        if not world.spec.with_arm:
            raise ValueError("SimArm needs a world with an arm (WorldSpec(with_arm=True))")
        substeps = control_period_s / PHYSICS_DT
        if abs(substeps - round(substeps)) > 1e-9 or round(substeps) < 1:
            raise ValueError(f"control period {control_period_s} s must be a multiple of the 2 ms physics step")
        self.world = world
        self.model = model or ArmModel.from_name(world.spec.arm, T_flange_tcp=world.spec.T_flange_tcp)
        self.control_period_s = control_period_s
        self._substeps = int(round(substeps))
        self.encoder_noise_rad = float(encoder_noise_rad)
        self.rng = rng or np.random.default_rng(0)
        self.realtime = realtime
        self.observer = observer
        self.observe_every = max(1, int(observe_every))
        self._faults = _Faults()
        self._state = ArmState.DISCONNECTED
        self._fault_text = ""
        self._connected = False
        self.spec = world.arm_spec
        self._own_kinematics = ArmModel(self.spec, T_flange_tcp=world.spec.T_flange_tcp)
        self._t_sim0 = 0.0                       # simulation time (s) at the executed plan's start
        self._measured_t: list[float] = []       # the executed plan's measured samples (s, rad)
        self._measured_q: list[np.ndarray] = []
        self._pause = threading.Event()          # the operator's pause (set from any thread)
        self._stop_request = threading.Event()   # a stop asked for from another thread while streaming
        self._streaming = False

    # --- operator pause (thread-safe) ----------------------------------------------------------
    def pause(self) -> None:
        """Hold: a streaming plan slows to rest along its path and holds; no plan starts meanwhile."""
        self._pause.set()

    def resume(self) -> None:
        """Release a pause: the plan's clock ramps back up from where it stopped."""
        self._pause.clear()

    @property
    def paused(self) -> bool:
        return self._pause.is_set()

    # --- fault injection (tests) -------------------------------------------------------------
    def inject_protective_stop(self, at_plan_time_s: float) -> None:
        """Trigger a protective stop when the next executed plan reaches this time (s)."""
        self._faults.protective_stop_at = float(at_plan_time_s)

    def inject_disconnect(self, at_plan_time_s: float) -> None:
        """Drop the connection when the next executed plan reaches this time (s)."""
        self._faults.disconnect_at = float(at_plan_time_s)

    def inject_frozen_joint(self, joint_index: int, from_plan_time_s: float = 0.0) -> None:
        """Joint `joint_index` (0-based) stops following its setpoints (a seized joint / brake)."""
        self._faults.frozen_joint = int(joint_index)
        self._faults.frozen_from = float(from_plan_time_s)

    def inject_overspeed(self, joint_index: int, scale: float, from_plan_time_s: float = 0.0) -> None:
        """Joint `joint_index`'s (0-based) drive runs `scale` x every commanded step from this plan
        time on (a drive whose speed scaling is wrong): the plan is within the limits, the motion
        is `scale` x as fast, until the growing following error faults it."""
        if not 0 <= int(joint_index) < 6 or not float(scale) > 0.0:
            raise ValueError(f"overspeed needs a joint index in 0..5 and a scale > 0, got {joint_index!r}, {scale!r}")
        self._faults.overspeed_joint = int(joint_index)
        self._faults.overspeed_scale = float(scale)
        self._faults.overspeed_from = float(from_plan_time_s)

    # --- Arm protocol ------------------------------------------------------------------------
    def connect(self) -> None:
        if self._state is ArmState.DISCONNECTED or not self._connected:
            self._connected = True
            self._state = ArmState.OK
            self._fault_text = ""
            self.world.command_arm(self.world.arm_q(), np.zeros(6))

    def close(self) -> None:
        self._connected = False
        self._state = ArmState.DISCONNECTED

    def status(self) -> ArmStatus:
        return ArmStatus(state=self._state, fault=self._fault_text)

    def q(self) -> np.ndarray:
        """Measured joint angles (rad), with the configured encoder noise."""
        self._require_connected()
        q = self.world.arm_q()
        if self.encoder_noise_rad > 0:
            q = q + self.rng.normal(0.0, self.encoder_noise_rad, 6)
        return q

    def tcp_pose(self) -> np.ndarray:
        """T_base_tcp from the robot's own calibrated kinematics at the measured q (what
        getActualTCPPose reports: it carries the encoder noise)."""
        return self._own_kinematics.fk_tcp(self.q())

    def flange_pose(self) -> np.ndarray:
        """T_base_flange from the robot's own kinematics at the measured q (getActualTCPPose with
        a zero TCP offset)."""
        return self._own_kinematics.fk(self.q())

    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """T_base_tcp at q (6,) rad with the robot's own calibrated kinematics (getForwardKinematics)."""
        return self._own_kinematics.fk_tcp(np.asarray(q, dtype=float))

    def request_stop(self) -> None:
        """From any thread: a streaming plan slows along its path to rest and `execute` raises
        ArmFault; nothing happens when no plan streams (the physics is not touched here)."""
        if self._streaming:
            self._stop_request.set()

    def stop(self) -> None:
        """Controlled stop: decelerate to rest at the joint acceleration limit."""
        if self._connected:
            self._decelerate()
            if self._state is ArmState.MOVING:
                self._state = ArmState.OK

    def unlock_protective_stop(self) -> None:
        """Operator recovery: clear a latched protective stop (the arm stays where it stopped)."""
        self._require_connected()
        if self._state is ArmState.PROTECTIVE_STOP:
            self._state = ArmState.OK
            self._fault_text = ""

    def move_to(self, q_goal: np.ndarray, speed_fraction: float = 0.1) -> ExecutionReport:
        """A slow joint move to q_goal (recovery / homing), planned with ruckig and executed."""
        planner = TrajectoryPlanner(self.model, dt=self.control_period_s)
        plan = planner.joint(self.world.arm_q(), np.asarray(q_goal, dtype=float), speed_fraction=speed_fraction)
        return self.execute(plan)

    def execute(self, plan: Plan) -> ExecutionReport:
        """Stream every setpoint of `plan` (lock-step), return the tracking report.

        Raises ProtectiveStop / ArmDisconnected / ArmFault; the arm is at rest afterwards in
        every case except disconnection (the simulated controller then stops it itself).
        """
        self._require_connected()
        if self._state is ArmState.PROTECTIVE_STOP:
            raise ProtectiveStop("the arm is in a protective stop; unlock it before moving "
                                 "(check the cell for a collision first)")
        if self._state not in (ArmState.OK,):
            raise ArmFault(f"the arm cannot move in state {self._state.value}: {self._fault_text}")
        self._validate(plan)
        self._state = ArmState.MOVING
        self._t_sim0 = self.world.data.time
        self._measured_t, self._measured_q = [0.0], [self.world.arm_q()]
        self._stop_request.clear()
        self._streaming = True
        try:
            max_error = self._stream(plan)
        except ArmError as err:
            err.measured = self._measured()
            raise
        finally:
            self._streaming = False
        # let the servos settle on the final setpoint (zero velocity) for a few periods
        self.world.command_arm(plan.q[-1], np.zeros(6), np.zeros(6))
        for _ in range(10):
            self.world.step(self._substeps)
            self._record()
        self._state = ArmState.OK
        final_err = float(np.abs(self.world.arm_q() - plan.q[-1]).max())
        return ExecutionReport(duration_s=plan.duration, samples=len(plan), max_tracking_error_rad=max_error,
                               final_error_rad=final_err, measured=self._measured())

    # --- internals ---------------------------------------------------------------------------
    def _stream(self, plan: Plan) -> float:
        """The lock-step loop of `execute` (one setpoint, one control period, one recorded sample);
        returns the largest tracking error (rad), raises on a fault after bringing the arm to rest."""
        max_error = 0.0
        faults = self._faults
        wall0 = time.perf_counter()
        t_sim0 = self._t_sim0
        lead = np.zeros(6)              # an overspeeding drive's reference ahead of the plan (rad)
        clock = _PlanClock(plan, self.spec.qdd_max)
        n = 0                           # control periods streamed
        while True:
            holding = self._pause.is_set() or self._stop_request.is_set()
            if not clock.advance(slow_down=holding):
                break                   # the plan's last sample was streamed
            if holding and clock.at_rest:
                if self._stop_request.is_set():
                    self._stop_request.clear()
                    raise ArmFault(f"execution stopped on request at plan time {clock.tau:.3f} s; the arm is at rest")
                if not self.realtime:   # a held arm in lock-step: do not spin the physics faster than the wall
                    time.sleep(self.control_period_s)
            k, t = clock.k, clock.tau
            q_ref, qd_ref, qdd_ref = clock.reference()
            if faults.disconnect_at is not None and t >= faults.disconnect_at:
                faults.disconnect_at = None
                self._decelerate()
                self._connected = False
                self._state = ArmState.DISCONNECTED
                self._fault_text = f"connection lost at plan time {t:.3f} s"
                raise ArmDisconnected(f"simulated controller connection lost at plan time {t:.3f} s")
            if faults.protective_stop_at is not None and t >= faults.protective_stop_at:
                faults.protective_stop_at = None
                self._decelerate()
                self._state = ArmState.PROTECTIVE_STOP
                self._fault_text = f"protective stop at plan time {t:.3f} s"
                raise ProtectiveStop(f"protective stop at plan time {t:.3f} s (segment "
                                     f"{plan.segment_at(k).label!r}); the arm stopped and waits for unlock")
            frozen = faults.frozen_joint if faults.frozen_joint is not None and t >= faults.frozen_from else None
            held = self.world.arm_q()[frozen] if frozen is not None else 0.0
            gain = np.ones(6)
            if faults.overspeed_joint is not None and t >= faults.overspeed_from:
                gain[faults.overspeed_joint] = faults.overspeed_scale
                lead += (gain - 1.0) * (plan.q[k] - plan.q[max(k - 1, 0)])
            self.world.command_arm(q_ref + lead, gain * qd_ref, gain * qdd_ref)
            self.world.step(self._substeps)
            if frozen is not None:      # the seized joint did not move, whatever its servo did
                self.world.data.qpos[self.world.arm_qpos_adr[frozen]] = held
                self.world.data.qvel[self.world.arm_dof_adr[frozen]] = 0.0
                mujoco.mj_forward(self.world.model, self.world.data)
            self._record()
            # the servo lands on the next sample's setpoint one period later
            ref = clock.next_q()
            err = float(np.abs(self.world.arm_q() - ref).max())
            max_error = max(max_error, err)
            if err > FOLLOWING_ERROR_LIMIT_RAD:
                self._decelerate()
                self._state = ArmState.FAULT
                self._fault_text = f"following error {err:.3f} rad at plan time {t:.3f} s"
                raise ArmFault(f"joint following error {err:.3f} rad exceeds {FOLLOWING_ERROR_LIMIT_RAD} rad at "
                               f"plan time {t:.3f} s: a joint is blocked or the arm collided")
            contact = self._arm_contact()
            if contact:
                self._decelerate()
                self._state = ArmState.PROTECTIVE_STOP
                self._fault_text = f"collision of {contact} at plan time {t:.3f} s"
                raise ProtectiveStop(f"collision detected ({contact}) at plan time {t:.3f} s; the arm stopped")
            if self.observer is not None and n % self.observe_every == 0:
                self.observer(self.world.data.time)
            n += 1
            if self.realtime:
                lag = (self.world.data.time - t_sim0) - (time.perf_counter() - wall0)
                if lag > 0:
                    time.sleep(lag)
        return max_error

    def _record(self) -> None:
        """One measured sample (simulation time since the plan's start, s; joints, rad). The true
        joints: encoder noise models the reading, not the motion."""
        self._measured_t.append(self.world.data.time - self._t_sim0)
        self._measured_q.append(self.world.arm_q())

    def _measured(self) -> MeasuredMotion:
        return MeasuredMotion.from_samples(self._measured_t, self._measured_q)

    def _require_connected(self) -> None:
        if not self._connected:
            raise ArmDisconnected("the simulated arm is not connected; call connect()")

    def _validate(self, plan: Plan) -> None:
        spec = self.spec
        if abs(plan.dt - self.control_period_s) > 1e-9:
            raise ArmFault(f"plan sampled at {plan.dt} s but the arm streams every {self.control_period_s} s")
        if not (np.all(np.isfinite(plan.q)) and np.all(np.isfinite(plan.qd))):
            raise ArmFault("plan contains NaN/inf setpoints; nothing was sent")
        lo, hi = self.model.q_min, self.model.q_max
        bad = np.argwhere((plan.q < lo - 1e-9) | (plan.q > hi + 1e-9))
        if len(bad):
            k, j = bad[0]
            raise ArmFault(f"setpoint {k} (t={plan.t[k]:.3f} s) puts joint {j + 1} at {plan.q[k, j]:.4f} rad, "
                           f"outside its limits; nothing was sent")
        fast = np.argwhere(np.abs(plan.qd) > spec.qd_max * (1 + 1e-6))
        if len(fast):
            k, j = fast[0]
            raise ArmFault(f"setpoint {k} (t={plan.t[k]:.3f} s) asks joint {j + 1} for {plan.qd[k, j]:.3f} rad/s, "
                           f"above its {spec.qd_max[j]:.3f} rad/s limit; nothing was sent")
        start_err = float(np.abs(plan.q[0] - self.world.arm_q()).max())
        if start_err > START_TOLERANCE_RAD:
            raise ArmFault(f"plan starts {start_err:.4f} rad away from the arm's joints; re-plan from the current q")

    def _decelerate(self) -> None:
        """Bring the joints to rest along their current direction at the acceleration limit."""
        w = self.world
        q, qd = w.arm_q(), w.arm_qd()
        acc = self.spec.qdd_max
        dt = self.control_period_s
        while np.abs(qd).max() > 1e-4:
            step = np.clip(-qd, -acc * dt, acc * dt)
            qd = qd + step
            q = np.clip(q + qd * dt, self.spec.q_min, self.spec.q_max)
            w.command_arm(q, qd, step / dt)
            w.step(self._substeps)
        w.command_arm(w.arm_q(), np.zeros(6), np.zeros(6))
        w.step(self._substeps * 10)

    def _arm_contact(self) -> str:
        """Name of an arm/camera geom in contact with the world (table, parts), or ''."""
        m, d = self.world.model, self.world.data
        for i in range(d.ncon):
            c = d.contact[i]
            for g_arm, g_other in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if m.geom_contype[g_arm] == 2 and m.geom_contype[g_other] != 2:
                    return f"{m.geom(g_arm).name} with {m.geom(g_other).name}"
        return ""


class _PlanClock:
    """The plan time a SimArm streams at (s): full speed, one sample per control period, until
    asked to slow down; then its speed ramps to zero (a held setpoint) at a rate that keeps every
    joint's commanded acceleration (qdd s^2 + qd ds/dt) under PAUSE_ACCEL_FRACTION x `qdd_max`
    (rad/s^2), and back up the same way. Position in samples `x` (float; integral at full speed,
    so an unpaused plan streams exactly its samples)."""

    def __init__(self, plan: Plan, qdd_max: np.ndarray):
        self.plan = plan
        self.qdd_max = np.asarray(qdd_max, dtype=float)
        self.x = -1.0          # before the first sample
        self.speed = 1.0       # plan seconds per second, 0..1
        self.rate = 0.0        # d speed / dt (1/s) of the last period

    @property
    def k(self) -> int:
        return min(len(self.plan) - 1, int(np.floor(self.x + 1e-9)))

    @property
    def tau(self) -> float:
        return max(self.x, 0.0) * self.plan.dt

    @property
    def at_rest(self) -> bool:
        return self.speed == 0.0

    def advance(self, slow_down: bool) -> bool:
        """One control period; False once the plan's last sample has been streamed."""
        if self.x >= len(self.plan) - 1:
            return False
        if self.x < 0.0:       # the first sample (the start, at rest)
            self.x = 0.0
            return True
        target = 0.0 if slow_down else 1.0
        if self.speed != target:
            _, qd, qdd = self._sample()
            headroom = PAUSE_ACCEL_FRACTION * self.qdd_max - np.abs(qdd) * self.speed ** 2
            moving = np.abs(qd) > 1e-9
            rate = float(np.min(headroom[moving] / np.abs(qd[moving]))) if moving.any() else 1.0 / PAUSE_RAMP_S[0]
            rate = float(np.clip(rate, 1.0 / PAUSE_RAMP_S[1], 1.0 / PAUSE_RAMP_S[0]))
            step = rate * self.plan.dt
            new = max(target, self.speed - step) if target < self.speed else min(target, self.speed + step)
            self.rate = (new - self.speed) / self.plan.dt
            self.speed = new
        else:
            self.rate = 0.0
        self.x = min(self.x + self.speed, len(self.plan) - 1.0)
        return True

    def _sample(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q, qd, qdd of the plan at x, linear between samples (rad, rad/s, rad/s^2)."""
        p, k = self.plan, self.k
        w = self.x - k
        if w <= 1e-12 or k >= len(p) - 1:
            return p.q[k], p.qd[k], p.qdd[k]
        return ((1 - w) * p.q[k] + w * p.q[k + 1], (1 - w) * p.qd[k] + w * p.qd[k + 1],
                (1 - w) * p.qdd[k] + w * p.qdd[k + 1])

    def reference(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The servo setpoint now: q (rad), qd x speed (rad/s), qdd x speed^2 + qd x rate (rad/s^2)."""
        q, qd, qdd = self._sample()
        return q, qd * self.speed, qdd * self.speed ** 2 + qd * self.rate

    def next_q(self) -> np.ndarray:
        """The setpoint one period ahead at the present speed (the servo lands on it one period later)."""
        x = min(self.x + self.speed, len(self.plan) - 1.0)
        k = min(len(self.plan) - 1, int(np.floor(x + 1e-9)))
        w = x - k
        p = self.plan
        return p.q[k] if w <= 1e-12 or k >= len(p) - 1 else (1 - w) * p.q[k] + w * p.q[k + 1]
