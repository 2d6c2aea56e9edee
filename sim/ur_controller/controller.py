"""The simulated UR controller: the MuJoCo arm in a 500 Hz real-time loop behind the UR protocols.

`Controller.run()` starts the RTDE (30004), dashboard (29999) and script (30003) servers on a
loopback address and steps the arm every 2 ms of wall-clock time: the running control program
(interpreter.py) turns register commands into joint reference generators (motions.py), the
reference is checked against the arm's limits, fed to the MuJoCo joint servos with model
feed-forward, and the resulting state is published to every RTDE client. The loop sleeps between
cycles; it exits when its parent process goes away, after an idle timeout, on SIGTERM/SIGINT or on
the dashboard `shutdown`.

Frames and units: joint vectors (6,) rad; poses are UR pose vectors of the TCP in the UR `base`
frame (m, axis-angle rad), with the TCP offset the controller holds (flange by default, `setTcp`).
"""
from __future__ import annotations

import collections
import logging
import math
import os
import threading
import time

import numpy as np

from motion import ArmModel
from motion.realtime import realtime_section
from sim.layout import HOME_Q
from sim.ur_controller.dashboard import DashboardServer
from sim.ur_controller.fastkin import TcpKinematics
from sim.ur_controller.interpreter import ControlScript, ScriptFault, is_rtde_control_script, register_offsets
from sim.ur_controller.loop_timing import LoopTiming
from sim.ur_controller.motions import Hold, Motion, MotionFault, Stop
from sim.ur_controller.net import require_loopback
from sim.ur_controller.rtde_server import RtdeServer
from sim.ur_controller.script_server import ScriptServer
from sim.ur_controller.snapshot import Snapshot, output_getter
from sim.ur_controller.states import (JOINT_MODE_FOR_ROBOT_MODE, ROBOT_STATUS_POWER_ON,
                                      ROBOT_STATUS_PROGRAM_RUNNING, RobotMode, RuntimeState, SafetyMode,
                                      safety_status_bits)

log = logging.getLogger(__name__)

CONTROLLER_VERSION = (5, 11, 1, 108318)     # PolyScope 5.11: e-Series, so clients pick 500 Hz
DT = 0.002                                  # the e-Series control period (= sim PHYSICS_DT)
PROTECTIVE_STOP_DECEL = 10.0                # rad/s^2, braking of a (category 2) protective stop
PROGRAM_STOP_DECEL = 4.0                    # rad/s^2, braking when a program ends or is stopped
EMERGENCY_STOP_DECEL = 20.0                 # rad/s^2, a category 1 stop: brake hard, then power off
FOLLOWING_ERROR_LIMIT = 0.1                 # rad: |q - q_ref| above this is a protective stop
LOOP_STALL_S = 0.05                         # one 2 ms cycle longer than this is logged (s)
PROGRAM_START_DELAY_S = 0.05                # a real controller compiles the script first
LIFETIME_CHECK_S = 0.25
MAX_CATCH_UP_S = 0.05                       # behind by more than this: resynchronise the clock
REALTIME_PRIORITY = 85   # SCHED_FIFO above the host's stream (80), as a controller with its own CPU
CATCH_UP_YIELD_S = 5e-5                     # a catching-up tick first sleeps this long (s): see run()
HISTORY_CYCLES = 1000
SERVO_QUEUE_MAX = 2000                      # servoJ setpoints buffered (4 s at 500 Hz)
GRAVITY = np.array([0.0, 0.0, 9.81])


def pace_action(delay_s: float) -> str:
    """What the 500 Hz loop does before its next tick, due in delay_s (s; negative: late):
    "sleep" until it; "catch up" (run it now, up to MAX_CATCH_UP_S behind); "resync" (restart
    the clock from now, the lost ticks dropped) when further behind. A real controller never runs
    late, and its clock keeps real time: the client times its servoJ setpoints on the host's clock
    offset by the freshest package's timestamp (`motion.ur_rtde_arm._Slots`), so a clock that
    slipped at each late tick (as this loop's did while servoJ streamed, before the client's slots
    moved to the host clock) ran the client's setpoints early by the accumulated slip: two in one
    servoJ span, the first never taken, a skip along the plan. The cost of catching up: a tick
    caught up replays the last setpoint when the host, starved with this process, sent none
    meanwhile, so the arm brakes and re-accelerates (the acceleration violations through rtde of
    bench/reports/throughput.md's round 3)."""
    if delay_s > 0:
        return "sleep"
    if delay_s < -MAX_CATCH_UP_S:
        return "resync"
    return "catch up"


class Controller:
    """A loopback UR e-Series controller backed by the MuJoCo arm (see the module docstring).

    Public attributes read by the servers: `robot_mode`, `safety_mode`, `runtime_state`,
    `program_running`; the registers `input_int`, `input_double`, `output_int`, `output_double`.
    """

    controller_version = CONTROLLER_VERSION
    dt = DT

    def __init__(self, host: str = "127.0.0.1", arm: str = "ur5e", q_initial: np.ndarray | None = None,
                 T_flange_tcp: np.ndarray | None = None, idle_timeout_s: float = 300.0,
                 parent_pid: int | None = None, protective_stop_hold_s: float = 5.0,
                 ports: tuple[int, int, int] = (30004, 29999, 30003), true_arm=None) -> None:
        from sim.world import WorldSpec, build_world

        self.host = require_loopback(host)
        # `true_arm` (ArmSpec): the robot's own factory-calibrated kinematics; the physics and the
        # reported TCP pose follow it, as a real controller reports with its calibration
        self.world = build_world(WorldSpec(arm=arm, resolution=(320, 180), true_arm=true_arm))
        self.spec = self.world.arm_spec
        self.model = ArmModel(self.spec, T_flange_tcp=T_flange_tcp)
        self._kin = TcpKinematics(self.model)
        self.qd_max = self.spec.qd_max.copy()
        q0 = np.array(HOME_Q if q_initial is None else q_initial, dtype=float)
        if q0.shape != (6,) or not self.spec.within_limits(q0):
            raise ValueError(f"initial joint vector {q0.tolist()} is not 6 values within the "
                             f"{arm} joint limits")
        self.world.set_arm_q(q0)
        self.idle_timeout_s = float(idle_timeout_s)
        self.parent_pid = parent_pid
        self._initial_ppid = os.getppid()
        self.protective_stop_hold_s = float(protective_stop_hold_s)

        self.lock = threading.RLock()
        # the installation's default TCP: every newly started program begins with it, whatever
        # an earlier program set (set_tcp lasts only as long as the program that called it)
        self.installation_tcp = self.model.tcp.copy()
        self.remote_control = True              # pendant: Remote (True) / Local (False) control
        self.freedrive = False
        self._power_off_when_stopped = False    # an e-stop powers the arm off once it is braked
        self.servo_gap_max = 0.0                # max |servoJ setpoint - actual q| at receipt (rad)
        self.servo_gap_count = 0
        self.robot_mode = int(RobotMode.RUNNING)
        self.safety_mode = int(SafetyMode.NORMAL)
        self.runtime_state = int(RuntimeState.STOPPED)
        self.fault_text = ""
        self._protective_stop_at = -math.inf
        self.script: ControlScript | None = None
        self._pending_program: tuple[float, int, int] | None = None
        self.input_int = [0] * 48
        self.input_double = [0.0] * 48
        self.output_int = [0] * 48
        self.output_double = [0.0] * 48
        self.input_bits = 0
        self.output_bits = 0
        self.digital_out_bits = 0
        self._input_owner: dict[str, int] = {}
        self.speed_fraction = 1.0
        self.speed_slider_mask = 0
        self.payload_kg = 0.0
        self.payload_cog = [0.0, 0.0, 0.0]
        self.target_waypoint = np.zeros(6)
        self._watchdog: tuple[float, str] | None = None
        self._servo_queue: collections.deque = collections.deque(maxlen=SERVO_QUEUE_MAX)
        self._last_kick: dict[str, float] = {}

        self.q_ref = q0.copy()
        self.qd_ref = np.zeros(6)
        self.qdd_ref = np.zeros(6)
        self.motion: Motion = Hold(q0)
        self._history: collections.deque = collections.deque([q0.copy()], maxlen=HISTORY_CYCLES)
        self.sim_time = 0.0
        self._prev_qd = np.zeros(6)
        self._prev_elbow = np.zeros(3)
        self.snapshot = Snapshot()
        self.timing = LoopTiming(DT)           # how punctually the 2 ms loop ran (loop_timing)
        self._shutdown = threading.Event()
        self.shutdown_reason = ""
        self._last_activity = time.monotonic()

        rtde_port, dashboard_port, script_port = ports
        self.rtde = RtdeServer(self, self.host, rtde_port)
        self.dashboard = DashboardServer(self, self.host, dashboard_port)
        self.script_server = ScriptServer(self, self.host, script_port)
        self._publish_state(0.0)

    # ------------------------------------------------------------------ read-only views
    @property
    def q_actual(self) -> np.ndarray:
        return self.world.arm_q()

    @property
    def program_running(self) -> bool:
        return self.runtime_state == RuntimeState.PLAYING

    # ------------------------------------------------------------------ server callbacks
    def touch(self) -> None:
        self._last_activity = time.monotonic()

    def output_getter(self, name: str):
        return output_getter(name)

    def claim_inputs(self, conn_id: int, names: list[str]) -> list[str]:
        """Own `names` for connection conn_id; returns those another connection already owns."""
        with self.lock:
            busy = [n for n in names if self._input_owner.get(n, conn_id) != conn_id]
            if not busy:
                for n in names:
                    self._input_owner[n] = conn_id
            return busy

    def release_inputs(self, conn_id: int) -> None:
        with self.lock:
            for n in [n for n, c in self._input_owner.items() if c == conn_id]:
                del self._input_owner[n]

    def write_inputs(self, values: dict) -> None:
        """Apply one input data package (name -> value) from an RTDE client."""
        now = time.monotonic()
        with self.lock:
            for name, v in values.items():
                self._last_kick[name] = now
                if name.startswith("input_int_register_"):
                    self.input_int[int(name[19:])] = int(v)
                elif name.startswith("input_double_register_"):
                    self.input_double[int(name[22:])] = float(v)
                elif name.startswith("input_bit_register_"):
                    bit = int(name[19:])
                    self.input_bits = (self.input_bits | (1 << bit)) if v else (self.input_bits & ~(1 << bit))
                elif name == "input_bit_registers0_to_31":
                    self.input_bits = (self.input_bits & ~0xFFFFFFFF) | int(v)
                elif name == "input_bit_registers32_to_63":
                    self.input_bits = (self.input_bits & ~(0xFFFFFFFF << 32)) | (int(v) << 32)
            if self.script is not None and self.runtime_state == RuntimeState.PLAYING:
                setpoint = self.script.servo_package(values)
                cmd = values.get(f"input_int_register_{self.script.io}")
                if setpoint is None and cmd is not None and cmd not in (0, 11):
                    # another command overwrote the register: on a real controller the servoJ
                    # setpoints not yet read are gone, so they must not be replayed later. 0 (no
                    # command: ur-rtde's clear and its watchdog kick) changes no motion, so the
                    # setpoints before it still play (ControlScript._play_queued_servo)
                    self._servo_queue.clear()
                if setpoint is not None:
                    self._servo_queue.append(setpoint)
                    gap = float(np.abs(setpoint[0] - self.world.arm_q()).max())
                    self.servo_gap_max = max(self.servo_gap_max, gap)
                    self.servo_gap_count += 1
            if values.get("speed_slider_mask", 0) & 1 and "speed_slider_fraction" in values:
                self.speed_fraction = float(np.clip(values["speed_slider_fraction"], 0.0, 1.0))
                self.speed_slider_mask = 1
            for prefix, shift in (("standard", 0), ("configurable", 8), ("tool", 16)):
                mask = int(values.get(f"{prefix}_digital_output_mask", 0)) << shift
                if mask:
                    val = int(values.get(f"{prefix}_digital_output", 0)) << shift
                    self.digital_out_bits = (self.digital_out_bits & ~mask) | (val & mask)

    def program_received(self, name: str, text: str) -> None:
        with self.lock:
            if not self.remote_control:
                log.warning("program %r ignored: the robot is in Local control (a program sent to "
                            "the script port runs only in Remote control)", name)
                return
            if not is_rtde_control_script(name, text):
                log.warning("received URScript program %r: only ur_rtde's rtde_control script is "
                            "served by the simulated controller; ignored", name)
                return
            if self.robot_mode != RobotMode.RUNNING:
                log.warning("program %r refused: robot mode is %s (power on and release the brakes)",
                            name, RobotMode(self.robot_mode).name)
                return
            if self.safety_mode != SafetyMode.NORMAL:
                log.warning("program %r refused: safety mode is %s (unlock the protective stop first)",
                            name, SafetyMode(self.safety_mode).name)
                return
            if self.script is not None:
                self._end_program("replaced by a newly uploaded program")
            fo, io = register_offsets(text)
            self._pending_program = (time.monotonic() + PROGRAM_START_DELAY_S, fo, io)
            log.info("program %r received (register offsets float %d, int %d)", name, fo, io)

    def primary_command(self, line: str) -> None:
        log.warning("primary URScript command not interpreted by the simulated controller: %r", line)

    # ------------------------------------------------------------------ dashboard actions
    def stop_program(self, reason: str) -> bool:
        with self.lock:
            self._pending_program = None
            if self.script is not None:
                self._end_program(reason)
            return True

    def pause_program(self) -> bool:
        """Pause the running program (pendant or dashboard `pause`): PAUSING while the arm brakes
        along its path, then PAUSED. servoJ and every other command is refused meanwhile."""
        with self.lock:
            if self.runtime_state != RuntimeState.PLAYING:
                return False
            self.runtime_state = int(RuntimeState.PAUSING)
            self._servo_queue.clear()
            self._brake(PROGRAM_STOP_DECEL)
            return True

    def play_program(self) -> bool:
        with self.lock:
            if (self.runtime_state not in (RuntimeState.PAUSED, RuntimeState.PAUSING) or self.script is None
                    or self.safety_mode != SafetyMode.NORMAL or self.robot_mode != RobotMode.RUNNING):
                return False
            self.runtime_state = int(RuntimeState.PLAYING)
            return True

    def emergency_stop(self, reason: str) -> None:
        """The emergency-stop button is pressed (sim injection): a category 1 stop. The arm brakes
        hard, the program ends and the arm powers off (robot mode POWER_OFF); after the button is
        released (`release_emergency_stop`) it needs `power on` (-> IDLE) and `brake release`
        (-> RUNNING), and a new program."""
        with self.lock:
            log.warning("EMERGENCY STOP: %s", reason)
            self.safety_mode = int(SafetyMode.ROBOT_EMERGENCY_STOP)
            self.fault_text = reason
            self._pending_program = None
            if self.script is not None:
                self._end_program(f"emergency stop: {reason}", brake=False)
            self.freedrive = False
            if self.robot_mode == RobotMode.RUNNING:
                self._brake(EMERGENCY_STOP_DECEL)   # braked under power, then the power goes
                self._power_off_when_stopped = True
            self.robot_mode = int(RobotMode.POWER_OFF)

    def release_emergency_stop(self) -> bool:
        with self.lock:
            if self.safety_mode not in (SafetyMode.ROBOT_EMERGENCY_STOP, SafetyMode.SYSTEM_EMERGENCY_STOP):
                return False
            self.safety_mode = int(SafetyMode.NORMAL)
            self.fault_text = ""
            return True

    def safeguard_stop(self, reason: str) -> None:
        """A safeguard input (light curtain, door, enabling device) opened: a category 2 stop that
        pauses the program, as a protective stop does, but it is cleared by resetting the safeguard
        (`reset_safeguard`), never by `unlock protective stop`."""
        with self.lock:
            if self.safety_mode == SafetyMode.SAFEGUARD_STOP:
                return
            log.warning("SAFEGUARD STOP: %s", reason)
            self.safety_mode = int(SafetyMode.SAFEGUARD_STOP)
            self.fault_text = reason
            self._pending_program = None
            if self.script is not None and self.runtime_state in (RuntimeState.PLAYING, RuntimeState.PAUSING):
                self.runtime_state = int(RuntimeState.PAUSED)
                self._servo_queue.clear()
            self._brake(PROTECTIVE_STOP_DECEL)

    def reset_safeguard(self) -> bool:
        with self.lock:
            if self.safety_mode != SafetyMode.SAFEGUARD_STOP:
                return False
            self.safety_mode = int(SafetyMode.NORMAL)
            self.fault_text = ""
            self._hold_here()
            return True

    def set_remote_control(self, remote: bool) -> None:
        """Pendant Local/Remote switch. Leaving Remote stops a program started from outside."""
        with self.lock:
            self.remote_control = bool(remote)
            if not remote:
                self._pending_program = None
                if self.script is not None:
                    self._end_program("switched to Local control")

    def power_on(self) -> bool:
        with self.lock:
            if self.safety_mode in (SafetyMode.ROBOT_EMERGENCY_STOP, SafetyMode.SYSTEM_EMERGENCY_STOP):
                return False                    # the button is still pressed
            if self._power_off_when_stopped:
                return False                    # still braking after the e-stop
            if self.robot_mode in (RobotMode.POWER_OFF, RobotMode.POWER_ON):
                self.robot_mode = int(RobotMode.IDLE)
            return True

    def power_off(self) -> None:
        with self.lock:
            self.stop_program("power off")
            self.robot_mode = int(RobotMode.POWER_OFF)
            self._hold_here()

    def brake_release(self) -> bool:
        with self.lock:
            if self.robot_mode == RobotMode.IDLE and self.safety_mode == SafetyMode.NORMAL:
                self.robot_mode = int(RobotMode.RUNNING)
                self._hold_here()
            return self.robot_mode == RobotMode.RUNNING

    def restart_safety(self) -> None:
        with self.lock:
            self.safety_mode = int(SafetyMode.NORMAL)
            self.stop_program("restart safety")
            self.robot_mode = int(RobotMode.POWER_OFF)

    def unlock_protective_stop(self) -> tuple[bool, str]:
        with self.lock:
            if self.safety_mode != SafetyMode.PROTECTIVE_STOP and self.safety_mode != SafetyMode.NORMAL:
                return False, (f"Cannot unlock protective stop: the safety mode is "
                               f"{SafetyMode(self.safety_mode).name}, not a protective stop")
            if self.safety_mode == SafetyMode.PROTECTIVE_STOP:
                if time.monotonic() - self._protective_stop_at < self.protective_stop_hold_s:
                    return False, (f"Cannot unlock protective stop until {self.protective_stop_hold_s:g}s after "
                                   "occurrence. Always inspect cause of protective stop before unlocking")
                self.safety_mode = int(SafetyMode.NORMAL)
                self.fault_text = ""
                self._hold_here()
                log.info("protective stop unlocked")
            return True, "Protective stop releasing"

    def request_shutdown(self, reason: str) -> None:
        if not self._shutdown.is_set():
            self.shutdown_reason = reason
            log.info("controller shutting down: %s", reason)
        self._shutdown.set()

    # ------------------------------------------------------------------ interpreter API
    def check_joint_target(self, q: np.ndarray, what: str, protective: bool = False) -> None:
        """Refuse (ScriptFault) or protective-stop (MotionFault) a joint target outside the limits."""
        if not np.all(np.isfinite(q)):
            raise ScriptFault(f"{what}: joint target {q.tolist()} is not finite")
        if not self.spec.within_limits(q):
            bad = int(np.argmax(np.maximum(self.spec.q_min - q, q - self.spec.q_max)))
            msg = (f"{what}: joint {bad + 1} target {q[bad]:.4f} rad is outside "
                   f"[{self.spec.q_min[bad]:.4f}, {self.spec.q_max[bad]:.4f}]")
            if protective:
                raise MotionFault(msg, protective=True)
            raise ScriptFault(msg)

    def start_move(self, motion_or_factory) -> Motion:
        """Replace the current motion: a moving arm first brakes to rest (as killing a URScript
        move thread does); a factory `f(q_ref)` is built from where the arm then stands."""
        from sim.ur_controller.motions import Chain

        if isinstance(motion_or_factory, Motion):
            motion = motion_or_factory
        elif np.any(np.abs(self.qd_ref) > 1e-9):
            motion = Chain(Stop(self.q_ref, self.qd_ref, PROGRAM_STOP_DECEL), motion_or_factory)
        else:
            motion = motion_or_factory(self.q_ref.copy())
        self.motion = motion
        return motion

    def set_streaming(self, motion: Motion, update) -> None:
        """Make `motion` (Servo/Speed) current and apply `update(motion)`; a limit violation in the
        new setpoint is a protective stop."""
        try:
            update(motion)
        except MotionFault as err:
            self.protective_stop(str(err))
            return
        self.motion = motion

    def take_servo_setpoints(self) -> list[tuple]:
        """The servoJ setpoints received since the last call, oldest first."""
        out = list(self._servo_queue)
        self._servo_queue.clear()
        return out

    def set_tcp(self, T_flange_tcp: np.ndarray) -> None:
        self.model.tcp = T_flange_tcp
        self._kin.set_tcp(T_flange_tcp)

    def set_freedrive(self, enabled: bool) -> None:
        """freedrive_mode() / end_freedrive_mode(): the arm brakes to rest and then stays where a
        hand would leave it (nobody pushes the simulated arm, so it holds)."""
        self.freedrive = bool(enabled)
        self.start_move(lambda q: Hold(q))

    def set_watchdog(self, min_frequency_hz: float, int_offset: int) -> None:
        reg = f"input_int_register_{int_offset}"
        self._watchdog = (min_frequency_hz, reg) if min_frequency_hz > 0 else None
        self._last_kick[reg] = time.monotonic()

    def q_history(self, steps: int) -> np.ndarray:
        steps = int(np.clip(steps, 0, len(self._history) - 1))
        return self._history[-1 - steps]

    def joint_torques(self) -> np.ndarray:
        d, dofs = self.world.data, self.world.arm_dof_adr
        return d.qfrc_actuator[dofs] + d.qfrc_applied[dofs]

    def is_steady(self) -> bool:
        return bool(np.all(np.abs(self.world.arm_qd()) < 1e-3) and self.motion.done)

    def protective_stop(self, reason: str) -> None:
        """Enter a protective stop: brake, pause the program, report it in the safety words.

        As on a PolyScope 5 controller the running program is paused, not ended (runtime state
        PAUSED, the "program running" status bit cleared): after `unlock protective stop` it can
        be resumed with the dashboard `play`, or stopped (`stop`) and replaced by a new upload.
        Streamed setpoints that arrive while it is paused are dropped."""
        with self.lock:
            if self.safety_mode != SafetyMode.NORMAL:
                return                           # already stopped (protective, safeguard, e-stop)
            log.warning("PROTECTIVE STOP: %s", reason)
            self.safety_mode = int(SafetyMode.PROTECTIVE_STOP)
            self.fault_text = reason
            self._protective_stop_at = time.monotonic()
            self._pending_program = None
            if self.script is not None and self.runtime_state in (RuntimeState.PLAYING, RuntimeState.PAUSING):
                log.info("control program paused: protective stop: %s", reason)
                self.runtime_state = int(RuntimeState.PAUSED)
                self._servo_queue.clear()
            self._brake(PROTECTIVE_STOP_DECEL)

    # ------------------------------------------------------------------ internals
    def _end_program(self, reason: str, brake: bool = True) -> None:
        log.info("control program ended: %s", reason)
        self.script = None
        self.freedrive = False
        self.runtime_state = int(RuntimeState.STOPPED)
        self._watchdog = None
        self._servo_queue.clear()
        if brake:
            self._brake(PROGRAM_STOP_DECEL)

    def _brake(self, decel: float) -> None:
        self.motion = Stop(self.q_ref, self.qd_ref, decel)

    def _hold_here(self) -> None:
        q = self.world.arm_q()
        self.q_ref, self.qd_ref, self.qdd_ref = q.copy(), np.zeros(6), np.zeros(6)
        self.motion = Hold(q)

    def _tick(self) -> None:
        """One 2 ms control cycle (called with the lock held)."""
        now = time.monotonic()
        if self._pending_program is not None and now >= self._pending_program[0]:
            _, fo, io = self._pending_program
            self._pending_program = None
            self._servo_queue.clear()
            self.script = ControlScript(self, fo, io)
            self.runtime_state = int(RuntimeState.PLAYING)
            self.set_tcp(self.installation_tcp)   # a new program starts with the installation's TCP
            self.freedrive = False
            log.info("control program started (runtime state PLAYING)")
        if (self.script is not None and self._watchdog is not None
                and self.runtime_state == RuntimeState.PLAYING):
            freq, reg = self._watchdog
            if now - self._last_kick.get(reg, now) > 1.0 / freq:
                self.fault_text = f"RTDE watchdog: {reg} not updated at {freq:g} Hz; program stopped"
                log.warning("%s", self.fault_text)
                self._end_program(self.fault_text)
        if self.script is not None and self.runtime_state == RuntimeState.PLAYING:
            try:
                self.script.tick()
                if self.script is not None and not self.script.running:
                    self._end_program("the program ended (stop script)")
            except ScriptFault as err:
                self.fault_text = str(err)
                log.warning("control program fault: %s", err)
                self._end_program(str(err))
            except MotionFault as err:
                self.protective_stop(str(err))

        if self.runtime_state == RuntimeState.PAUSING and self.motion.done:
            self.runtime_state = int(RuntimeState.PAUSED)
        braking = self._power_off_when_stopped     # an e-stop's braking, already reported powered off
        if braking and self.motion.done:
            self._power_off_when_stopped = braking = False
            self._hold_here()
        powered = self.robot_mode == RobotMode.RUNNING or braking
        if powered:
            dt_motion = DT * self.speed_fraction
            try:
                q_new = np.asarray(self.motion.step(dt_motion, self.q_ref, self.qd_ref), dtype=float)
                self._check_reference(q_new)
            except MotionFault as err:
                self.protective_stop(str(err))
                q_new = np.asarray(self.motion.step(dt_motion, self.q_ref, self.qd_ref), dtype=float)
            qd_new = (q_new - self.q_ref) / DT
            self.qdd_ref = (qd_new - self.qd_ref) / DT
            self.q_ref, self.qd_ref = q_new, qd_new
        else:                                   # brakes engaged: the arm holds where it is
            self.qd_ref, self.qdd_ref = np.zeros(6), np.zeros(6)
        self.world.command_arm(self.q_ref, self.qd_ref, self.qdd_ref)
        self.world.step(1)
        self.sim_time += DT
        q = self.world.arm_q()
        self._history.append(q)
        deviation = np.abs(q - self.q_ref)
        if powered and np.any(deviation > FOLLOWING_ERROR_LIMIT) and self.safety_mode == SafetyMode.NORMAL:
            j = int(np.argmax(deviation))
            self.protective_stop(f"joint {j + 1} deviates {deviation[j]:.3f} rad from its reference "
                                 "(collision or overload)")
        self._publish_state(time.monotonic() - now)

    def _check_reference(self, q_new: np.ndarray) -> None:
        if self.safety_mode != SafetyMode.NORMAL:
            return                               # braking already
        if not self.spec.within_limits(q_new):
            bad = int(np.argmax(np.maximum(self.spec.q_min - q_new, q_new - self.spec.q_max)))
            raise MotionFault(f"joint {bad + 1} position limit reached ({q_new[bad]:.4f} rad)", True)
        qd = np.abs(q_new - self.q_ref) / DT
        if np.any(qd > self.qd_max * 1.02):
            j = int(np.argmax(qd / self.qd_max))
            raise MotionFault(f"joint {j + 1} speed limit: {qd[j]:.3f} rad/s > {self.qd_max[j]:.3f}", True)

    def _publish_state(self, exec_s: float) -> None:
        q = self.world.arm_q()
        qd = self.world.arm_qd()
        target_pose, target_speed, _, _ = self._kin.state(self.q_ref, self.qd_ref)
        tcp_pose, tcp_speed, R_tcp, elbow = self._kin.state(q, qd)
        torque = self.joint_torques()
        mode = RobotMode(self.robot_mode)
        status = ROBOT_STATUS_POWER_ON if mode in (RobotMode.POWER_ON, RobotMode.IDLE, RobotMode.RUNNING,
                                                   RobotMode.BACKDRIVE) else 0
        if self.runtime_state == RuntimeState.PLAYING:
            status |= ROBOT_STATUS_PROGRAM_RUNNING
        qdd = (qd - self._prev_qd) / DT
        self._prev_qd = qd
        self.snapshot = Snapshot(
            timestamp=self.sim_time, q=tuple(q.tolist()), qd=tuple(qd.tolist()), qdd=tuple(qdd.tolist()),
            target_q=tuple(self.q_ref.tolist()), target_qd=tuple(self.qd_ref.tolist()),
            target_qdd=tuple(self.qdd_ref.tolist()), torque=tuple(torque.tolist()),
            target_torque=tuple(torque.tolist()),
            tcp_pose=tcp_pose, tcp_speed=tcp_speed, target_tcp_pose=target_pose, target_tcp_speed=target_speed,
            tool_accelerometer=tuple((R_tcp.T @ GRAVITY).tolist()),
            elbow_position=tuple(elbow.tolist()), elbow_velocity=tuple(((elbow - self._prev_elbow) / DT).tolist()),
            robot_mode=self.robot_mode, joint_mode=(JOINT_MODE_FOR_ROBOT_MODE.get(mode, 236),) * 6,
            safety_mode=self.safety_mode, safety_status_bits=safety_status_bits(SafetyMode(self.safety_mode)),
            runtime_state=self.runtime_state, robot_status_bits=status,
            # RTDE: speed_scaling is the trajectory limiter's own scaling (1: nothing limits the
            # arm here), target_speed_fraction the slider; clients multiply them (ur-rtde's
            # getSpeedScalingCombined), so the slider must not be in both
            speed_scaling=1.0, target_speed_fraction=self.speed_fraction,
            speed_slider_mask=self.speed_slider_mask, execution_time_ms=exec_s * 1e3,
            deviation_ratio=tuple((np.abs(q - self.q_ref) / FOLLOWING_ERROR_LIMIT).tolist()),
            payload_kg=self.payload_kg, payload_cog=tuple(self.payload_cog),
            digital_out_bits=self.digital_out_bits, out_int=list(self.output_int),
            out_double=list(self.output_double), in_int=list(self.input_int),
            in_double=list(self.input_double), out_bits=self.output_bits, in_bits=self.input_bits)
        self._prev_elbow = elbow

    # ------------------------------------------------------------------ lifetime
    def _parent_alive(self) -> bool:
        if os.getppid() != self._initial_ppid:
            return False
        if self.parent_pid is None:
            return True
        try:
            os.kill(self.parent_pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        try:
            with open(f"/proc/{self.parent_pid}/stat") as f:
                return f.read().rsplit(")", 1)[1].split()[0] != "Z"
        except (OSError, IndexError):
            return True

    def _check_lifetime(self, now: float) -> None:
        if not self._parent_alive():
            self.request_shutdown("parent process went away")
        busy = (self.rtde.connection_count() + self.dashboard.connection_count()
                + self.script_server.connection_count()) > 0
        if busy:
            self._last_activity = now
        elif self.idle_timeout_s > 0 and now - self._last_activity > self.idle_timeout_s:
            self.request_shutdown(f"idle for {self.idle_timeout_s:g} s with no client")

    def start_servers(self) -> None:
        servers = [self.rtde, self.dashboard, self.script_server]
        started = []
        try:
            for s in servers:
                s.start()
                started.append(s)
        except OSError:
            for s in started:
                s.stop()
            raise

    def stop_servers(self) -> None:
        for s in (self.rtde, self.dashboard, self.script_server):
            s.stop()

    def run(self, on_ready=None) -> str:
        """Serve until shutdown; returns the reason. `on_ready()` is called once listening. The
        process's threads run under SCHED_FIFO where allowed: a real controller has its own CPU,
        and this one shares the host's with the cell (and a browser). The calling thread gets its
        own policy back when it returns (`caliper-cell sim-controller` may run in-process)."""
        with realtime_section(REALTIME_PRIORITY, "the loopback controller"):
            return self._serve(on_ready)

    def _serve(self, on_ready) -> str:
        self.start_servers()
        if on_ready is not None:
            on_ready()
        t_next = time.monotonic()
        next_check = t_next
        try:
            while not self._shutdown.is_set():
                started = time.monotonic()
                self.timing.record(started - t_next)
                with self.lock:
                    self._tick()
                snap = self.snapshot
                now = time.monotonic()
                self.rtde.publish(snap, now)
                took = time.monotonic() - started
                if took > LOOP_STALL_S:
                    log.warning("control loop stalled %.3f s (tick %.3f s, publishing %.3f s): a client "
                                "not reading its RTDE stream blocks the send", took, now - started,
                                took - (now - started))
                if now >= next_check:
                    next_check = now + LIFETIME_CHECK_S
                    self._check_lifetime(now)
                t_next += DT
                delay = t_next - time.monotonic()
                action = pace_action(delay)
                if action == "sleep":
                    time.sleep(delay)
                elif action == "resync":
                    self.timing.resyncs += 1
                    t_next = time.monotonic()
                else:
                    # catching up after a stall of this process: let the RTDE threads queue the
                    # setpoints that arrived meanwhile before the next tick runs (without the
                    # sleep this thread keeps the GIL for the switch interval, 5 ms, and the
                    # servo runs out of setpoints a real controller would have had)
                    time.sleep(CATCH_UP_YIELD_S)
        finally:
            self._announce_program_end()
            self.stop_servers()
            self.world.close()
            log.info("control loop timing: %s", self.timing.describe())
        return self.shutdown_reason

    def _announce_program_end(self, cycles: int = 10) -> None:
        """On an orderly shutdown, publish a few cycles with the program stopped, so a client
        blocked in a synchronous command returns (False) instead of waiting for its timeout."""
        with self.lock:
            if self.script is not None:
                self._end_program(f"controller shutting down: {self.shutdown_reason}")
        for _ in range(cycles):
            with self.lock:
                self._tick()
            self.rtde.publish(self.snapshot, time.monotonic())
            time.sleep(DT)
