"""`UrRtdeArm`: the `Arm` protocol on a Universal Robots controller through ur-rtde.

`rtde_control` / `rtde_receive` / `dashboard_client` are imported lazily (simulation and tests
never need them). UR pose vectors `[x, y, z, rx, ry, rz]` (axis-angle) are converted here only.

Bounded hardware calls: every blocking ur-rtde call runs on a worker thread with our own deadline
(`ExecutionTimeout` when it passes). The ur-rtde 1.6 constructors hold the GIL while they wait for
the controller, so no Python deadline can interrupt them; before constructing, `probe_rtde` opens
the RTDE port with a socket timeout and asks for the protocol version, so a host that is down,
refuses, or accepts without speaking RTDE fails fast with the likely causes.

Streaming: one loop thread per `execute` runs every control period on one absolute schedule
(`_Schedule`, ur-rtde's `initPeriod`/`waitPeriod`; no thread per call) and sends one `servoJ`
setpoint per span of `servo_periods` periods, due on the controller's clock (`_Slots`): the
controller interpolates each over its span, so a host period that runs late (a Python thread on
a shared machine) does not leave the arm's target standing still; the caller's thread watches it
with our own deadline, and the controller's RTDE watchdog (armed for the stream) stops the
program if the host stalls. servoJ ignores the teach pendant's speed slider, so the plan's clock
advances by the span x the controller's combined speed scaling each setpoint (rate-limited).
ur-rtde's servoJ returns False, without raising, whenever the program is not playing (pausing, paused, stopped):
a refused setpoint or a runtime state other than playing freezes the plan clock at once; after a
resume the plan is re-anchored at the planned sample nearest the measured joints and its speed
ramps up from zero; a program that stopped is a `ProgramStopped` fault. The operator's pause from
this computer (`pause()`, any thread: the browser console) ramps the plan's speed to zero as a
stop does and holds the last setpoint (servoJ each period, so the watchdog stays fed) until
`resume()` ramps it back up from there; the deadline waits for it. No setpoint is ever sent
more than `MAX_SETPOINT_GAP_RAD` from the measured joints (`getActualQ`).

TCP: a (re)uploaded control script starts with the installation's default TCP, so `setTcp` runs
after every upload and `getTCPOffset` is verified before every motion and every pose read (the
flange is the TCP pose times the inverse of that verified offset). We verify rather than compute
the flange with `getForwardKinematics(q, zero TCP)`: with an all-zero TCP argument ur-rtde 1.6.5
sends the q-only input recipe carrying 12 values, a malformed package (measured against the
loopback controller: the call raises "getForwardKinematics() function did not succeed!"), and the
RTDE TCP pose comes in the same package as `getActualQ`.

Receive-interface getters read ur-rtde's local buffer and do not block.
"""
from __future__ import annotations

import gc
import logging
import math
import socket
import struct
import threading
import time
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, Callable

import numpy as np

from motion.arm import (ArmDisconnected, ArmError, ArmFault, ArmState, ArmStatus, EmergencyStop,
                        ExecutionReport, ExecutionTimeout, ProtectiveStop)
from motion.checks import PlanChecker, check_limits
from motion.errors import PlanRejected
from motion.executed import MeasuredMotion
from motion.kinematics import ArmModel
from motion.realtime import (STREAM_GIL_SWITCH_S, STREAM_PRIORITY, gil_switch_interval, interface_priorities,
                             make_current_thread_realtime, no_garbage_collection, realtime_call,
                             warn_unless_realtime_kernel)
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
RUNTIME_STATES = {0: "stopping", 1: "stopped", 2: "playing", 3: "pausing", 4: "paused", 5: "resuming"}
RUNTIME_STOPPING, RUNTIME_STOPPED, RUNTIME_PLAYING = 0, 1, 2
ROBOT_MODES = {-1: "no controller", 0: "disconnected", 1: "confirm safety", 2: "booting", 3: "power off",
               4: "power on", 5: "idle", 6: "backdrive", 7: "running", 8: "updating firmware"}
ROBOT_MODE_RUNNING = 7
_RUNNING_MODES = (1, 2)
_PROTECTIVE_MODES = (3,)
_SAFEGUARD_MODES = (5, 12, 13)       # safeguard, automatic-mode safeguard, three-position enabling stop
_ESTOP_MODES = (6, 7)


def _safeguard_text(mode: int) -> str:
    return (f"{SAFETY_MODES[mode]}: reset the safeguard at the cell (door, light curtain, enabling "
            "device); no unlock clears it")


MAX_SETPOINT_GAP_RAD = 0.05
"""The most a streamed setpoint may be from the measured joints (rad, any joint). A servoJ target
is pursued at once, so a gap is a step the arm tries to close within a few periods: issue 13's
lurch was 0.49 rad. The arm's normal lag behind its stream (servo filter + one RTDE period, about
speed x 15 ms: 25 mrad at the cell's 1.6 rad/s) stays under it, and it is half the controller's
0.1 rad following-error protective stop. A streamed setpoint is one servoJ span
(`SERVO_PERIODS`) beyond the one the arm is pursuing, so the bound is this plus that
setpoint's own step (at most qd_max x the span). A setpoint that would exceed it is held back
(the plan waits for the arm, `catch_up_s`), then the motion aborts (`StreamDiverged`)."""
SERVO_PERIODS = 6
"""Control periods each streamed setpoint spans (its servoJ `time`, 12 ms at 500 Hz); see
`_Slots`. The host may then be up to half of it (6 ms) late without the controller's target
standing still (4 periods left 2-4x more late setpoints on this shared host: 59 and 223
acceleration violations against 4 and 65 over six moves at speeds 0.5 and 1.0); the
controller moves the arm linearly between setpoints 12 ms apart on the plan, so where a plan
ramps at its acceleration bound the loopback arm's acceleration at 2 ms resolution peaks at
1.7 x the bound (1.4 x at 4 periods, 1.01 x at 1; bench/reports/throughput.md)."""
KICK_WHILE_FROZEN_S = 0.05          # watchdog kick period while a pause holds the plan (s)
START_TOLERANCE_RAD = 1e-3           # a plan must start this close to getActualQ (rad, any joint)
FINAL_TOLERANCE_RAD = 1e-3           # after settling, the arm must be this close to the goal (rad)
REST_SPEED_RAD_S = 5e-3              # recover() returns once every joint is slower than this (rad/s)
STOP_CAUSE_GRACE_S = 0.02            # a stopped program is looked at this long for its safety cause (s)
WATCHDOG_HZ = 2.0
"""The controller's RTDE watchdog, armed while streaming: the program stops when no command
reaches it for 1/WATCHDOG_HZ = 0.5 s (a stalled or dead host). A UR holds the last servoJ target
when setpoints stop coming, so the watchdog ends a dead host's program rather than braking a
runaway; 0.5 s because 0.2 s tripped on this 2-core host at load average 7 (a loop stall, then
ProgramStopped)."""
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


class ProgramStopped(ArmFault):
    """The control program is not running (pendant Stop, Local control, another client's program,
    the watchdog, a script error): nothing can move until it is re-uploaded (`recover()`)."""


class SafeguardStop(ArmFault):
    """A safeguard stop (light curtain, door, three-position enabling device): cleared by resetting
    the safeguard at the cell, never by a dashboard unlock."""


class StreamDiverged(ArmFault):
    """The measured joints fell (or would have been) more than MAX_SETPOINT_GAP_RAD behind the
    stream, or the arm stopped off the planned path: the motion was aborted; re-plan from q()."""


class MotionIncomplete(ArmFault):
    """The stream ended but the arm did not reach the goal within the final tolerance."""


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
        error = box.pop("error", None)
        if error is not None:
            try:
                raise error
            finally:
                del error, box                  # the traceback must not keep fn's interface alive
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

    def host_clock(self) -> float:
        """The host's monotonic clock (s), which `_Slots` reads the controller's time from."""
        return time.monotonic()


class UrRtdeArm:
    """A UR arm (e-Series at 500 Hz or CB3 at 125 Hz) driven through ur-rtde.

    `model` gives the limits and the TCP (sent to the controller after every script upload);
    `checker`, if given, runs the full pre-motion check on every plan before anything is streamed
    (otherwise the joint limits are checked). Timeouts (s): `connect_timeout_s` per attempt,
    `call_timeout_s` per blocking call (and the longest the streaming loop may go without
    progress), `max_pause_s` for how long a pause or the speed slider may hold a plan back before
    `ExecutionTimeout`, `catch_up_s` for how long a setpoint may be held back by
    MAX_SETPOINT_GAP_RAD, `recovery_timeout_s` for each wait of `recover()`. `operator(prompt)`
    (returns True when done, False to abort) is asked to do what only a person at the cell may do
    (power on and release the brakes after an emergency stop, reset a safeguard); without it
    `recover()` raises with the instructions instead. `realtime_priority` is the streaming
    loop's SCHED_FIFO priority (0: normal priority); the interfaces' receive threads are started
    above it, as in ur-rtde's real-time example (`motion.realtime`).
    """

    def __init__(self, host: str, model: ArmModel, *, series: str = "e-series",
                 checker: PlanChecker | None = None, connect_attempts: int = 3,
                 retry_delay_s: float = 1.0, connect_timeout_s: float = 5.0,
                 call_timeout_s: float = 2.0, lookahead_time_s: float = 0.05, gain: float = 600.0,
                 start_tolerance_rad: float = START_TOLERANCE_RAD,
                 final_tolerance_rad: float = FINAL_TOLERANCE_RAD, scaling_ramp_s: float = 1.0,
                 max_pause_s: float = 60.0, catch_up_s: float = 0.5, recovery_timeout_s: float = 10.0,
                 watchdog_hz: float = WATCHDOG_HZ, servo_periods: int = SERVO_PERIODS,
                 realtime_priority: int = STREAM_PRIORITY, rtde_flags: int | None = None,
                 operator: Callable[[str], bool] | None = None,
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
                            ("recovery_timeout_s", recovery_timeout_s), ("catch_up_s", catch_up_s),
                            ("watchdog_hz", watchdog_hz)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be > 0, got {value!r}")
        for name, value in (("start_tolerance_rad", start_tolerance_rad),
                            ("final_tolerance_rad", final_tolerance_rad)):
            if not (math.isfinite(value) and 0.0 < value <= MAX_SETPOINT_GAP_RAD):
                raise ValueError(f"{name} must be in (0, {MAX_SETPOINT_GAP_RAD}] rad, got {value!r}")
        if not 0.03 <= lookahead_time_s <= 0.2:
            raise ValueError(f"servoJ lookahead_time_s must be in [0.03, 0.2] s, got {lookahead_time_s!r}")
        if not 100.0 <= gain <= 2000.0:
            raise ValueError(f"servoJ gain must be in [100, 2000], got {gain!r}")
        if not isinstance(servo_periods, int) or not 1 <= servo_periods <= 10:
            raise ValueError(f"servo_periods must be an int in [1, 10] control periods, got {servo_periods!r}")
        if not isinstance(realtime_priority, int) or not 0 <= realtime_priority <= 99:
            raise ValueError(f"realtime_priority must be an int in [0, 99] (SCHED_FIFO; 0: normal priority), "
                             f"got {realtime_priority!r}")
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
        self.final_tolerance_rad = float(final_tolerance_rad)
        self.scaling_ramp_s = float(scaling_ramp_s)
        self.max_pause_s = float(max_pause_s)
        self.catch_up_s = float(catch_up_s)
        self.recovery_timeout_s = float(recovery_timeout_s)
        self.watchdog_hz = float(watchdog_hz)
        self.servo_periods = servo_periods
        self.realtime_priority = realtime_priority
        self.rtde_flags = rtde_flags
        self.operator = operator
        self.backend = backend if backend is not None else UrRtdeBackend()
        self._worker = _Worker()
        self._control: Any = None
        self._receive: Any = None
        self._latched: tuple[ArmState, str] | None = None
        self._moving = False
        self._freedrive = False
        self._stop_requested = threading.Event()
        self._pause_requested = threading.Event()   # the operator's pause (pause() / resume(), any thread)

    # -- connection ------------------------------------------------------------------------
    def _call(self, fn: Callable, *args: Any, what: str, timeout_s: float | None = None,
              **kwargs: Any) -> Any:
        return self._worker.call(fn, *args, timeout_s=timeout_s or self.call_timeout_s, what=what,
                                 **kwargs)

    def connect(self) -> None:
        """Connect receive and control interfaces (bounded attempts), set and verify the TCP."""
        if self._control is not None and self._connected():
            return
        frequency = 1.0 / self.control_period_s
        causes = []
        for attempt in range(1, self.connect_attempts + 1):
            try:
                self.backend.probe(self.host, self.connect_timeout_s)
                self._receive = self._call(self._at_receive_priority(self.backend.receive), self.host,
                                           frequency, what="RTDEReceiveInterface()",
                                           timeout_s=self.connect_timeout_s)
                self._control = self._call(self._at_control_priority(self.backend.control), self.host,
                                           frequency, self.rtde_flags, what="RTDEControlInterface()",
                                           timeout_s=self.connect_timeout_s)
                self._after_upload()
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

    def _at_receive_priority(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """`fn` (an interface's constructor or reconnect, which starts its receive thread) run so
        that thread comes out above the streaming loop (`motion.realtime.interface_priorities`)."""
        return realtime_call(interface_priorities(self.realtime_priority)[0], "ur-rtde's receive thread", fn)

    def _at_control_priority(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """As `_at_receive_priority`, for the control interface (its own receive thread)."""
        return realtime_call(interface_priorities(self.realtime_priority)[1], "ur-rtde's control thread", fn)

    def _after_upload(self) -> None:
        """A control script was (re)uploaded: it runs with the installation's default TCP, so set
        ours and read it back. Raises ArmFault if the controller refuses or reports another."""
        want = list(pose_vector_from_T(self.model.tcp))
        if not self._call(self._control.setTcp, want, what="setTcp"):
            raise ArmFault("the controller refused setTcp (is the control script running?)")
        self._freedrive = False
        self._check_tcp(repair=False)

    def _check_tcp(self, repair: bool = True) -> None:
        """Verify getTCPOffset() against the model's TCP (compared as transforms, 1e-6 m and 1e-6 in
        the rotation matrix, so an equivalent axis-angle spelling passes); with `repair`, a reverted
        TCP (a script re-uploaded behind our back, e.g. by ur-rtde's own reconnect) is set again.
        Raises ProgramStopped when the controller cannot answer (no program playing), ArmFault when
        it keeps another TCP."""
        want = self.model.tcp
        try:
            got = np.asarray(self._call(self._control.getTCPOffset, what="getTCPOffset"), dtype=float)
        except RuntimeError as err:                 # some ur-rtde versions raise when refused
            got, why = np.zeros(0), str(err)
        else:
            why = "refused"
        if got.shape != (6,):
            raise ProgramStopped(f"cannot verify the controller's TCP ({why}): the control program is not "
                                 "running; recover() re-uploads it")
        if np.abs(T_from_pose_vector(got) - want).max() <= 1e-6:
            return
        want_v = list(pose_vector_from_T(want))
        if repair:
            log.warning("the controller's TCP is %s, not ours %s (a re-uploaded script starts with the "
                        "installation's TCP): setting it again", np.round(got, 5).tolist(),
                        np.round(want_v, 5).tolist())
            if self._call(self._control.setTcp, want_v, what="setTcp"):
                self._check_tcp(repair=False)
                return
        raise ArmFault(f"the controller's TCP offset is {np.round(got, 5).tolist()}, not the configured "
                       f"{np.round(want_v, 5).tolist()} (x y z m, rx ry rz rad): poses read now would be wrong")

    def _connected(self) -> bool:
        try:
            return bool(self._control is not None and self._receive is not None
                        and self._receive.isConnected() and self._control.isConnected())
        except RuntimeError:
            return False

    def _ensure_connected(self) -> None:
        """Reconnect (bounded) if the link dropped between motions; never in the middle of one.
        ur-rtde's reconnect re-uploads the control script, so the TCP is set again after it."""
        if self._control is None or self._receive is None:
            raise ArmDisconnected(f"not connected to {self.host}; call connect() first")
        if self._connected():
            return
        for attempt in range(1, self.connect_attempts + 1):
            try:
                if not self._receive.isConnected():
                    self._call(self._at_receive_priority(self._receive.reconnect), what="receive reconnect")
                if not self._control.isConnected():
                    self._call(self._at_control_priority(self._control.reconnect), what="control reconnect")
                if self._connected():
                    self._after_upload()
                    return
            except (ExecutionTimeout, RuntimeError, ArmFault) as err:
                log.warning("reconnect attempt %d to %s failed: %s", attempt, self.host, err)
            time.sleep(self.retry_delay_s)
        raise ArmDisconnected(f"lost the connection to {self.host} and {self.connect_attempts} "
                              f"reconnect attempt(s) failed; {_CAUSES}")

    def _release(self) -> None:
        """Disconnect both interfaces and destroy them now. A ur-rtde interface's destructor
        holds the GIL for about 0.5 s; one left in a reference cycle (an exception's traceback)
        would be destroyed by the cyclic collector at a random later moment, freezing every
        thread of this process, a later motion's stream included (seen: a 1.5 s stall right
        after connect, then a refused command), so the cycles are collected here."""
        for iface in (self._control, self._receive):
            if iface is not None:
                try:
                    self._call(iface.disconnect, what="disconnect")
                except (ExecutionTimeout, RuntimeError) as err:
                    log.warning("disconnect from %s failed: %s", self.host, err)
        self._control = self._receive = None
        gc.collect()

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
        """The arm's state from the controller's safety mode, robot mode and program state.

        OK needs the normal (or reduced) safety mode, robot mode RUNNING (powered, brakes
        released) and the control program playing. A safeguard stop is FAULT with a text that
        says so (it is not a protective stop: no unlock clears it)."""
        if self._control is None or self._receive is None or not self._connected():
            return ArmStatus(ArmState.DISCONNECTED, f"not connected to {self.host}")
        r = self._receive
        scaling = float(r.getSpeedScalingCombined())
        mode = int(r.getSafetyMode())
        if r.isEmergencyStopped() or mode in _ESTOP_MODES:
            return ArmStatus(ArmState.EMERGENCY_STOP, SAFETY_MODES.get(mode, f"safety mode {mode}"),
                             scaling)
        if r.isProtectiveStopped() or mode in _PROTECTIVE_MODES:
            return ArmStatus(ArmState.PROTECTIVE_STOP, SAFETY_MODES.get(mode, f"safety mode {mode}"),
                             scaling)
        if mode in _SAFEGUARD_MODES:
            return ArmStatus(ArmState.FAULT, _safeguard_text(mode), scaling)
        if mode not in _RUNNING_MODES:
            return ArmStatus(ArmState.FAULT, SAFETY_MODES.get(mode, f"safety mode {mode}"), scaling)
        robot_mode = int(r.getRobotMode())
        if robot_mode != ROBOT_MODE_RUNNING:
            latched_estop = self._latched is not None and self._latched[0] is ArmState.EMERGENCY_STOP
            return ArmStatus(ArmState.EMERGENCY_STOP if latched_estop else ArmState.FAULT,
                             f"robot mode {ROBOT_MODES.get(robot_mode, robot_mode)}: power on and release "
                             "the brakes on the teach pendant", scaling)
        if self._latched is not None:
            return ArmStatus(self._latched[0], self._latched[1], scaling)
        runtime = int(r.getRuntimeState())
        if runtime != RUNTIME_PLAYING:
            return ArmStatus(ArmState.FAULT, f"control program {RUNTIME_STATES.get(runtime, runtime)} "
                             "(pendant pause/stop, Local control or another program)", scaling)
        return ArmStatus(ArmState.MOVING if self._moving else ArmState.OK, "", scaling)

    def q(self) -> np.ndarray:
        self._ensure_connected()
        return np.asarray(self._receive.getActualQ(), dtype=float)

    def tcp_pose(self) -> np.ndarray:
        """T_base_tcp from the controller's pose vector (its calibrated kinematics), after
        verifying that the controller's active TCP is ours (getTCPOffset)."""
        self._ensure_connected()
        self._check_tcp()
        return T_from_pose_vector(np.asarray(self._receive.getActualTCPPose(), dtype=float))

    def flange_pose(self) -> np.ndarray:
        """T_base_flange = T_base_tcp @ inv(T_flange_tcp), with the TCP verified by tcp_pose()."""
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
        pose = np.asarray(pose, dtype=float)
        if pose.shape != (6,):
            raise ProgramStopped(f"getForwardKinematics was refused by {self.host} (is the control program "
                                 "running?)")
        return T_from_pose_vector(pose)

    def _raise_if_unsafe(self, where: str, paused_ok: bool = False) -> None:
        """Raise (and latch) the typed error for a stop, fault or lost link; with `paused_ok` a
        program that is only pausing / paused / resuming is left to the caller (the stream waits)."""
        if not self._connected():
            self._latched = (ArmState.DISCONNECTED, f"connection lost {where}")
            raise ArmDisconnected(f"connection to {self.host} lost {where}; {_CAUSES}")
        r = self._receive
        self._raise_if_safety_stop(where)
        st = self.status()
        if st.state is ArmState.EMERGENCY_STOP:
            raise EmergencyStop(f"{st.fault} {where}; then recover()")
        if st.state is ArmState.FAULT:
            runtime = int(r.getRuntimeState())
            if int(r.getRobotMode()) == ROBOT_MODE_RUNNING and runtime in (RUNTIME_STOPPING, RUNTIME_STOPPED):
                raise ProgramStopped(f"{st.fault} {where}; recover() re-uploads it")
            # pausing / paused / resuming, or playing again since status() read it (a resume between
            # the two reads: each getter reads the newest package)
            if paused_ok and int(r.getRobotMode()) == ROBOT_MODE_RUNNING and (
                    runtime != RUNTIME_PLAYING or self.status().state is not ArmState.FAULT):
                return
            raise ArmFault(f"controller fault ({st.fault}) {where}")

    def _raise_if_safety_stop(self, where: str) -> None:
        """Raise (and latch) EmergencyStop, ProtectiveStop or SafeguardStop if the safety mode
        shows one now; return otherwise."""
        r = self._receive
        mode = int(r.getSafetyMode())
        if r.isEmergencyStopped() or mode in _ESTOP_MODES:
            self._latched = (ArmState.EMERGENCY_STOP, SAFETY_MODES.get(mode, "emergency stop"))
            raise EmergencyStop(f"emergency stop ({SAFETY_MODES.get(mode, mode)}) {where}; release the "
                                "button, power on and release the brakes on the pendant, then recover()")
        if r.isProtectiveStopped() or mode in _PROTECTIVE_MODES:
            self._latched = (ArmState.PROTECTIVE_STOP, SAFETY_MODES[3])
            raise ProtectiveStop(f"protective stop {where}; the arm will not move until the cause is "
                                 "cleared and unlock_protective_stop() is called")
        if mode in _SAFEGUARD_MODES:
            raise SafeguardStop(f"{_safeguard_text(mode)} {where}")

    def _raise_program_stopped(self, where: str) -> None:
        """The program stopped under a stream: name the safety stop behind it if one shows within
        STOP_CAUSE_GRACE_S (an e-stop ends the program, and the runtime state and safety mode are
        read one getter at a time, so the stop can be seen a packet before its cause), else
        ProgramStopped."""
        deadline = time.monotonic() + STOP_CAUSE_GRACE_S
        while True:
            self._raise_if_safety_stop(where)
            if time.monotonic() >= deadline:
                break
            time.sleep(self.control_period_s)
        raise ProgramStopped(f"the control program stopped {where} (pendant Stop, Local control, "
                             "another program or the watchdog); nothing moves until recover()")

    def _require_ready(self) -> None:
        self._ensure_connected()
        if self._latched is not None:
            state, text = self._latched
            exc = {ArmState.PROTECTIVE_STOP: ProtectiveStop, ArmState.EMERGENCY_STOP: EmergencyStop}.get(state, ArmFault)
            raise exc(f"the arm is latched in {state.value} ({text}); clear the cause and call "
                      "recover() before moving")
        if self._freedrive:
            raise ArmFault("the arm is in freedrive; set_freedrive(False) before moving it")
        self._raise_if_unsafe("before the motion")

    # -- validation ------------------------------------------------------------------------
    def _validate_plan(self, plan: Plan) -> np.ndarray:
        """Checks, then the start against the measured joints; returns those joints (6,) rad."""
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
            raise ArmFault(f"plan starts {gap:.4f} rad from the arm's measured joints (tolerance "
                           f"{self.start_tolerance_rad} rad); re-plan from arm.q()")
        return q_now

    def _validate_command(self, q_cmd: np.ndarray, q_prev: np.ndarray, span_s: float | None = None) -> None:
        """q_cmd (6,) rad finite, in the limits, and within the speed limits from q_prev (the last
        accepted setpoint, or the measured joints for a first setpoint) over span_s (s, the
        setpoint's servoJ time; default one control period)."""
        lim, dt = self.limits, span_s or self.control_period_s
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
        """Validate, then stream the plan with servoJ from one loop thread at the control rate,
        honouring the speed slider, pauses and the watchdog; servoStop in `finally`.

        Returns only when the arm reached the goal within `final_tolerance_rad`; raises
        ProgramStopped, StreamDiverged, MotionIncomplete, ProtectiveStop, EmergencyStop,
        SafeguardStop, ArmDisconnected or ExecutionTimeout otherwise."""
        self._require_ready()
        q_start = self._validate_plan(plan)
        self._check_tcp()
        self._stop_requested.clear()
        c = self._control
        if not self._call(c.setWatchdog, self.watchdog_hz, what="setWatchdog"):
            raise ProgramStopped(f"the controller at {self.host} refused setWatchdog: the control program is "
                                 "not running; recover() re-uploads it")
        stream = _Stream(self, plan, q_start)
        thread = threading.Thread(target=stream.run, name="ur_rtde:stream", daemon=True)
        deadline = time.monotonic() + plan.duration + self.max_pause_s + 5.0
        self._moving = True
        # the stream takes the GIL back at once, and no garbage collection holds it meanwhile
        with gil_switch_interval(STREAM_GIL_SWITCH_S), no_garbage_collection():
            try:
                thread.start()
                while True:
                    thread.join(0.02)
                    if not thread.is_alive():
                        break
                    now = time.monotonic()
                    if now - stream.heartbeat > self.call_timeout_s:
                        stream.abort.set()
                        try:
                            self._raise_if_unsafe(f"{stream.where} (the streaming loop stalled)")
                        finally:
                            self._abandon(stream, thread)
                        raise ExecutionTimeout(f"servoJ streaming made no progress for {self.call_timeout_s:.3g} s "
                                               f"{stream.where} (stuck in {stream.in_call or 'no ur-rtde call'}; our "
                                               "deadline); the controller may be unreachable")
                    if self._pause_requested.is_set():     # the operator holds it: the plan's rest waits
                        deadline = max(deadline, now + plan.duration + self.max_pause_s + 5.0)
                    if now > deadline:
                        self._abandon(stream, thread)
                        raise ExecutionTimeout(f"plan of {plan.duration:.2f} s not finished after "
                                               f"{deadline - stream.t0:.1f} s {stream.where}")
            finally:
                stream.abort.set()
                self._moving = False
        if stream.error is not None:
            raise stream.error
        return stream.report

    def _abandon(self, stream: "_Stream", thread: threading.Thread) -> None:
        """Give up on a stream whose thread is stuck inside a ur-rtde call. Nothing else may call
        that control interface meanwhile (ur-rtde is not thread-safe: a concurrent call during its
        own reconnect crashed the process), so the stream thread disconnects it itself when (if) its
        call returns; this arm drops it and reconnects on the next connect()."""
        stream.abort.set()
        stream.abandoned = True
        if not thread.is_alive():
            return
        log.error("servoJ streaming to %s is stuck in ur-rtde's %s %s; the control interface is "
                  "abandoned (the controller's watchdog stops the program)", self.host,
                  stream.in_call or "(no call)", stream.where)
        noting = stream.control                  # None once the thread has finished after all
        if noting is not None and self._control is noting._control:
            self._control = None
            self._latched = (ArmState.DISCONNECTED, f"the control interface was abandoned {stream.where}")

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
        self._check_tcp()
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
                self._raise_if_unsafe("refusing moveJ")
                raise ProgramStopped(f"the controller refused moveJ to {np.round(q_goal, 4).tolist()} "
                                     "(is the control program running?)")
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
        and ends; otherwise stopJ decelerates any moveJ (refused, harmlessly, when no program runs)."""
        if self._moving:
            self._stop_requested.set()
            return
        if self._control is not None:
            self._call(self._control.stopJ, what="stopJ", a=2.0, asynchronous=False)

    def request_stop(self) -> None:
        """From any thread: a streaming execute() ramps its speed to zero and ends (ArmFault, at
        rest); nothing happens when no plan streams (no ur-rtde call from here: not thread-safe)."""
        if self._moving:
            self._stop_requested.set()

    def pause(self) -> None:
        """Hold: a streaming execute() ramps its speed to zero along the path and holds the setpoint."""
        self._pause_requested.set()

    def resume(self) -> None:
        """Release a pause: the stream's speed ramps back up from where it held."""
        self._pause_requested.clear()

    @property
    def paused(self) -> bool:
        return self._pause_requested.is_set()

    def set_freedrive(self, enabled: bool) -> None:
        """Freedrive (the arm moved by hand, for manual calibration) on or off, with ur-rtde's
        freedriveMode() / endFreedriveMode(). execute/move_to refuse while it is on."""
        if enabled:
            self._require_ready()
            if not self._call(self._control.freedriveMode, what="freedriveMode"):
                self._raise_if_unsafe("entering freedrive")
                raise ProgramStopped(f"{self.host} refused freedriveMode (is the control program running?)")
            self._freedrive = True
            return
        self._ensure_connected()
        ok = self._call(self._control.endFreedriveMode, what="endFreedriveMode")
        self._freedrive = False
        if not ok:
            self._raise_if_unsafe("leaving freedrive")
            raise ProgramStopped(f"{self.host} refused endFreedriveMode (is the control program running?)")

    # -- recovery --------------------------------------------------------------------------
    def unlock_protective_stop(self) -> None:
        """The Arm protocol's recovery entry: `recover()` (whatever stopped the arm)."""
        self.recover()

    def recover(self) -> None:
        """Bring the arm back to OK from whatever stopped it, reading the controller's state:

        - emergency stop: the operator releases the button, powers on and releases the brakes on
          the pendant (robot mode POWER_OFF -> IDLE -> RUNNING) and confirms (`operator`); we wait
          for robot mode RUNNING, then restart the program;
        - safeguard / enabling-device stop: the operator resets the safeguard and confirms; we wait
          for the normal safety mode (no dashboard unlock: it does not clear a safeguard stop);
        - protective stop: dashboard `close safety popup` + `unlock protective stop` (refused within
          5 s of the stop), wait for the normal safety mode;
        then, in every case where the program is not playing (paused, stopped, ended), restart it:
        dashboard `stop`, clear the RTDE command register (a re-uploaded script runs whatever
        command it finds there first; any ur-rtde command refused while no program runs clears it),
        re-upload, wait until it plays, set and verify the TCP, clear the latch; last, wait until
        the arm is at rest (a stopped program's arm brakes on its own, at a few rad/s^2, for up to
        a second: a plan made from `q()` before then starts where the arm no longer is).

        Each wait is bounded by `recovery_timeout_s`. Raises EmergencyStop / SafeguardStop with the
        operator's instructions when no `operator` was given or the state did not come back, and
        ArmFault when the controller refuses a step."""
        self._ensure_connected()
        r = self._receive
        mode = int(r.getSafetyMode())
        estop = (r.isEmergencyStopped() or mode in _ESTOP_MODES
                 or int(r.getRobotMode()) != ROBOT_MODE_RUNNING)
        if estop:
            self._ask_operator(
                "Emergency stop: make the cell safe, release the emergency-stop button, then on the teach "
                "pendant power the arm on and release the brakes (robot mode RUNNING). Confirm when done.",
                lambda: int(r.getSafetyMode()) in _RUNNING_MODES and not r.isEmergencyStopped()
                and int(r.getRobotMode()) == ROBOT_MODE_RUNNING, EmergencyStop,
                lambda: f"safety mode {SAFETY_MODES.get(int(r.getSafetyMode()))}, robot mode "
                        f"{ROBOT_MODES.get(int(r.getRobotMode()))}")
        elif mode in _SAFEGUARD_MODES:
            self._ask_operator(
                f"{SAFETY_MODES[mode]}: clear the guarded area and reset the safeguard (door, light curtain, "
                "enabling device). Confirm when done.",
                lambda: int(r.getSafetyMode()) in _RUNNING_MODES, SafeguardStop,
                lambda: f"safety mode {SAFETY_MODES.get(int(r.getSafetyMode()))}")
        elif r.isProtectiveStopped() or mode in _PROTECTIVE_MODES:
            self._unlock_protective()
        elif mode not in _RUNNING_MODES:
            raise ArmFault(f"the controller is in {SAFETY_MODES.get(mode, mode)}; clear it on the pendant first")
        if int(r.getRuntimeState()) != RUNTIME_PLAYING or self._latched is not None:
            self._restart_program()
        self._wait_until(lambda: float(np.abs(r.getActualQd()).max()) < REST_SPEED_RAD_S,
                         time.monotonic() + self.recovery_timeout_s, "the arm to come to rest")
        latched, self._latched = self._latched, None
        st = self.status()
        if st.state is not ArmState.OK:
            self._latched = latched
            raise ArmFault(f"the arm is still in {st.state.value} ({st.fault}) after recovery; "
                           "clear the cause first")

    def _ask_operator(self, prompt: str, ready: Callable[[], bool], exc: type, state: Callable[[], str]) -> None:
        if ready():
            return
        if self.operator is None:
            raise exc(f"{prompt} Then call recover() again (now: {state()}).")
        if not self.operator(prompt):
            raise exc(f"the operator did not confirm the recovery ({state()})")
        try:
            self._wait_until(ready, time.monotonic() + self.recovery_timeout_s, "the operator's recovery steps")
        except ArmFault as err:
            raise exc(f"{err} ({state()}); {prompt}") from err

    def _unlock_protective(self) -> None:
        r = self._receive
        deadline = time.monotonic() + self.recovery_timeout_s
        dash = self._call(self.backend.dashboard, self.host, what="DashboardClient()")
        try:
            self._call(dash.connect, what="dashboard connect")
            self._call(dash.closeSafetyPopup, what="closeSafetyPopup")
            try:
                self._call(dash.unlockProtectiveStop, what="unlockProtectiveStop")
            except RuntimeError as err:
                raise ArmFault(f"the controller refused to unlock the protective stop ({err}); "
                               "a UR controller refuses within 5 s of the stop: inspect and clear "
                               "the cause, wait, then call recover() again") from err
            self._wait_until(lambda: int(r.getSafetyMode()) in _RUNNING_MODES
                             and not r.isProtectiveStopped(), deadline,
                             "the safety mode to return to normal after the unlock")
        finally:
            self._dash_disconnect(dash)

    def _dash_disconnect(self, dash: Any) -> None:
        try:
            self._call(dash.disconnect, what="dashboard disconnect")
        except (ExecutionTimeout, RuntimeError) as err:
            log.warning("dashboard disconnect failed: %s", err)

    def _restart_program(self) -> None:
        """Stop whatever program is paused, clear the command register, re-upload the control
        script, wait until it plays, set and verify the TCP."""
        r, c = self._receive, self._control
        deadline = time.monotonic() + self.recovery_timeout_s
        if int(r.getRuntimeState()) not in (RUNTIME_STOPPED, RUNTIME_STOPPING):
            dash = self._call(self.backend.dashboard, self.host, what="DashboardClient()")
            try:
                self._call(dash.connect, what="dashboard connect")
                try:
                    self._call(dash.stop, what="dashboard stop")
                except RuntimeError as err:            # "Failed to execute: stop": nothing to stop
                    log.info("dashboard stop on %s: %s", self.host, err)
            finally:
                self._dash_disconnect(dash)
            self._wait_until(lambda: int(r.getRuntimeState()) == RUNTIME_STOPPED, deadline,
                             "the paused control program to stop")
        self._call(c.servoStop, what="servoStop (clears the command register)", a=10.0)
        if not self._call(c.reuploadScript, what="reuploadScript", timeout_s=self.recovery_timeout_s):
            raise ArmFault(f"the controller at {self.host} did not accept the re-uploaded control "
                           "script; is it in Remote control?")
        self._wait_until(lambda: bool(self._call(c.isProgramRunning, what="isProgramRunning")),
                         deadline, "the re-uploaded control script to start (is the robot in Remote control?)")
        self._after_upload()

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


class _Schedule:
    """The streaming loop's periods on one absolute schedule: period k is due at start + k x dt,
    on ur-rtde's steady clock (`initPeriod` reads it, `waitPeriod(t)` sleeps until t + dt).

    ur-rtde's own idiom, `waitPeriod(initPeriod())` each period, waits dt from each period's own
    start, so every period that runs late is lost for good: on this 2-core host the loop then
    averaged 2.03-2.6 ms a period against the controller's 2.000. Here a late period shortens
    the next wait instead, so the loop keeps the controller's rate. A period that starts more
    than one period behind its slot re-anchors the schedule at its own start: the missed
    periods are not made up in a burst. (When setpoints go out is `_Slots`' business.)"""

    def __init__(self, control: Any, period_s: float) -> None:
        self.control = control
        self.period = timedelta(seconds=period_s)
        self.start: timedelta | None = None       # slot 0, set by the first begin()
        self.k = 0

    def begin(self) -> None:
        """At the top of a period: re-anchor if it starts more than one period behind its slot."""
        now = self.control.initPeriod()
        if self.start is None:
            self.start = now
            return
        if now - (self.start + self.k * self.period) > self.period:
            self.start, self.k = now, 0

    def wait(self) -> None:
        """Sleep until the next period's slot (at once if it has passed)."""
        self.control.waitPeriod(self.start + self.k * self.period)
        self.k += 1


class _Slots:
    """When the stream's next setpoint is due, on the controller's clock (s, `getTimestamp`):
    one setpoint per servoJ span (`UrRtdeArm.servo_periods` control periods).

    ur-rtde's control script runs `servoj(servo_target, t=servo_time, ...)` in a loop: each call
    moves the arm to the newest setpoint over its time argument, then takes whatever setpoint is
    newest then (the same one again when none came), so the controller takes setpoints on a
    fixed grid, one per span. A setpoint of one period (t = dt) must arrive within its 2 ms, or
    the target stands still for a tick: the arm brakes and re-accelerates (measured through the
    loopback controller: one such tick at full speed is 13 acceleration-limit violations, and
    this host's Python loop misses 2 ms deadlines every few hundred periods even when the
    machine is quiet). With a span of n periods, setpoint j is due at t0 + (j - 1/2) x span + dt
    (t0: the controller's time read when the first was sent; dt: that reading's age), half-way
    between the controller's takes of setpoints j - 1 and j: the host may be half a span late
    or early. Never two within a span (the controller keeps only the newest: two would skip
    one, a jump along the plan). A setpoint sent after its take missed it: the controller ran
    the previous one again for a span, so every later slot moves by the spans missed (the plan
    waits for the host: nothing is made up, nothing skipped). The first setpoint is due at once.

    The controller time the host reads (`getTimestamp`: the newest package it has received) is
    stale after a host stall, and a setpoint found due on a stale reading looks on time when it
    is late, so the next, due on a fresh reading, could reach the controller before it took the
    late one (it keeps only the newest: a skip along the plan, twice the speed for a span). So
    the slots run on the controller's time as the host's clock gives it: host time less the
    smallest (host - controller) offset seen in the stream (the freshest package's), which no
    stale reading can hold back. One offset per stream: a plan lasts seconds, over which a
    controller's clock and the host's drift apart by microseconds.
    """

    def __init__(self, span_s: float, period_s: float) -> None:
        self.span, self.period = span_s, period_s
        self.offset: float | None = None      # min over the stream of host - controller time (s)
        self.restart()

    def restart(self) -> None:
        """The next setpoint is a first one (a stream's start, a resume after a pause)."""
        self.t0: float | None = None
        self.j = 0
        self.now = 0.0

    def due(self, t_controller_s: float, host_s: float) -> bool:
        """Whether the next setpoint is due, given a reading of the controller's clock
        t_controller_s (s; it ticks in whole periods, so the comparisons allow half of one) taken
        at host time host_s (monotonic s)."""
        lag = host_s - t_controller_s
        self.offset = lag if self.offset is None else min(self.offset, lag)
        self.now = host_s - self.offset
        return self.t0 is None or self.now > self.t0 + (self.j - 0.5) * self.span + 0.5 * self.period

    def sent(self) -> None:
        """The setpoint found due by the last `due` was sent."""
        if self.t0 is None:
            self.t0 = self.now
        else:
            late = self.now - (self.t0 + self.j * self.span + self.period)   # after its take
            if late > 0.5 * self.period:
                self.t0 += (math.floor((late - 0.5 * self.period) / self.span) + 1) * self.span
        self.j += 1


class _Noting:
    """Forwards to a ur-rtde control interface, noting the call in progress on `stream.in_call`
    (named in the error when the streaming loop stalls)."""

    def __init__(self, control: Any, stream: "_Stream") -> None:
        self._control, self._stream = control, stream

    def __getattr__(self, name: str) -> Any:
        fn = getattr(self._control, name)
        if not callable(fn):
            return fn

        def noted(*args: Any, **kwargs: Any) -> Any:
            self._stream.in_call = self._stream.last_call = name
            try:
                return fn(*args, **kwargs)
            finally:
                self._stream.in_call = ""
        return noted


class _Stream:
    """One execute()'s streaming loop, run on its own thread (`run`); `heartbeat` (monotonic s)
    shows progress to the waiting caller, `abort` ends it, `error` / `report` are its result. The
    joints it reads each period are recorded on the controller's clock (`measured_t/_q`) for the
    report's, or the error's, `measured`."""

    def __init__(self, arm: UrRtdeArm, plan: Plan, q_start: np.ndarray) -> None:
        self.arm, self.plan = arm, plan
        self.control = _Noting(arm._control, self)   # the interface this thread alone uses while it runs
        self.in_call = self.last_call = ""
        self.abandoned = False
        self.q_start = q_start
        self.abort = threading.Event()
        self.t0 = self.heartbeat = time.monotonic()
        self.where = "at plan time 0.000 s"
        self.error: BaseException | None = None
        self.report: ExecutionReport | None = None
        self.measured_t: list[float] = []     # getTimestamp (controller clock, s) of each recorded sample
        self.measured_q: list[np.ndarray] = []

    def run(self) -> None:
        if make_current_thread_realtime(self.arm.realtime_priority):
            warn_unless_realtime_kernel()
        try:
            self.report = self._stream()
        except ArmError as err:                      # ours, already typed (ArmError is a RuntimeError)
            self.error = err
        except RuntimeError as err:                  # the client's own failure (link lost, reconnect)
            self.error = self._typed(err)
        except BaseException as err:  # noqa: BLE001 - handed to the caller's thread
            self.error = err
        finally:
            if isinstance(self.error, ArmError):
                self.error.measured = self._measured()
            self._finish()

    def _typed(self, err: RuntimeError) -> ArmError:
        """The typed stop / disconnection behind a ur-rtde RuntimeError, whatever its wording."""
        what = f"{self.last_call or 'a ur-rtde call'} failed"
        try:
            self.arm._raise_if_unsafe(f"{self.where} ({what}: {err})")
        except ArmError as typed:
            typed.__cause__ = err
            return typed
        typed = ArmFault(f"{what} {self.where}: {err}")
        typed.__cause__ = err
        return typed

    def _finish(self) -> None:
        """servoStop and disarm the watchdog, on this thread (the only one that uses the control
        interface while a stream runs). An abandoned interface is only disconnected: ur-rtde may
        have reconnected it inside the stuck call, to a controller that now runs another
        interface's program, which a servoStop or stopScript from here would disturb (the
        controller's watchdog already stopped the program this stream was feeding)."""
        c = self.control
        try:
            linked = (not isinstance(self.error, ArmDisconnected) and bool(c.isConnected())
                      and bool(self.arm._receive.isConnected()))
        except (RuntimeError, AttributeError):
            linked = False
        if self.abandoned or not linked:        # a servoStop now would only start ur-rtde's reconnect
            calls = [("disconnect (abandoned or link lost)", c.disconnect)]
        else:
            calls = [("servoStop", lambda: c.servoStop(10.0)),
                     ("setWatchdog(0) (disarm)", lambda: c.setWatchdog(0.0))]
        try:
            for what, fn in calls:
                try:
                    fn()
                except RuntimeError as err:
                    log.error("%s on %s failed: %s", what, self.arm.host, err)
                    break                       # the link is going: no further call into it
        finally:
            self.control = None                 # no reference cycle keeps the interface alive

    def _where(self, tau: float) -> str:
        plan = self.plan
        return f"at plan time {tau:.3f} s (segment {plan.segment_at(_index(plan, tau)).label!r})"

    def _stream(self) -> ExecutionReport:
        arm, plan = self.arm, self.plan
        c, r, dt = self.control, arm._receive, arm.control_period_s
        span = arm.servo_periods * dt        # a setpoint's servoJ time: the controller's interpolation (s)
        servo = (0.0, 0.0, span, arm.lookahead_time_s, arm.gain)
        tau, sent, max_err = 0.0, 0, 0.0
        scaling = float(np.clip(r.getSpeedScalingCombined(), 0.0, 1.0))   # the plan starts at rest
        q_prev = self.q_start.copy()        # the last accepted setpoint; first: the measured joints
        frozen_since: float | None = None   # plan clock frozen (refused / not playing) since
        held_since: float | None = None     # a setpoint held back by MAX_SETPOINT_GAP_RAD since
        step = span / arm.scaling_ramp_s
        last_kick = 0.0
        slots = _Slots(span, dt)
        pace = self.schedule = _Schedule(c, dt)
        while True:
            pace.begin()
            now = self.heartbeat = time.monotonic()
            if self.abort.is_set():
                raise ArmFault(f"streaming aborted {self.where}")
            self.where = self._where(tau)
            arm._raise_if_unsafe(self.where, paused_ok=True)
            q_meas = self._read_q(r)
            max_err = max(max_err, float(np.abs(q_meas - q_prev).max()))
            runtime = int(r.getRuntimeState())
            if runtime in (RUNTIME_STOPPED, RUNTIME_STOPPING):
                arm._raise_program_stopped(self.where)
            if runtime != RUNTIME_PLAYING:
                if frozen_since is None:
                    frozen_since = now
                    log.warning("control program %s %s: plan clock frozen", RUNTIME_STATES.get(runtime),
                                self.where)
                if now - frozen_since > arm.max_pause_s:
                    raise ExecutionTimeout(f"the program stayed {RUNTIME_STATES.get(runtime)} for more than "
                                           f"{arm.max_pause_s:g} s {self.where}")
                if now - last_kick >= KICK_WHILE_FROZEN_S:   # refused (stderr line) but sends a package
                    c.kickWatchdog()
                    last_kick = now
                pace.wait()
                continue
            if frozen_since is not None:
                tau, q_prev = self._reanchor(tau, q_meas)
                scaling, frozen_since = 0.0, None
                slots.restart()
            if not slots.due(float(r.getTimestamp()), arm.backend.host_clock()):
                pace.wait()
                continue
            stopping = arm._stop_requested.is_set()
            held = stopping or arm._pause_requested.is_set()
            target = 0.0 if held else float(np.clip(r.getSpeedScalingCombined(), 0.0, 1.0))
            scaling = min(target, scaling + step) if target > scaling else max(target, scaling - step)
            if stopping and scaling == 0.0:
                raise ArmFault(f"execution stopped on request {self.where}")
            tau_next = min(tau + span * scaling, plan.duration)
            q_cmd = _interpolate(plan, tau_next)
            arm._validate_command(q_cmd, q_prev, span)
            # a setpoint of more than one period may lead the one the arm pursues by its own step
            gap = float(np.abs(q_cmd - q_meas).max())
            bound = MAX_SETPOINT_GAP_RAD + (float(np.abs(q_cmd - q_prev).max()) if arm.servo_periods > 1 else 0.0)
            if gap > bound:
                held_since = now if held_since is None else held_since
                if now - held_since > arm.catch_up_s:
                    raise StreamDiverged(f"the next setpoint stayed {gap:.3f} rad from the measured joints "
                                         f"(bound {bound:.3f} rad) for {arm.catch_up_s:g} s "
                                         f"{self.where}; aborted, re-plan from q()")
                c.kickWatchdog()
                pace.wait()
                continue
            held_since = None
            if not c.servoJ(list(q_cmd), *servo):
                frozen_since = now                       # refused: freeze at once, never advance
                log.warning("servoJ refused %s: plan clock frozen", self.where)
                pace.wait()
                continue
            slots.sent()
            tau, q_prev = tau_next, q_cmd
            sent += 1
            if tau >= plan.duration:
                break
            pace.wait()
        final_err = self._settle(plan.q[-1])
        if final_err > arm.final_tolerance_rad:
            raise MotionIncomplete(f"the arm ended {final_err:.4f} rad from the goal (tolerance "
                                   f"{arm.final_tolerance_rad} rad) after the plan's last setpoint")
        return ExecutionReport(duration_s=plan.duration, samples=sent, max_tracking_error_rad=max_err,
                               final_error_rad=final_err, measured=self._measured())

    def _read_q(self, r: Any) -> np.ndarray:
        """getActualQ (6,) rad, recorded with the controller's timestamp of its package when that
        package is new (the loop and the controller's clock drift: a period may see the same package
        twice) and no other package arrived between the two reads of getTimestamp around it (the
        receive buffer changes between getters: a q paired with another package's time is not
        recorded)."""
        t_before = float(r.getTimestamp())
        q = np.asarray(r.getActualQ(), dtype=float)
        if float(r.getTimestamp()) == t_before and (not self.measured_t or t_before > self.measured_t[-1]):
            self.measured_t.append(t_before)
            self.measured_q.append(q)
        return q

    def _measured(self) -> MeasuredMotion:
        """The recorded samples, times from the first one (s)."""
        t0 = self.measured_t[0] if self.measured_t else 0.0
        return MeasuredMotion.from_samples([t - t0 for t in self.measured_t], self.measured_q)

    def _reanchor(self, tau: float, q_meas: np.ndarray) -> tuple[float, np.ndarray]:
        """After a pause: the plan time whose sample is nearest the measured joints (at or after the
        frozen time less 0.5 s), from which the plan resumes at zero speed. Raises StreamDiverged
        when the arm stopped more than MAX_SETPOINT_GAP_RAD off the planned path."""
        plan = self.plan
        k0 = max(0, _index(plan, tau) - int(0.5 / plan.dt))
        dist = np.abs(plan.q[k0:] - q_meas).max(axis=1)
        k = k0 + int(np.argmin(dist))
        if dist[k - k0] > MAX_SETPOINT_GAP_RAD:
            raise StreamDiverged(f"after the pause the arm is {dist[k - k0]:.3f} rad from its planned path "
                                 f"(bound {MAX_SETPOINT_GAP_RAD} rad) {self.where}; re-plan from q()")
        log.info("resumed: plan re-anchored from t=%.3f s to t=%.3f s (%.4f rad from the measured joints)",
                 tau, k * plan.dt, dist[k - k0])
        return k * plan.dt, q_meas.copy()

    def _settle(self, q_goal: np.ndarray, tol_rad: float = 1e-4) -> float:
        """Hold the last setpoint until the arm is there (or 1 s has passed); final error (rad)."""
        arm = self.arm
        c, r = self.control, arm._receive
        t_end = time.monotonic() + 1.0
        pace = self.schedule
        while True:
            pace.begin()
            self.heartbeat = time.monotonic()
            if self.abort.is_set():
                raise ArmFault("streaming aborted while settling on the goal")
            err = float(np.abs(self._read_q(r) - q_goal).max())
            if err < tol_rad or time.monotonic() > t_end:
                return err
            arm._raise_if_unsafe("while settling on the goal")
            if not c.servoJ(list(q_goal), 0.0, 0.0, arm.control_period_s, arm.lookahead_time_s, arm.gain):
                arm._raise_if_unsafe("while settling on the goal (servoJ refused)")
                raise ProgramStopped(f"servoJ refused while settling on the goal, {err:.4f} rad away")
            pace.wait()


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
