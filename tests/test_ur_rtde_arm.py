"""UrRtdeArm without a controller: validation, timeouts, lazy import, connection failure, and the
stream logic against a recording stand-in of ur-rtde. The speed slider, refused plans, the
emergency stop and the stop deceleration run through the loopback controller and the real client
(tests/test_ur_controller_driver.py); the stand-in stays for what that controller cannot do (a hung
call, a stalled arm)."""
import gc
import logging
import os
import resource
import socket
import subprocess
import sys
import threading
import time
from datetime import timedelta

import numpy as np
import pytest

from motion import ArmModel
from motion.arm import Arm, ArmDisconnected, ArmFault, ArmState, ExecutionTimeout, ProtectiveStop
from motion.checks import PlanChecker
from motion.trajectory import PoseGoal, TrajectoryPlanner
from motion.transforms import make_T, pose_vector_from_T, rot_x
from motion import ur_rtde_arm
from motion.ur_rtde_arm import (MAX_SETPOINT_GAP_RAD, SERVO_PERIODS, WATCHDOG_HZ, MotionIncomplete,
                                ProgramStopped, StreamDiverged, UrRtdeArm, UrRtdeBackend, _Slots, _Worker, probe_rtde)
from motion.realtime import STREAM_GIL_SWITCH_S, STREAM_PRIORITY, no_garbage_collection
from motion.transforms import T_from_pose_vector

MODEL = ArmModel.from_name("ur5e", T_flange_tcp=make_T(p=[0.0, 0.0, 0.05]))
PLANNER = TrajectoryPlanner(MODEL)
Q_HOME = np.array([0.0, -1.571, 1.571, -1.571, -1.571, 0.0])


class FakeUR:
    """A perfectly tracking stand-in for one controller: records every call."""

    def __init__(self):
        self.q = Q_HOME.copy()
        self.calls = []
        self.servoj = []
        self.connected = True
        self.protective_after = None   # servoJ count after which a protective stop appears
        self.protective = False
        self.estop = False
        self.safety_mode = 1
        self.scaling = 1.0
        self.servoj_hang_s = 0.0
        self.program = 2           # RTDE runtime_state: 2 playing, 4 paused, 1 stopped
        self.command_cleared = False
        self.robot_mode = 7
        self.tcp = [0.0] * 6       # the active TCP; a new program starts with the installation's (0)
        self.ticks = 0             # initPeriod calls (the controller's clock, in periods)
        self.stall_at = None       # at this tick the host stalls ...
        self.stall_ticks = 0       # ... for this many periods of the controller's clock
        self.servo_times = []      # each accepted servoJ's time argument (s) ...
        self.servo_ticks = []      # ... and the tick it came in
        self.pause_after = None    # servoJ count after which the pendant pauses the program ...
        self.pause_ticks = 0       # ... for this many periods, then plays it again
        self.resume_at = None
        self.stop_after = None     # servoJ count after which the program is stopped
        self.bias_after = None     # servoJ count after which the arm stays `bias` short of each setpoint
        self.bias = np.zeros(6)
        self.gaps = []             # |accepted setpoint - q| when it was accepted
        self.threads = set()       # threads servoJ was called on
        self.policies = set()      # their scheduling policies (os.SCHED_*)
        self.built_at = []         # (interface, policy, priority) of the thread that constructed it
        self.switch_intervals = set()   # Python's GIL switch interval (s) at each servoJ
        self.collector = set()          # whether Python's garbage collector was on, at each servoJ
        self.watchdog = []         # setWatchdog frequencies, in order
        self.kicks = 0
        self.refused = 0
        self.pause_lag = 3         # periods the receive interface still reports playing after a pause
        self.pause_offset = np.zeros(6)   # where the arm is moved (rad) when the pause begins
        self.pause_visible_at = 0


class FakeReceive:
    def __init__(self, ur):
        self.ur = ur

    def isConnected(self): return self.ur.connected
    def reconnect(self): self.ur.connected = True; return True
    def disconnect(self): self.ur.calls.append("receive.disconnect")
    def getActualQ(self): return list(self.ur.q)
    def getTimestamp(self): return self.ur.ticks * 0.002   # the controller's clock: one package a period
    def getActualQd(self): return [0.0] * 6
    def getActualTCPPose(self):
        return list(pose_vector_from_T(MODEL.fk(self.ur.q) @ T_from_pose_vector(np.array(self.ur.tcp))))
    def getRobotMode(self): return self.ur.robot_mode
    def getSpeedScalingCombined(self): return self.ur.scaling
    def getSafetyMode(self): return 3 if self.ur.protective else (7 if self.ur.estop else self.ur.safety_mode)
    def isProtectiveStopped(self): return self.ur.protective
    def isEmergencyStopped(self): return self.ur.estop
    def getRuntimeState(self):
        if self.ur.program == 4 and self.ur.ticks < self.ur.pause_visible_at:
            return 2                       # the receive buffer still shows playing
        return 4 if self.ur.protective and self.ur.program == 2 else self.ur.program


class FakeControl:
    def __init__(self, ur):
        self.ur = ur

    def isConnected(self): return self.ur.connected
    def reconnect(self): return True
    def disconnect(self): self.ur.calls.append("control.disconnect")
    def setTcp(self, pose):
        self.ur.calls.append(("setTcp", list(pose)))
        self.ur.tcp = list(pose)
        return True
    def getTCPOffset(self): return list(self.ur.tcp)
    def setWatchdog(self, min_frequency=10.0): self.ur.watchdog.append(min_frequency); return self.ur.program == 2
    def kickWatchdog(self): self.ur.kicks += 1; return self.ur.program == 2
    def freedriveMode(self): self.ur.calls.append("freedriveMode"); return self.ur.program == 2
    def endFreedriveMode(self): self.ur.calls.append("endFreedriveMode"); return self.ur.program == 2

    def initPeriod(self):
        ur = self.ur
        ur.ticks += 1
        if ur.stall_at is not None and ur.ticks == ur.stall_at:
            ur.ticks += ur.stall_ticks                   # the host was away: the controller's clock ran on
        if ur.resume_at is not None and ur.ticks >= ur.resume_at:
            ur.program, ur.resume_at = 2, None          # the pendant's play
        return timedelta(seconds=time.perf_counter())   # ur-rtde: its steady clock, as a timedelta

    def waitPeriod(self, t0): pass

    def servoJ(self, q, speed, acc, t, lookahead, gain):
        ur = self.ur
        if ur.servoj_hang_s:
            time.sleep(ur.servoj_hang_s)
        if ur.program != 2 or ur.protective:
            ur.refused += 1                              # ur-rtde: False, no exception
            return False
        ur.threads.add(threading.get_ident())
        ur.policies.add(os.sched_getscheduler(0))
        ur.switch_intervals.add(sys.getswitchinterval())
        ur.collector.add(gc.isenabled())
        ur.servo_times.append(t)
        ur.servo_ticks.append(ur.ticks)
        ur.gaps.append(float(np.abs(np.array(q) - ur.q).max()))
        ur.servoj.append(np.array(q))
        biased = ur.bias_after is not None and len(ur.servoj) >= ur.bias_after
        ur.q = np.array(q) - (ur.bias if biased else 0.0)
        if ur.protective_after is not None and len(ur.servoj) >= ur.protective_after:
            ur.protective = True
        if ur.pause_after is not None and len(ur.servoj) == ur.pause_after:
            ur.program, ur.resume_at = 4, ur.ticks + ur.pause_ticks   # paused: the arm holds here
            ur.q = ur.q + ur.pause_offset                    # ... or is moved while paused
            ur.pause_visible_at = ur.ticks + ur.pause_lag
        if ur.stop_after is not None and len(ur.servoj) == ur.stop_after:
            ur.program = 1
        return True

    def servoStop(self, a=10.0):
        self.ur.calls.append("servoStop")
        self.ur.command_cleared = self.ur.program != 2   # ur-rtde clears when it refuses
        return self.ur.program == 2

    def stopScript(self): self.ur.calls.append("stopScript")

    def reuploadScript(self):
        assert self.ur.command_cleared, "re-uploaded with a stale command in the register"
        self.ur.calls.append("reuploadScript")
        self.ur.program = 2
        self.ur.tcp = [0.0] * 6          # a new program runs with the installation's TCP
        return True

    def isProgramRunning(self): return self.ur.program == 2 and not self.ur.protective
    def stopJ(self, a=2.0, asynchronous=False): self.ur.calls.append("stopJ")

    def moveJ(self, q, speed=1.05, acceleration=1.4, asynchronous=False):
        self.ur.calls.append(("moveJ", speed, acceleration, asynchronous))
        self.ur.q = np.array(q)
        return True


class FakeDashboard:
    def __init__(self, ur): self.ur = ur
    def connect(self): pass
    def disconnect(self): pass
    def closeSafetyPopup(self): pass
    def unlockProtectiveStop(self):
        if self.ur.protective:
            self.ur.program = 4            # the stop paused the program
        self.ur.protective = False
        self.ur.calls.append("unlock")

    def stop(self): self.ur.program = 1; self.ur.calls.append("dashboard.stop")


class FakeBackend(UrRtdeBackend):
    def __init__(self, ur):
        object.__setattr__(self, "ur", ur)

    def probe(self, host, timeout_s): pass
    def receive(self, host, frequency):
        self.ur.built_at.append(("receive", os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
        return FakeReceive(self.ur)

    def control(self, host, frequency, flags):
        self.ur.built_at.append(("control", os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
        return FakeControl(self.ur)

    def dashboard(self, host): return FakeDashboard(self.ur)
    def host_clock(self): return self.ur.ticks * 0.002   # host and controller clocks in step (waitPeriod does not sleep)


@pytest.fixture
def fake():
    """The driver streaming one setpoint a period (servo_periods=1: the tests below count periods
    and setpoints one to one); the default span is tested on `fake_spans`."""
    ur = FakeUR()
    arm = UrRtdeArm("192.0.2.10", MODEL, checker=PlanChecker(MODEL), backend=FakeBackend(ur),
                    call_timeout_s=0.5, retry_delay_s=0.01, servo_periods=1, realtime_priority=0)
    arm.connect()
    yield arm, ur
    arm.close()


def plan_to(p, q0=Q_HOME):
    return PLANNER.plan(q0, [PoseGoal(make_T(rot_x(np.pi), p), "goal")])


def test_is_an_arm_and_sets_the_tcp_on_connect(fake):
    arm, ur = fake
    assert isinstance(arm, Arm)
    assert ("setTcp", list(pose_vector_from_T(MODEL.tcp))) in ur.calls
    np.testing.assert_allclose(arm.tcp_pose(), MODEL.fk_tcp(Q_HOME), atol=1e-12)
    np.testing.assert_allclose(arm.flange_pose(), MODEL.fk(Q_HOME), atol=1e-12)
    assert arm.status().state is ArmState.OK


def test_execute_streams_every_setpoint_then_servo_stops(fake):
    arm, ur = fake
    plan = plan_to([0.4, 0.1, 0.3])
    report = arm.execute(plan)
    streamed = np.array(ur.servoj)
    # At full speed scaling the stream is the plan's samples after the start, one per period.
    assert report.samples == len(streamed) == len(plan) - 1
    np.testing.assert_allclose(streamed, plan.q[1:], atol=1e-9)
    assert np.all(np.abs(np.diff(streamed, axis=0)) <= MODEL.spec.qd_max * arm.control_period_s * (1 + 1e-6))
    assert ur.calls.count("servoStop") == 1
    assert report.final_error_rad < 1e-9


@pytest.fixture
def fake_spans():
    """The driver with its default servoJ span (SERVO_PERIODS control periods a setpoint)."""
    ur = FakeUR()
    arm = UrRtdeArm("192.0.2.10", MODEL, checker=PlanChecker(MODEL), backend=FakeBackend(ur),
                    call_timeout_s=0.5, retry_delay_s=0.01, realtime_priority=0)
    arm.connect()
    yield arm, ur
    arm.close()


def _check_span_stream(arm, ur, plan):
    """The stream's setpoints are the plan's samples one span apart in plan time, in order, each
    with the span as its servoJ time and within the speed limit over it; the last is the goal."""
    n = SERVO_PERIODS
    streamed = np.array(ur.servoj)
    np.testing.assert_allclose(ur.servo_times, n * arm.control_period_s, rtol=1e-12)
    k = np.minimum(np.arange(1, len(streamed) + 1) * n, len(plan) - 1)
    np.testing.assert_allclose(streamed, plan.q[k], atol=1e-9)
    assert np.all(np.abs(np.diff(streamed, axis=0)) <= MODEL.spec.qd_max * n * arm.control_period_s * (1 + 1e-6))
    np.testing.assert_allclose(streamed[-1], plan.q[-1], atol=1e-12)


def test_setpoints_span_servo_periods_on_the_controller_clock(fake_spans):
    """A setpoint a span (SERVO_PERIODS periods): the controller interpolates each over its time,
    so the host may miss its 2 ms by up to half a span without the target standing still."""
    arm, ur = fake_spans
    plan = plan_to([0.4, 0.1, 0.3])
    report = arm.execute(plan)
    _check_span_stream(arm, ur, plan)
    # the controller takes setpoint m one period after the first came, plus m spans; each later
    # one comes half-way between the takes of the one before and its own
    sent = np.array(ur.servo_ticks)
    takes = sent[0] + 1 + SERVO_PERIODS * np.arange(len(sent))
    assert np.all((sent[1:] > takes[:-1]) & (sent[1:] < takes[1:]))
    assert report.samples == len(ur.servoj) == -(-(len(plan) - 1) // SERVO_PERIODS)
    assert report.final_error_rad < 1e-9


def test_a_late_period_waits_on_the_plan_without_skipping_or_bursting(fake_spans):
    """The host away for 30 ms mid-plan (the controller's clock ran on 15 periods): the next
    setpoint is the plan's next sample a span on (the plan waits: nothing skipped, no jump), it is
    not followed by a burst making up the missed ones, and the stream still ends on the goal."""
    arm, ur = fake_spans
    ur.stall_at, ur.stall_ticks = 200, 15
    plan = plan_to([0.4, 0.1, 0.3])
    arm.execute(plan)
    _check_span_stream(arm, ur, plan)
    gap = np.diff(ur.servo_ticks)
    assert gap.max() >= 15                               # the stall is in the stream once ...
    assert np.sum(gap > SERVO_PERIODS + 1) == 1
    assert gap[1:].min() >= SERVO_PERIODS - 1            # ... and no burst after it


def test_a_stale_controller_time_after_a_stall_never_sends_two_setpoints_in_one_span():
    """After a host stall the controller time the host reads can be stale: on it the late setpoint
    would look on time, and the next reading (fresh) would make the next one due at once, two
    within one span (the controller keeps only the newest: a skip along the plan, twice the speed
    for a span). The slots read the controller's time off the host's clock instead, so the late
    setpoint is seen late and the next waits a span."""
    span, dt = 0.012, 0.002
    slots = _Slots(span, dt)
    assert slots.due(1.000, 5.000)                 # controller 1.000 s at host 5.000 s: offset 4 s
    slots.sent()
    assert not slots.due(1.004, 5.004)
    assert slots.due(1.008, 5.008)                 # half-way between the takes at 1.002 and 1.014
    slots.sent()
    # the host away 20 ms; its first reading after it is a stale 1.020 s (really 1.030), in the
    # window of the next setpoint (1.019-1.026): on it the setpoint would look on time
    assert slots.due(1.020, 5.030)
    slots.sent()                                   # late: after its take at 1.026, taken at 1.038
    for host in (5.032, 5.034, 5.036, 5.038):      # fresh readings: nothing more before that take
        assert not slots.due(host - 4.0, host)
    assert slots.due(1.044, 5.044)


def test_the_streaming_thread_asks_for_realtime_priority(fake):
    """The servoJ loop runs under SCHED_FIFO where the OS allows it (root, or RLIMIT_RTPRIO), at
    normal priority with a warning where not; realtime_priority=0 (the fixture's: this fake never
    sleeps, so a real-time loop would spin a core) leaves it alone."""
    arm, ur = fake
    arm.realtime_priority = STREAM_PRIORITY
    arm.execute(plan_to([0.4, 0.1, 0.3]))
    soft = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    allowed = os.geteuid() == 0 or soft == resource.RLIM_INFINITY or soft >= STREAM_PRIORITY
    assert ur.policies == {os.SCHED_FIFO if allowed else os.SCHED_OTHER}
    ur.policies.clear()
    arm.realtime_priority = 0                   # the thread keeps the policy of the one that started it
    arm.execute(plan_to([0.4, 0.1, 0.4], q0=arm.q()))
    assert ur.policies == {os.sched_getscheduler(0)}


def test_a_real_time_stream_on_a_kernel_that_is_not_says_so_once(fake, monkeypatch, caplog):
    """SCHED_FIFO does not make the kernel preempt itself: on a kernel with preemption "none" the
    driver says what that costs, once per process, where the stream did get FIFO."""
    import motion.realtime as realtime

    arm, ur = fake
    monkeypatch.setattr(realtime, "kernel_preemption", lambda: "none")
    monkeypatch.setattr(realtime, "_kernel_checked", threading.Event())
    arm.realtime_priority = STREAM_PRIORITY
    with caplog.at_level(logging.WARNING, logger="motion.realtime"):
        arm.execute(plan_to([0.4, 0.1, 0.3]))
        arm.execute(plan_to([0.4, 0.1, 0.4], q0=arm.q()))
    said = [r for r in caplog.records if "not real-time" in r.getMessage()]
    assert len(said) == (1 if ur.policies == {os.SCHED_FIFO} else 0)


def test_a_resume_between_the_status_read_and_the_pause_check_is_not_a_fault(fake):
    """status() reads the runtime state, then the pause check reads it again: a program resumed
    between the two (pendant play, seen in CI as a fault 'control program paused' at the resume)
    is playing, not faulted."""
    arm, ur = fake
    ur.program, ur.pause_visible_at = 4, 0
    reads = iter([4])                               # status() sees paused, every later read playing
    arm._receive.getRuntimeState = lambda: next(reads, 2)
    arm._raise_if_unsafe("at the resume", paused_ok=True)
    ur.program = 4
    arm._receive.getRuntimeState = lambda: 4        # still paused: the stream waits, no fault
    arm._raise_if_unsafe("while paused", paused_ok=True)
    with pytest.raises(ArmFault, match="control program paused"):
        arm._raise_if_unsafe("outside a stream")


def test_a_stream_runs_with_a_short_gil_switch_interval_and_restores_it(fake):
    """Each ur-rtde call releases the GIL; behind a thread busy in Python the loop waited up to
    the default 5 ms switch interval to take it back, after each of its calls."""
    arm, ur = fake
    before = sys.getswitchinterval()
    arm.execute(plan_to([0.4, 0.1, 0.3]))
    assert ur.switch_intervals == {min(before, STREAM_GIL_SWITCH_S)}
    assert sys.getswitchinterval() == before


def test_no_garbage_collection_runs_during_a_stream_and_the_collector_comes_back(fake):
    """A collection holds the GIL until it ends, on whichever thread allocated past the threshold:
    it stopped the stream 3-18 ms once a cycle (bench/reports/console.md). Off while a plan
    streams, back on after it, after a fault mid-plan too; left off for a user who turned it off."""
    arm, ur = fake
    assert gc.isenabled()
    arm.execute(plan_to([0.4, 0.1, 0.3]))
    assert ur.collector == {False}
    assert gc.isenabled()
    gc.disable()
    try:
        arm.execute(PLANNER.joint(ur.q, Q_HOME))
        assert not gc.isenabled()
    finally:
        gc.enable()
    ur.protective_after = len(ur.servoj) + 20
    with pytest.raises(ProtectiveStop):
        arm.execute(plan_to([0.4, 0.1, 0.3]))
    assert ur.collector == {False}
    assert gc.isenabled()


def test_the_collector_stays_off_until_the_last_of_overlapping_blocks_ends():
    """Two threads' blocks that overlap without nesting (two arms streaming at once): the first
    to end must not turn the collector back on under the other."""
    first, second = no_garbage_collection(), no_garbage_collection()
    first.__enter__()
    second.__enter__()
    try:
        first.__exit__(None, None, None)
        assert not gc.isenabled()
    finally:
        second.__exit__(None, None, None)     # a failure above must not leave later tests without a collector
    assert gc.isenabled()


def test_the_interfaces_receive_threads_are_started_above_the_streaming_loop():
    """ur-rtde's interfaces start their receive thread in the constructor, at the constructing
    thread's policy; its commands busy-wait for the state that thread reads. Constructed at normal
    priority under a FIFO loop, the loop starved them (0.3-0.7 s calls, the 2 Hz watchdog stopped
    the program), so they are constructed at ur-rtde's example priorities above the loop."""
    soft = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    if not (os.geteuid() == 0 or soft == resource.RLIM_INFINITY or soft >= 90):
        pytest.skip("this user may not use SCHED_FIFO 90 (RLIMIT_RTPRIO)")
    main = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    for priority, built in ((STREAM_PRIORITY, {("receive", os.SCHED_FIFO, 90), ("control", os.SCHED_FIFO, 85)}),
                            (0, {("receive", *main), ("control", *main)})):
        ur = FakeUR()
        arm = UrRtdeArm("192.0.2.10", MODEL, backend=FakeBackend(ur), realtime_priority=priority)
        arm.connect()
        arm.close()
        assert set(ur.built_at) == built
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == main


def test_protective_stop_mid_plan_latches_until_unlocked(fake):
    arm, ur = fake
    ur.protective_after = 100
    plan = plan_to([0.4, 0.1, 0.3])
    with pytest.raises(ProtectiveStop, match="unlock_protective_stop"):
        arm.execute(plan)
    assert len(ur.servoj) == 100 and "servoStop" in ur.calls
    assert arm.status().state is ArmState.PROTECTIVE_STOP
    ur.protective = False  # the cause is cleared on the pendant, but the latch holds
    assert arm.status().state is ArmState.PROTECTIVE_STOP
    with pytest.raises(ProtectiveStop, match="latched"):
        arm.execute(PLANNER.joint(ur.q, Q_HOME))
    assert len(ur.servoj) == 100
    ur.protective = True
    arm.unlock_protective_stop()
    assert "unlock" in ur.calls and "reuploadScript" in ur.calls
    assert ur.calls.index("unlock") < ur.calls.index("dashboard.stop") < ur.calls.index("reuploadScript")
    assert arm.status().state is ArmState.OK
    ur.protective_after = None
    arm.execute(PLANNER.joint(ur.q, Q_HOME))
    np.testing.assert_allclose(ur.q, Q_HOME, atol=1e-12)


def test_hung_servoj_hits_our_deadline_and_still_servo_stops(fake):
    arm, ur = fake
    ur.servoj_hang_s = 2.0
    t0 = time.monotonic()
    with pytest.raises(ExecutionTimeout, match="servoJ"):
        arm.execute(PLANNER.joint(Q_HOME, Q_HOME + 0.1))
    assert time.monotonic() - t0 < 1.5
    # nothing else touched the (not thread-safe) control interface while servoJ hung: the stream
    # thread itself disconnects the abandoned interface when its call returns (no servoStop: ur-rtde
    # may have reconnected it to a program it no longer owns; the watchdog stopped ours)
    assert "servoStop" not in ur.calls
    deadline = time.monotonic() + 5.0
    while "control.disconnect" not in ur.calls and time.monotonic() < deadline:
        time.sleep(0.01)
    assert ur.calls[-1] == "control.disconnect" and "servoStop" not in ur.calls
    assert arm.status().state is ArmState.DISCONNECTED
    arm.connect()                                           # a fresh control interface
    assert arm.status().state is ArmState.OK


def test_move_to_validates_then_uses_moveJ_with_keywords(fake):
    arm, ur = fake
    bad = Q_HOME.copy()
    bad[2] = 3.3
    with pytest.raises(ArmFault, match="outside the joint limits"):
        arm.move_to(bad)
    with pytest.raises(ValueError, match="speed_fraction"):
        arm.move_to(Q_HOME, 0.0)
    assert not any(isinstance(c, tuple) and c[0] == "moveJ" for c in ur.calls)
    report = arm.move_to(Q_HOME + 0.1, 0.2)
    call = next(c for c in ur.calls if isinstance(c, tuple) and c[0] == "moveJ")
    assert call[1] == pytest.approx(0.2 * np.pi) and call[3] is True
    assert report.final_error_rad < 1e-3


def test_worker_deadline():
    t0 = time.monotonic()
    with pytest.raises(ExecutionTimeout, match="sleep"):
        _Worker().call(time.sleep, 3.0, timeout_s=0.2, what="sleep")
    assert time.monotonic() - t0 < 0.6
    with pytest.raises(ZeroDivisionError):
        _Worker().call(lambda: 1 / 0, timeout_s=1.0, what="div")


def test_argument_validation():
    with pytest.raises(ValueError, match="series"):
        UrRtdeArm("h", MODEL, series="cb2")
    with pytest.raises(ValueError, match="lookahead"):
        UrRtdeArm("h", MODEL, lookahead_time_s=0.5)
    with pytest.raises(ValueError, match="gain"):
        UrRtdeArm("h", MODEL, gain=50.0)
    with pytest.raises(ValueError, match="connect_attempts"):
        UrRtdeArm("h", MODEL, connect_attempts=0)
    with pytest.raises(ArmDisconnected, match="connect"):
        UrRtdeArm("h", MODEL).q()
    assert UrRtdeArm("h", MODEL, series="cb3").control_period_s == 0.008


def test_constructors_get_frequency_and_flags_as_keywords(monkeypatch):
    seen = {}

    class Control:
        FLAG_UPLOAD_SCRIPT = 1

        def __init__(self, *args, **kwargs):
            seen["control"] = (args, kwargs)

    class Receive:
        def __init__(self, *args, **kwargs):
            seen["receive"] = (args, kwargs)

    mods = (type("m", (), {"RTDEControlInterface": Control}),
            type("m", (), {"RTDEReceiveInterface": Receive}))
    monkeypatch.setattr(ur_rtde_arm, "_import_ur_rtde", lambda: mods)
    UrRtdeBackend().control("10.0.0.2", 500.0, None)
    UrRtdeBackend().receive("10.0.0.2", 500.0)
    assert seen["control"] == (("10.0.0.2",), {"frequency": 500.0, "flags": 1})
    assert seen["receive"] == (("10.0.0.2",), {"frequency": 500.0})


def test_lazy_import_and_its_error(monkeypatch):
    out = subprocess.run([sys.executable, "-c", "import motion.ur_rtde_arm, sys; "
                          "print('rtde_control' in sys.modules, 'rtde_receive' in sys.modules)"],
                         capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
    monkeypatch.setitem(sys.modules, "rtde_control", None)
    with pytest.raises(ImportError, match="pip install ur-rtde"):
        ur_rtde_arm._import_ur_rtde()


def _free_loopback():
    """A loopback address with nothing on the RTDE port (127.0.0.1 unless a controller runs)."""
    for host in ("127.0.0.1", "127.0.0.87", "127.0.0.88"):
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex((host, ur_rtde_arm.RTDE_PORT)) != 0:
                return host
    pytest.skip("every probed loopback address has an RTDE listener")


def test_connecting_to_nothing_fails_fast_with_causes():
    host = _free_loopback()
    arm = UrRtdeArm(host, MODEL, connect_attempts=2, retry_delay_s=0.1, connect_timeout_s=2.0)
    t0 = time.monotonic()
    with pytest.raises(ArmDisconnected) as err:
        arm.connect()
    assert time.monotonic() - t0 < 3.0
    msg = str(err.value)
    assert "2 attempt" in msg and "remote control" in msg and "IP" in msg and host in msg
    assert arm.status().state is ArmState.DISCONNECTED


@pytest.mark.parametrize("reply", [None, b"HTTP/1.1 400 Bad Request\r\n\r\n"])
def test_probe_refuses_silent_or_foreign_listeners(reply):
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    conns = []

    def serve():
        c, _ = server.accept()
        conns.append(c)
        if reply:
            c.recv(16)
            c.sendall(reply)

    threading.Thread(target=serve, daemon=True).start()
    t0 = time.monotonic()
    try:
        with pytest.raises(ArmDisconnected, match="RTDE"):
            probe_rtde("127.0.0.1", port, timeout_s=0.5)
        assert time.monotonic() - t0 < 1.5
    finally:
        for c in conns:
            c.close()
        server.close()


# ------------------------------------------------------------------ issue 13: what the real ur-rtde does
def test_pause_freezes_the_plan_and_resume_never_lurches(fake):
    """ur-rtde's servoJ returns False (no exception) while the program is paused; the arm holds
    where it was. Every accepted setpoint stays within the bound of the arm, and the plan ends."""
    arm, ur = fake
    ur.pause_after, ur.pause_ticks = 150, 300              # paused for 0.6 s of periods
    plan = plan_to([0.4, 0.1, 0.3])
    report = arm.execute(plan)
    assert ur.refused >= 1 and ur.kicks >= 1                 # refused, the watchdog still kicked
    assert max(ur.gaps) <= MAX_SETPOINT_GAP_RAD
    np.testing.assert_allclose(ur.q, plan.q[-1], atol=1e-9)
    assert report.final_error_rad < 1e-9
    v = np.abs(np.diff(np.array(ur.servoj)[149:160], axis=0)).max(axis=1)
    assert v[1] < 0.2 * np.abs(np.diff(plan.q, axis=0)).max()   # resumed from rest, not at speed


def test_a_stopped_program_is_a_fault_not_a_finished_motion(fake):
    arm, ur = fake
    ur.stop_after = 100                                     # pendant Stop / Local / another client
    with pytest.raises(ProgramStopped, match="stopped"):
        arm.execute(plan_to([0.4, 0.1, 0.3]))
    assert len(ur.servoj) == 100
    assert arm.status().state is ArmState.FAULT and "stopped" in arm.status().fault
    with pytest.raises(ProgramStopped):
        arm.execute(PLANNER.joint(ur.q, Q_HOME))
    arm.recover()                                           # re-upload, TCP set again
    set_tcp = ("setTcp", list(pose_vector_from_T(MODEL.tcp)))
    assert ur.calls.index("reuploadScript") < len(ur.calls) - 1 - ur.calls[::-1].index(set_tcp)
    assert ur.tcp == set_tcp[1]
    assert arm.status().state is ArmState.OK
    arm.execute(PLANNER.joint(ur.q, Q_HOME))
    np.testing.assert_allclose(ur.q, Q_HOME, atol=1e-12)


def test_final_error_above_tolerance_is_a_fault(fake):
    arm, ur = fake
    plan = plan_to([0.4, 0.1, 0.3])
    ur.bias_after, ur.bias = len(plan) - 50, np.array([0.003, 0, 0, 0, 0, 0])   # 3 mrad short
    with pytest.raises(MotionIncomplete, match="0.003"):
        arm.execute(plan)


def test_an_arm_that_falls_behind_the_stream_aborts_before_the_bound(fake):
    arm, ur = fake
    plan = plan_to([0.4, 0.1, 0.3])
    real = FakeControl.servoJ
    frozen = {}

    def servoJ(self, q, *a):                               # the arm stops following at servoJ 100
        ok = real(self, q, *a)
        if len(self.ur.servoj) == 100:
            frozen["q"] = self.ur.q.copy()
        if "q" in frozen:
            self.ur.q = frozen["q"].copy()
        return ok
    FakeControl.servoJ = servoJ
    try:
        with pytest.raises(StreamDiverged, match="measured joints"):
            arm.execute(plan)
    finally:
        FakeControl.servoJ = real
    assert max(ur.gaps) <= MAX_SETPOINT_GAP_RAD


def test_start_is_checked_against_the_measured_joints_within_1e3_rad(fake):
    arm, ur = fake
    ur.q = Q_HOME + np.array([0.004, 0, 0, 0, 0, 0])       # 0.004 rad: the old 0.01 rad tolerance let it go
    with pytest.raises(ArmFault, match="re-plan"):
        arm.execute(PLANNER.joint(Q_HOME, Q_HOME + 0.1))
    assert ur.servoj == []


def test_streams_from_one_thread_with_the_watchdog_armed(fake):
    arm, ur = fake
    arm.execute(plan_to([0.4, 0.1, 0.3]))
    assert len(ur.threads) == 1 and threading.get_ident() not in ur.threads
    assert ur.watchdog == [WATCHDOG_HZ, 0.0]                # armed for the stream, disarmed after


def test_tcp_is_set_again_when_a_reupload_reverted_it(fake):
    arm, ur = fake
    ours = list(pose_vector_from_T(MODEL.tcp))
    assert ur.tcp == ours
    ur.tcp = [0.0] * 6                                     # ur-rtde re-uploaded its script behind our back
    np.testing.assert_allclose(arm.tcp_pose(), MODEL.fk_tcp(Q_HOME), atol=1e-12)
    np.testing.assert_allclose(arm.flange_pose(), MODEL.fk(Q_HOME), atol=1e-12)
    assert ur.tcp == ours
    ur.tcp = [0.0] * 6
    arm.execute(PLANNER.joint(Q_HOME, Q_HOME + 0.05))      # checked before the motion too
    assert ur.tcp == ours


def test_freedrive_through_the_calibration_arm(fake):
    from cell.calibration_arm import CheckedCalibrationArm

    arm, ur = fake
    checked = CheckedCalibrationArm(arm, PLANNER, PlanChecker(MODEL), Q_HOME)
    checked.set_freedrive(True)
    assert "freedriveMode" in ur.calls
    with pytest.raises(ArmFault, match="freedrive"):
        arm.execute(PLANNER.joint(Q_HOME, Q_HOME + 0.05))
    checked.set_freedrive(False)
    assert ur.calls[-1] == "endFreedriveMode"
    arm.execute(PLANNER.joint(Q_HOME, Q_HOME + 0.05))


def test_emergency_stop_recovery_guides_the_operator(fake):
    from motion.arm import EmergencyStop as EStop

    arm, ur = fake
    ur.estop, ur.robot_mode = True, 3
    with pytest.raises(EStop):
        arm.execute(PLANNER.joint(Q_HOME, Q_HOME + 0.05))
    ur.estop = False                                       # released, but still powered off
    assert arm.status().state is ArmState.EMERGENCY_STOP
    with pytest.raises(EStop, match="power the arm on"):
        arm.recover()                                      # no operator: the instructions
    ur.program = 1                                         # the e-stop ended the script
    prompts = []

    def operator(prompt):
        prompts.append(prompt)
        ur.robot_mode = 7                                  # power on + brake release on the pendant
        return True

    arm.operator = operator
    ur.command_cleared = True
    arm.recover()
    assert "brakes" in prompts[0]
    assert "reuploadScript" in ur.calls and ur.tcp == list(pose_vector_from_T(MODEL.tcp))
    assert arm.status().state is ArmState.OK


def test_pose_reads_refuse_when_the_tcp_cannot_be_verified(fake):
    arm, ur = fake
    ur.program = 1                                          # stopped: getTCPOffset is refused
    FakeControl.getTCPOffset, saved = (lambda self: [] if self.ur.program != 2 else list(self.ur.tcp)), FakeControl.getTCPOffset
    try:
        with pytest.raises(ProgramStopped, match="TCP"):
            arm.flange_pose()
    finally:
        FakeControl.getTCPOffset = saved


def test_close_destroys_the_interfaces_at_once_even_after_a_fault():
    """A ur-rtde interface's destructor holds the GIL for ~0.5 s: one left in a reference cycle
    (a stream's, an exception's traceback) is destroyed by the cyclic collector at a random later
    moment, freezing a later motion's stream. After close() nothing may keep them alive."""
    import gc
    import weakref

    ur = FakeUR()
    arm = UrRtdeArm("192.0.2.10", MODEL, checker=PlanChecker(MODEL), backend=FakeBackend(ur),
                    call_timeout_s=0.5, retry_delay_s=0.01)
    gc.collect()
    gc.disable()
    try:
        arm.connect()
        control, receive = weakref.ref(arm._control), weakref.ref(arm._receive)
        arm.execute(plan_to([0.4, 0.1, 0.3]))                # a stream that finished
        ur.protective_after = 50
        with pytest.raises(ProtectiveStop):                   # and one that faulted
            arm.execute(PLANNER.joint(ur.q, Q_HOME))
        arm.close()
        assert control() is None and receive() is None
    finally:
        gc.enable()


# -- the driver's own refusals, at their bounds (issue 18) -----------------------------------------
@pytest.mark.parametrize("j", range(6))
def test_each_setpoint_is_refused_just_over_the_joint_speed_limit(fake, j):
    arm, _ = fake
    q_prev = Q_HOME.copy()
    at_limit = q_prev.copy()
    at_limit[j] += MODEL.spec.qd_max[j] * arm.control_period_s           # exactly qd_max: accepted
    arm._validate_command(at_limit, q_prev)
    over = q_prev.copy()
    over[j] -= MODEL.spec.qd_max[j] * arm.control_period_s * (1 + 1e-5)  # just over, backwards
    with pytest.raises(ArmFault, match=rf"setpoint asks q{j + 1} for .* rad/s .*refused"):
        arm._validate_command(over, q_prev)


def test_reported_tracking_error_is_the_measured_lag(fake):
    arm, ur = fake
    plan = plan_to([0.4, 0.1, 0.3])
    ur.bias_after, ur.bias = 20, np.array([0.0, 0.0, 4e-4, 0.0, 0.0, 0.0])   # 0.4 mrad behind
    report = arm.execute(plan)
    assert report.max_tracking_error_rad >= 4e-4 - 1e-12
    assert report.max_tracking_error_rad < 4e-4 + np.abs(np.diff(plan.q, axis=0)).max() + 1e-9


def test_an_arm_moved_off_its_path_during_a_pause_is_not_resumed(fake):
    arm, ur = fake
    ur.pause_after, ur.pause_ticks = 150, 50
    ur.pause_offset = np.array([0.0, 0.0, 0.0, 0.0, MAX_SETPOINT_GAP_RAD + 0.01, 0.0])
    with pytest.raises(StreamDiverged, match="from its planned path"):
        arm.execute(plan_to([0.4, 0.1, 0.3]))
    assert len(ur.servoj) == 150                                        # nothing sent after the pause
