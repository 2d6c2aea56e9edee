"""`UrRtdeArm`: the `Arm` protocol on a Universal Robots controller through ur-rtde.

`rtde_control` / `rtde_receive` / `dashboard_client` are imported lazily (simulation and tests
never need them). UR pose vectors `[x, y, z, rx, ry, rz]` (axis-angle) are converted here only.

Bounded hardware calls: every blocking ur-rtde call runs on a worker thread with our own deadline
(`ExecutionTimeout` when it passes). The ur-rtde 1.6 constructors hold the GIL while they wait for
the controller, so no Python deadline can interrupt them; before constructing, `probe_rtde` opens
the RTDE port with a socket timeout and asks for the protocol version, so a host that is down,
refuses, or accepts without speaking RTDE fails fast with the likely causes.

Streaming: one `servoJ` per control period paced by `initPeriod`/`waitPeriod`. servoJ ignores the
teach pendant's speed slider, so the plan's clock advances by dt x the controller's combined speed
scaling each period (rate-limited), and the arm slows, pauses and resumes along the planned path.
Receive-interface getters read ur-rtde's local buffer and do not block.
"""
from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from motion.arm import (ArmDisconnected, ArmFault, ArmState, ArmStatus, EmergencyStop,
                        ExecutionReport, ExecutionTimeout, ProtectiveStop)
from motion.checks import PlanChecker, check_limits
from motion.errors import PlanRejected
from motion.kinematics import ArmModel
from motion.trajectory import CONTROL_PERIOD_S, JointLimits, Plan, validate_speed_fraction
from motion.transforms import T_from_pose_vector, inv_T, pose_vector_from_T

log = logging.getLogger(__name__)

RTDE_PORT = 30004
RTDE_REQUEST_PROTOCOL_VERSION = 86  # 'V'
SAFETY_MODES = {
    1: "normal", 2: "reduced", 3: "protective stop", 4: "recovery", 5: "safeguard stop",
    6: "system emergency stop", 7: "robot emergency stop", 8: "violation", 9: "fault",
    10: "validate joint id", 11: "undefined safety mode", 12: "automatic mode safeguard stop",
    13: "system three position enabling stop",
}
RUNTIME_STOPPED = 1                  # RTDE runtime_state: 1 stopped, 2 playing, 4 paused
_RUNNING_MODES = (1, 2)
_STOP_MODES = (3, 5, 12, 13)
_ESTOP_MODES = (6, 7)
_CAUSES = ("is the robot powered on, brakes released and in remote control? is the IP right? "
           "is another program holding the RTDE interface?")


def _import_ur_rtde() -> tuple[Any, Any]:
    try:
        import rtde_control
        import rtde_receive
    except ImportError as err:
        raise ImportError("UrRtdeArm needs the ur_rtde package (rtde_control, rtde_receive): "
                          "pip install ur-rtde") from err
    return rtde_control, rtde_receive


def _import_dashboard() -> Any:
    try:
        import dashboard_client
    except ImportError as err:
        raise ImportError("UrRtdeArm.unlock_protective_stop needs ur_rtde's dashboard_client: "
                          "pip install ur-rtde") from err
    return dashboard_client


def probe_rtde(host: str, port: int = RTDE_PORT, timeout_s: float = 2.0) -> None:
    """Check that `host:port` speaks RTDE, within `timeout_s` (s); raises ArmDisconnected."""
    deadline = time.monotonic() + timeout_s
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except socket.timeout as err:
        raise ArmDisconnected(f"no answer from {host}:{port} within {timeout_s:.3g} s") from err
    except OSError as err:
        raise ArmDisconnected(f"cannot reach {host}:{port} ({err.strerror or err})") from err
    with sock:
        try:
            sock.settimeout(max(1e-3, deadline - time.monotonic()))
            sock.sendall(struct.pack(">HBH", 5, RTDE_REQUEST_PROTOCOL_VERSION, 2))
            header = _recv_exact(sock, 3)
            size, kind = struct.unpack(">HB", header)
            if kind != RTDE_REQUEST_PROTOCOL_VERSION or size < 4:
                raise ArmDisconnected(f"{host}:{port} answered, but not with RTDE (type {kind})")
            _recv_exact(sock, size - 3)
        except socket.timeout as err:
            raise ArmDisconnected(f"{host}:{port} accepted the connection but did not answer the RTDE "
                                  f"handshake within {timeout_s:.3g} s") from err
        except OSError as err:
            raise ArmDisconnected(f"{host}:{port} dropped the RTDE handshake ({err})") from err


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise OSError("connection closed by the peer")
        data += chunk
    return data


class _Worker:
    """Runs calls on a daemon thread and waits for them with a deadline.

    A call that misses its deadline leaves its thread behind (it cannot be killed); the worker
    starts a fresh thread for the next call, so one hung call cannot block the rest.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()

    def call(self, fn: Callable, *args: Any, timeout_s: float, what: str, **kwargs: Any) -> Any:
        done = threading.Event()
        box: dict[str, Any] = {}

        def run() -> None:
            try:
                box["value"] = fn(*args, **kwargs)
            except BaseException as err:  # noqa: BLE001 - re-raised in the caller's thread
                box["error"] = err
            finally:
                done.set()

        threading.Thread(target=run, name=f"ur_rtde:{what}", daemon=True).start()
        if not done.wait(timeout_s):
            raise ExecutionTimeout(f"{what} did not return within {timeout_s:.3g} s (our deadline); "
                                   "the controller may be unreachable or busy")
        if "error" in box:
            raise box["error"]
        return box.get("value")


@dataclass(frozen=True)
class UrRtdeBackend:
    """How UrRtdeArm creates its ur-rtde interfaces (swappable for tests without a controller)."""

    def probe(self, host: str, timeout_s: float) -> None:
        probe_rtde(host, RTDE_PORT, timeout_s)

    def receive(self, host: str, frequency: float) -> Any:
        _, rtde_receive = _import_ur_rtde()
        return rtde_receive.RTDEReceiveInterface(host, frequency=frequency)

    def control(self, host: str, frequency: float, flags: int | None) -> Any:
        rtde_control, _ = _import_ur_rtde()
        cls = rtde_control.RTDEControlInterface
        return cls(host, frequency=frequency,
                   flags=cls.FLAG_UPLOAD_SCRIPT if flags is None else flags)

    def dashboard(self, host: str) -> Any:
        return _import_dashboard().DashboardClient(host)


class UrRtdeArm:
    """A UR arm (e-Series at 500 Hz or CB3 at 125 Hz) driven through ur-rtde.

    `model` gives the limits and the TCP (sent to the controller on connect); `checker`, if
    given, runs the full pre-motion check on every plan before anything is streamed (otherwise
    the joint limits are checked). Timeouts (s): `connect_timeout_s` per attempt,
    `call_timeout_s` per blocking call, `max_pause_s` for how long the speed slider may hold a
    plan back before `ExecutionTimeout`, `recovery_timeout_s` for the whole protective-stop
    recovery of `unlock_protective_stop`.
    """

    def __init__(self, host: str, model: ArmModel, *, series: str = "e-series",
                 checker: PlanChecker | None = None, connect_attempts: int = 3,
                 retry_delay_s: float = 1.0, connect_timeout_s: float = 5.0,
                 call_timeout_s: float = 2.0, lookahead_time_s: float = 0.1, gain: float = 300.0,
                 start_tolerance_rad: float = 0.01, scaling_ramp_s: float = 1.0,
                 max_pause_s: float = 60.0, recovery_timeout_s: float = 10.0,
                 rtde_flags: int | None = None,
                 backend: UrRtdeBackend | None = None) -> None:
        if series not in CONTROL_PERIOD_S:
            raise ValueError(f"series must be one of {sorted(CONTROL_PERIOD_S)}, got {series!r}")
        if not isinstance(connect_attempts, int) or connect_attempts < 1:
            raise ValueError(f"connect_attempts must be an int >= 1, got {connect_attempts!r}")
        for name, value in (("retry_delay_s", retry_delay_s), ("max_pause_s", max_pause_s)):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be >= 0 s, got {value!r}")
        for name, value in (("connect_timeout_s", connect_timeout_s),
                            ("call_timeout_s", call_timeout_s), ("scaling_ramp_s", scaling_ramp_s),
                            ("recovery_timeout_s", recovery_timeout_s)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be > 0 s, got {value!r}")
        if not 0.03 <= lookahead_time_s <= 0.2:
            raise ValueError(f"servoJ lookahead_time_s must be in [0.03, 0.2] s, got {lookahead_time_s!r}")
        if not 100.0 <= gain <= 2000.0:
            raise ValueError(f"servoJ gain must be in [100, 2000], got {gain!r}")
        self.host = host
        self.model = model
        self.series = series
        self.control_period_s = CONTROL_PERIOD_S[series]
        self.checker = checker
        self.limits = checker.limits if checker is not None else JointLimits.from_spec(model.spec)
        self.connect_attempts = connect_attempts
        self.retry_delay_s = float(retry_delay_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.call_timeout_s = float(call_timeout_s)
        self.lookahead_time_s = float(lookahead_time_s)
        self.gain = float(gain)
        self.start_tolerance_rad = float(start_tolerance_rad)
        self.scaling_ramp_s = float(scaling_ramp_s)
        self.max_pause_s = float(max_pause_s)
        self.recovery_timeout_s = float(recovery_timeout_s)
        self.rtde_flags = rtde_flags
        self.backend = backend if backend is not None else UrRtdeBackend()
        self._worker = _Worker()
        self._control: Any = None
        self._receive: Any = None
        self._latched: tuple[ArmState, str] | None = None
        self._moving = False
        self._stop_requested = threading.Event()

    # -- connection ------------------------------------------------------------------------
    def _call(self, fn: Callable, *args: Any, what: str, timeout_s: float | None = None,
              **kwargs: Any) -> Any:
        return self._worker.call(fn, *args, timeout_s=timeout_s or self.call_timeout_s, what=what,
                                 **kwargs)

    def connect(self) -> None:
        """Connect receive and control interfaces (bounded attempts), set the TCP."""
        if self._control is not None and self._connected():
            return
        frequency = 1.0 / self.control_period_s
        causes = []
        for attempt in range(1, self.connect_attempts + 1):
            try:
                self.backend.probe(self.host, self.connect_timeout_s)
                self._receive = self._call(self.backend.receive, self.host, frequency,
                                           what="RTDEReceiveInterface()",
                                           timeout_s=self.connect_timeout_s)
                self._control = self._call(self.backend.control, self.host, frequency,
                                           self.rtde_flags, what="RTDEControlInterface()",
                                           timeout_s=self.connect_timeout_s)
                if not self._call(self._control.setTcp, list(pose_vector_from_T(self.model.tcp)),
                                  what="setTcp"):
                    raise ArmFault("the controller refused setTcp")
                self._latched = None
                log.info("connected to UR controller %s (attempt %d)", self.host, attempt)
                return
            except (ArmDisconnected, ExecutionTimeout, RuntimeError, ArmFault) as err:
                causes.append(f"attempt {attempt}: {err}")
                self._release()
                if attempt < self.connect_attempts:
                    time.sleep(self.retry_delay_s)
        raise ArmDisconnected(f"could not connect to the UR controller at {self.host} after "
                              f"{self.connect_attempts} attempt(s) ({'; '.join(causes)}); {_CAUSES}")

    def _connected(self) -> bool:
        try:
            return bool(self._control is not None and self._receive is not None
                        and self._receive.isConnected() and self._control.isConnected())
        except RuntimeError:
            return False

    def _ensure_connected(self) -> None:
        """Reconnect (bounded) if the link dropped between motions; never in the middle of one."""
        if self._control is None or self._receive is None:
            raise ArmDisconnected(f"not connected to {self.host}; call connect() first")
        if self._connected():
            return
        for attempt in range(1, self.connect_attempts + 1):
            try:
                if not self._receive.isConnected():
                    self._call(self._receive.reconnect, what="receive reconnect")
                if not self._control.isConnected():
                    self._call(self._control.reconnect, what="control reconnect")
                if self._connected():
                    return
            except (ExecutionTimeout, RuntimeError) as err:
                log.warning("reconnect attempt %d to %s failed: %s", attempt, self.host, err)
            time.sleep(self.retry_delay_s)
        raise ArmDisconnected(f"lost the connection to {self.host} and {self.connect_attempts} "
                              f"reconnect attempt(s) failed; {_CAUSES}")

    def _release(self) -> None:
        for iface in (self._control, self._receive):
            if iface is not None:
                try:
                    self._call(iface.disconnect, what="disconnect")
                except (ExecutionTimeout, RuntimeError) as err:
                    log.warning("disconnect from %s failed: %s", self.host, err)
        self._control = self._receive = None

    def close(self) -> None:
        """servoStop, stopScript and disconnect, each attempted even if an earlier one fails."""
        control = self._control
        try:
            if control is not None:
                try:
                    self._call(control.servoStop, what="servoStop", a=10.0)
                finally:
                    self._call(control.stopScript, what="stopScript")
        except (ExecutionTimeout, RuntimeError) as err:
            log.warning("stopping the control script on %s failed: %s", self.host, err)
        finally:
            self._release()

    def __enter__(self) -> "UrRtdeArm":
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- state -----------------------------------------------------------------------------
    def status(self) -> ArmStatus:
        if self._control is None or self._receive is None or not self._connected():
            return ArmStatus(ArmState.DISCONNECTED, f"not connected to {self.host}")
        r = self._receive
        scaling = float(r.getSpeedScalingCombined())
        mode = int(r.getSafetyMode())
        if r.isEmergencyStopped() or mode in _ESTOP_MODES:
            return ArmStatus(ArmState.EMERGENCY_STOP, SAFETY_MODES.get(mode, f"safety mode {mode}"),
                             scaling)
        if r.isProtectiveStopped() or mode in _STOP_MODES:
            return ArmStatus(ArmState.PROTECTIVE_STOP, SAFETY_MODES.get(mode, f"safety mode {mode}"),
                             scaling)
        if mode not in _RUNNING_MODES:
            return ArmStatus(ArmState.FAULT, SAFETY_MODES.get(mode, f"safety mode {mode}"), scaling)
        if self._latched is not None:
            return ArmStatus(self._latched[0], self._latched[1], scaling)
        return ArmStatus(ArmState.MOVING if self._moving else ArmState.OK, "", scaling)

    def q(self) -> np.ndarray:
        self._ensure_connected()
        return np.asarray(self._receive.getActualQ(), dtype=float)

    def tcp_pose(self) -> np.ndarray:
        """T_base_tcp from the controller's pose vector (its calibrated kinematics)."""
        self._ensure_connected()
        return T_from_pose_vector(np.asarray(self._receive.getActualTCPPose(), dtype=float))

    def flange_pose(self) -> np.ndarray:
        """T_base_flange = T_base_tcp @ inv(T_flange_tcp) (the TCP we set on connect)."""
        return self.tcp_pose() @ inv_T(self.model.tcp)

    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """T_base_tcp at q (6,) rad from the controller's calibrated kinematics (getForwardKinematics).

        The TCP offset is passed explicitly: with q alone, ur_rtde leaves stale values in the
        offset registers (ur_rtde issue 348) and the answer is wrong."""
        self._ensure_connected()
        q = np.asarray(q, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ValueError(f"forward kinematics needs 6 finite joint angles, got {q}")
        pose = self._call(self._control.getForwardKinematics, q.tolist(), list(pose_vector_from_T(self.model.tcp)),
                          what="getForwardKinematics")
        return T_from_pose_vector(np.asarray(pose, dtype=float))

    def _raise_if_unsafe(self, where: str) -> None:
        """Raise (and latch) the typed error for a stop, fault or lost link."""
        if not self._connected():
            self._latched = (ArmState.DISCONNECTED, f"connection lost {where}")
            raise ArmDisconnected(f"connection to {self.host} lost {where}; {_CAUSES}")
        st = self.status()
        if st.state is ArmState.EMERGENCY_STOP:
            self._latched = (st.state, st.fault)
            raise EmergencyStop(f"emergency stop ({st.fault}) {where}; release it on the pendant, "
                                "then unlock_protective_stop()")
        if st.state is ArmState.PROTECTIVE_STOP:
            self._latched = (st.state, st.fault)
            raise ProtectiveStop(f"{st.fault} {where}; the arm will not move until the cause is "
                                 "cleared and unlock_protective_stop() is called")
        if st.state is ArmState.FAULT:
            raise ArmFault(f"controller fault ({st.fault}) {where}")

    def _require_ready(self) -> None:
        self._ensure_connected()
        if self._latched is not None:
            state, text = self._latched
            exc = ProtectiveStop if state is ArmState.PROTECTIVE_STOP else ArmFault
            raise exc(f"the arm is latched in {state.value} ({text}); clear the cause and call "
                      "unlock_protective_stop() before moving")
        self._raise_if_unsafe("before the motion")

    # -- validation ------------------------------------------------------------------------
    def _validate_plan(self, plan: Plan) -> None:
        if abs(plan.dt - self.control_period_s) > 1e-12:
            raise ArmFault(f"plan sampled every {plan.dt} s but a {self.series} controller takes a "
                           f"setpoint every {self.control_period_s} s; re-plan with that period")
        try:
            if self.checker is not None:
                self.checker.check(plan)
            else:
                check_limits(plan, self.limits)
        except PlanRejected as err:
            raise ArmFault(f"plan refused before streaming, nothing was sent: {err}") from err
        q_now = self.q()
        gap = float(np.abs(plan.q[0] - q_now).max())
        if gap > self.start_tolerance_rad:
            raise ArmFault(f"plan starts {gap:.4f} rad from the arm's joints (tolerance "
                           f"{self.start_tolerance_rad} rad); re-plan from arm.q()")

    def _validate_command(self, q_cmd: np.ndarray, q_prev: np.ndarray) -> None:
        lim, dt = self.limits, self.control_period_s
        if not np.all(np.isfinite(q_cmd)):
            raise ArmFault(f"setpoint {q_cmd} is not finite; refused")
        out = (q_cmd < lim.q_min) | (q_cmd > lim.q_max)
        if out.any():
            j = int(np.argmax(out))
            raise ArmFault(f"setpoint q{j + 1} = {q_cmd[j]:.4f} rad is outside the joint limits; refused")
        v = np.abs(q_cmd - q_prev) / dt
        fast = v > lim.qd_max * (1 + 1e-6)
        if fast.any():
            j = int(np.argmax(fast))
            raise ArmFault(f"setpoint asks q{j + 1} for {v[j]:.3f} rad/s (limit "
                           f"{lim.qd_max[j]:.3f} rad/s); refused")

    # -- motion ----------------------------------------------------------------------------
    def execute(self, plan: Plan) -> ExecutionReport:
        """Validate, then stream the plan with servoJ at the control rate, honouring the speed
        slider; servoStop in `finally`."""
        self._require_ready()
        self._validate_plan(plan)
        self._stop_requested.clear()
        c, r, dt = self._control, self._receive, self.control_period_s
        servo_time = dt
        # The plan starts at rest, so the first scaling can be the slider's; changes ramp.
        tau, sent, max_err = 0.0, 0, 0.0
        scaling = float(np.clip(r.getSpeedScalingCombined(), 0.0, 1.0))
        q_prev = plan.q[0].copy()
        deadline = time.monotonic() + plan.duration + self.max_pause_s + 5.0
        self._moving = True
        try:
            while True:
                t_cycle = c.initPeriod()
                where = f"at plan time {tau:.3f} s (segment {plan.segment_at(_index(plan, tau)).label!r})"
                self._raise_if_unsafe(where)
                target = 0.0 if self._stop_requested.is_set() else float(
                    np.clip(r.getSpeedScalingCombined(), 0.0, 1.0))
                step = dt / self.scaling_ramp_s
                scaling = min(target, scaling + step) if target > scaling else max(target, scaling - step)
                if self._stop_requested.is_set() and scaling == 0.0:
                    raise ArmFault(f"execution stopped on request {where}")
                tau = min(tau + dt * scaling, plan.duration)
                q_cmd = _interpolate(plan, tau)
                self._validate_command(q_cmd, q_prev)
                self._servo(q_cmd, servo_time, where)
                sent += 1
                max_err = max(max_err, float(np.abs(np.asarray(r.getActualQ()) - q_prev).max()))
                q_prev = q_cmd
                if tau >= plan.duration:
                    break
                if time.monotonic() > deadline:
                    raise ExecutionTimeout(f"plan of {plan.duration:.2f} s not finished after "
                                           f"{plan.duration + self.max_pause_s + 5.0:.1f} s {where}")
                c.waitPeriod(t_cycle)
            final_err = self._settle(plan.q[-1], deadline)
        finally:
            self._moving = False
            try:
                self._call(c.servoStop, what="servoStop", a=10.0)
            except (ExecutionTimeout, RuntimeError) as err:
                log.error("servoStop on %s failed: %s", self.host, err)
        return ExecutionReport(duration_s=plan.duration, samples=sent,
                               max_tracking_error_rad=max_err, final_error_rad=final_err)

    def _servo(self, q_cmd: np.ndarray, servo_time: float, where: str) -> None:
        """One servoJ setpoint (6,) rad. ur-rtde raises RuntimeError (or blocks in its own
        reconnect, which our deadline cuts) when the link drops mid-call: report that as the
        typed stop / disconnection it is, whatever the client's wording."""
        try:
            self._call(self._control.servoJ, list(q_cmd), 0.0, 0.0, servo_time,
                       self.lookahead_time_s, self.gain, what="servoJ")
        except ExecutionTimeout as err:
            self._raise_if_unsafe(f"{where} ({err})")
            raise
        except RuntimeError as err:                 # the client's own failure, not ours
            self._raise_if_unsafe(f"{where} (servoJ failed: {err})")
            raise ArmFault(f"servoJ failed {where}: {err}") from err

    def _settle(self, q_goal: np.ndarray, deadline: float, tol_rad: float = 1e-4) -> float:
        """Hold the last setpoint until the arm is there (or 1 s has passed); final error (rad)."""
        c, r = self._control, self._receive
        t_end = min(deadline, time.monotonic() + 1.0)
        while True:
            t_cycle = c.initPeriod()
            err = float(np.abs(np.asarray(r.getActualQ()) - q_goal).max())
            if err < tol_rad or time.monotonic() > t_end:
                return err
            self._raise_if_unsafe("while settling on the goal")
            self._servo(q_goal, self.control_period_s, "while settling on the goal")
            c.waitPeriod(t_cycle)

    def move_to(self, q_goal: np.ndarray, speed_fraction: float = 0.1) -> ExecutionReport:
        """Slow moveJ to q_goal (6,) rad; speed and acceleration of the leading axis are
        speed_fraction x the slowest joint's limits. Polled with our own deadline."""
        f = validate_speed_fraction(speed_fraction)
        q_goal = np.asarray(q_goal, dtype=float).reshape(-1)
        if q_goal.shape != (6,):
            raise ValueError(f"q_goal must be 6 joint values (rad), got shape {q_goal.shape}")
        self._require_ready()
        q_now = self.q()
        self._validate_command(q_goal, q_goal)  # finite, in limits
        speed = f * float(np.min(self.limits.qd_max))
        accel = f * float(np.min(self.limits.qdd_max))
        dist = float(np.abs(q_goal - q_now).max())
        expected = dist / speed + speed / accel
        deadline = time.monotonic() + 2.0 * expected + 2.0
        c, r = self._control, self._receive
        t0 = time.monotonic()
        self._moving = True
        try:
            if not self._call(c.moveJ, list(q_goal), speed=speed, acceleration=accel,
                              asynchronous=True, what="moveJ"):
                raise ArmFault(f"the controller refused moveJ to {np.round(q_goal, 4).tolist()}")
            while True:
                self._raise_if_unsafe("during move_to")
                err = float(np.abs(np.asarray(r.getActualQ()) - q_goal).max())
                if err < 1e-3 and float(np.abs(np.asarray(r.getActualQd())).max()) < 1e-3:
                    break
                if time.monotonic() > deadline:
                    self._call(c.stopJ, what="stopJ", a=accel, asynchronous=False)
                    raise ExecutionTimeout(f"move_to did not arrive within {deadline - t0:.1f} s "
                                           f"(still {err:.4f} rad away)")
                time.sleep(0.01)
        finally:
            self._moving = False
        return ExecutionReport(duration_s=time.monotonic() - t0, samples=1,
                               max_tracking_error_rad=None, final_error_rad=err)

    def stop(self) -> None:
        """Controlled deceleration: a streaming execute() ramps its speed to zero along the path
        and ends; otherwise stopJ decelerates any moveJ."""
        if self._moving:
            self._stop_requested.set()
            return
        if self._control is not None:
            self._call(self._control.stopJ, what="stopJ", a=2.0, asynchronous=False)

    def unlock_protective_stop(self) -> None:
        """Recover from a protective stop the way a PolyScope 5 controller requires, each step
        under our own deadline (`recovery_timeout_s`):

        1. dashboard `close safety popup` + `unlock protective stop` (the controller refuses
           within 5 s of the stop; the cause must have been cleared);
        2. wait until the controller reports the normal safety mode (the unlock takes effect a
           few cycles after the reply, and our receive buffer lags it);
        3. dashboard `stop` the control program the stop paused, and wait until it is stopped;
        4. clear the RTDE command register: a re-uploaded control script executes whatever
           command it finds there on its first cycle, e.g. the servoJ that preceded the stop
           (any ur-rtde command refused while no program runs sends its clear command);
        5. re-upload the control script and wait until it runs, so the next command is not
           refused (ur-rtde refuses every command while the program is stopped).

        Raises ArmFault if the controller refuses a step or the stop remains."""
        self._ensure_connected()
        deadline = time.monotonic() + self.recovery_timeout_s
        r, c = self._receive, self._control
        dash = self._call(self.backend.dashboard, self.host, what="DashboardClient()")
        try:
            self._call(dash.connect, what="dashboard connect")
            self._call(dash.closeSafetyPopup, what="closeSafetyPopup")
            try:
                self._call(dash.unlockProtectiveStop, what="unlockProtectiveStop")
            except RuntimeError as err:
                raise ArmFault(f"the controller refused to unlock the protective stop ({err}); "
                               "a UR controller refuses within 5 s of the stop: inspect and clear "
                               "the cause, wait, then call unlock_protective_stop() again") from err
            self._wait_until(lambda: int(r.getSafetyMode()) in _RUNNING_MODES
                             and not r.isProtectiveStopped(), deadline,
                             "the safety mode to return to normal after the unlock")
            try:
                self._call(dash.stop, what="dashboard stop")
            except RuntimeError as err:            # "Failed to execute: stop": nothing to stop
                log.info("dashboard stop on %s: %s", self.host, err)
            self._wait_until(lambda: int(r.getRuntimeState()) == RUNTIME_STOPPED, deadline,
                             "the paused control program to stop")
        finally:
            try:
                self._call(dash.disconnect, what="dashboard disconnect")
            except (ExecutionTimeout, RuntimeError) as err:
                log.warning("dashboard disconnect failed: %s", err)
        self._call(c.servoStop, what="servoStop (clears the command register)", a=10.0)
        if not self._call(c.reuploadScript, what="reuploadScript"):
            raise ArmFault(f"the controller at {self.host} did not accept the re-uploaded control "
                           "script; is it in remote control?")
        self._wait_until(lambda: bool(self._call(c.isProgramRunning, what="isProgramRunning")),
                         deadline, "the re-uploaded control script to start")
        latched, self._latched = self._latched, None
        st = self.status()
        if st.state is not ArmState.OK:
            self._latched = latched
            raise ArmFault(f"the arm is still in {st.state.value} ({st.fault}) after unlocking; "
                           "clear the cause first")

    def _wait_until(self, predicate: Callable[[], bool], deadline: float, what: str,
                    period_s: float = 0.005) -> None:
        """Poll `predicate` until it holds or `deadline` (time.monotonic(), s) passes."""
        while not predicate():
            if not self._connected():
                raise ArmDisconnected(f"connection to {self.host} lost while waiting for {what}")
            if time.monotonic() > deadline:
                raise ArmFault(f"timed out after {self.recovery_timeout_s:g} s waiting for {what} "
                               f"on {self.host}")
            time.sleep(period_s)

def _index(plan: Plan, tau: float) -> int:
    return min(len(plan) - 1, int(tau / plan.dt + 1e-9))


def _interpolate(plan: Plan, tau: float) -> np.ndarray:
    """q at plan time tau (s), linear between samples."""
    x = tau / plan.dt
    k = min(len(plan) - 1, int(math.floor(x + 1e-9)))
    if k >= len(plan) - 1:
        return plan.q[-1].copy()
    w = x - k
    return (1.0 - w) * plan.q[k] + w * plan.q[k + 1]
