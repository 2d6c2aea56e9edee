"""The loopback UR controller's operator-side behaviour, through the REAL ur-rtde 1.6.5 client:
what a person at the cell (pendant pause/play/stop, e-stop button, safeguard, Local/Remote switch)
and the controller itself (new program -> installation TCP, RTDE watchdog) do to a running
rtde_control script, and what ur-rtde's calls then return.

Reference behaviour (ur_rtde's RTDEControlInterface::sendCommand): every script command is refused
(returns False, no exception) when runtime_state is STOPPED or the robot_status "program running"
bit is clear, i.e. while the program is pausing, paused or stopped.

Same rules as tests/test_ur_controller.py: one controller on the fixed ports at a time,
faulthandler guards every test, the controller exits with this process.
"""
from __future__ import annotations

import time
from contextlib import contextmanager

import numpy as np
import pytest

rtde_control = pytest.importorskip("rtde_control")
rtde_receive = pytest.importorskip("rtde_receive")

from sim.layout import HOME_Q  # noqa: E402
import loopback_helpers as loopback  # noqa: E402

HOST = "127.0.0.1"
FLAGS = rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT
INSTALLATION_TCP = [0.0, 0.0, 0.1, 0.0, 0.0, 0.0]     # the pendant's TCP (--tcp): 100 mm along z
RUNNING, POWER_OFF, IDLE = 7, 3, 5                     # RTDE robot modes
PLAYING, PAUSING, PAUSED, STOPPED = 2, 3, 4, 1         # RTDE runtime states


@pytest.fixture(scope="module")
def controller():
    args = ["--protective-stop-hold", "0.5", "--tcp", *map(str, INSTALLATION_TCP)]
    with loopback.relaunching_controller(HOST, args) as ensure:
        yield ensure


@pytest.fixture(autouse=True)
def hang_guard():
    with loopback.hang_guard(55.0):
        yield


def dashboard(cmd: str) -> str:
    return loopback.dashboard_one(HOST, cmd)


def wait_for(predicate, timeout_s: float, period_s: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())


@contextmanager
def connected(controller):
    """The real client's receive and control interfaces on the (re)launched controller. A test that
    fails midway can leave the controller e-stopped, powered off or in Local control, where the
    next test's control interface cannot start its script: the controller is then stopped, and
    the next test gets a fresh one instead of failing as well."""
    proc = controller()
    r = rtde_receive.RTDEReceiveInterface(HOST)
    c = rtde_control.RTDEControlInterface(HOST, frequency=500.0, flags=FLAGS)
    passed = False
    try:
        yield r, c
        passed = True
    finally:
        if c.isConnected() and c.isProgramRunning():
            c.stopScript()
        c.disconnect()
        r.disconnect()
        if not passed:
            proc.stop()


def servo_hold(c, q, n: int = 1) -> list[bool]:
    """n servoJ setpoints at q (one per 2 ms period); their return values."""
    out = []
    for _ in range(n):
        t0 = c.initPeriod()
        out.append(c.servoJ(list(q), 0.0, 0.0, 0.002, 0.05, 600.0))
        c.waitPeriod(t0)
    return out


def test_pendant_pause_refuses_servoj_until_play(controller):
    with connected(controller) as (r, c):
        q0 = np.array(r.getActualQ())
        assert all(servo_hold(c, q0, 20))
        assert dashboard("sim pendant pause") == "Pausing program"
        assert wait_for(lambda: r.getRuntimeState() in (PAUSING, PAUSED), 1.0)
        assert wait_for(lambda: r.getRuntimeState() == PAUSED, 2.0)
        # the control interface reads the state on its own receive thread, maybe a package later
        assert wait_for(lambda: not c.isProgramRunning(), 1.0)
        assert not any(servo_hold(c, q0, 20))          # refused, False, no exception
        assert dashboard("sim pendant play") == "Starting program"
        assert wait_for(c.isProgramRunning, 1.0)
        assert all(servo_hold(c, q0, 20))
        assert c.servoStop(2.0)


def test_pendant_stop_ends_the_program_and_every_command_is_refused(controller):
    with connected(controller) as (r, c):
        q0 = np.array(r.getActualQ())
        assert dashboard("sim pendant stop") == "Stopped"
        assert wait_for(lambda: r.getRuntimeState() == STOPPED, 1.0)
        assert not any(servo_hold(c, q0, 5))
        assert not c.moveJ(HOME_Q.tolist(), 1.0, 1.4)
        assert dashboard("sim pendant play").startswith("Failed")   # nothing to resume
        assert c.reuploadScript() and wait_for(c.isProgramRunning, 5.0)
        assert all(servo_hold(c, q0, 5))


def test_a_new_program_starts_with_the_installation_tcp(controller):
    with connected(controller) as (r, c):
        assert np.allclose(c.getTCPOffset(), INSTALLATION_TCP, atol=1e-9)
        ours = [0.0, 0.0, 0.05, 0.0, 0.0, 0.0]
        assert c.setTcp(ours) and np.allclose(c.getTCPOffset(), ours, atol=1e-9)
        assert dashboard("sim pendant stop") == "Stopped"
        assert wait_for(lambda: not c.isProgramRunning(), 1.0)
        assert c.reuploadScript() and wait_for(c.isProgramRunning, 5.0)
        # the re-uploaded script runs with the pendant's TCP again, not the one we set
        assert np.allclose(c.getTCPOffset(), INSTALLATION_TCP, atol=1e-9)
        q = r.getActualQ()
        pose = np.array(r.getActualTCPPose())
        assert np.allclose(pose, c.getForwardKinematics(q, INSTALLATION_TCP), atol=1e-6)
        assert np.linalg.norm(pose[:3] - np.array(c.getForwardKinematics(q, ours))[:3]) > 0.049


def test_emergency_stop_powers_off_and_needs_power_on_brake_release_and_a_new_program(controller):
    with connected(controller) as (r, c):
        q0 = np.array(r.getActualQ())
        assert c.moveJ((q0 + np.array([0.6, 0, 0, 0, 0, 0])).tolist(), 0.5, 1.0, True)
        time.sleep(0.4)
        assert dashboard("sim emergency stop pressed by the test") == "Emergency stop injected"
        assert wait_for(r.isEmergencyStopped, 1.0)
        assert r.getSafetyMode() == 7
        assert wait_for(lambda: r.getRobotMode() == POWER_OFF, 2.0)
        # the script ended; the control interface reads it from its own RTDE stream, a package or more later
        assert wait_for(lambda: r.getRuntimeState() == STOPPED and not c.isProgramRunning(), 0.5)
        q_stop = np.array(r.getActualQ())
        assert 0.02 < q_stop[0] - q0[0] < 0.6                 # braked short of the goal
        assert not any(servo_hold(c, q_stop, 3))
        assert dashboard("power on").startswith("Failed")     # refused while the button is pressed
        assert dashboard("unlock protective stop").startswith("Cannot unlock")
        assert dashboard("sim emergency stop release") == "Emergency stop released"
        assert wait_for(lambda: r.getSafetyMode() == 1, 1.0)
        assert r.getRobotMode() == POWER_OFF                  # released, still powered off
        assert dashboard("brake release") == "Brake releasing"
        time.sleep(0.1)
        assert r.getRobotMode() == POWER_OFF                  # brakes need power first
        assert dashboard("power on") == "Powering on"
        assert wait_for(lambda: r.getRobotMode() == IDLE, 1.0)
        assert dashboard("brake release") == "Brake releasing"
        assert wait_for(lambda: r.getRobotMode() == RUNNING, 1.0)
        assert not c.isProgramRunning()                       # still no program
        assert c.reuploadScript() and wait_for(c.isProgramRunning, 5.0)
        assert c.moveJ(q0.tolist(), 1.0, 1.4)
        assert np.abs(np.array(r.getActualQ()) - q0).max() < 1e-3


def test_safeguard_stop_is_not_a_protective_stop(controller):
    import dashboard_client

    with connected(controller) as (r, c):
        q0 = np.array(r.getActualQ())
        assert dashboard("sim safeguard stop door opened") == "Safeguard stop injected"
        assert wait_for(lambda: r.getSafetyMode() == 5, 1.0)
        assert not r.isProtectiveStopped() and not r.isEmergencyStopped()
        assert r.getRuntimeState() == PAUSED and not any(servo_hold(c, q0, 3))
        time.sleep(0.6)
        d = dashboard_client.DashboardClient(HOST)
        d.connect()
        try:
            with pytest.raises(RuntimeError):
                d.unlockProtectiveStop()                       # not the way out of a safeguard stop
        finally:
            d.disconnect()
        assert r.getSafetyMode() == 5
        assert dashboard("sim safeguard reset") == "Safeguard reset"
        assert wait_for(lambda: r.getSafetyMode() == 1, 1.0)
        assert dashboard("play") == "Starting program"
        assert wait_for(c.isProgramRunning, 1.0)
        assert all(servo_hold(c, q0, 5))


def test_local_control_stops_the_program_and_ignores_uploads(controller):
    with connected(controller) as (r, c):
        q0 = np.array(r.getActualQ())
        assert dashboard("sim local") == "Local control"
        try:
            assert dashboard("is in remote control") == "false"
            assert wait_for(lambda: r.getRuntimeState() == STOPPED, 1.0)
            # the control interface reads the state from its own RTDE stream, a package or more
            # later than `r` does (real ur-rtde has the same lag): wait until it sees the stop too
            assert wait_for(lambda: not c.isProgramRunning(), 1.0)
            assert not any(servo_hold(c, q0, 3))
            assert dashboard("play").startswith("Command is not allowed")
            assert dashboard("power off").startswith("Command is not allowed")
            assert r.getRobotMode() == RUNNING
            assert dashboard("robotmode") == "Robotmode: RUNNING"     # queries still answer
        finally:
            assert dashboard("sim remote") == "Remote control"
        assert c.reuploadScript() and wait_for(c.isProgramRunning, 5.0)
        assert all(servo_hold(c, q0, 3))


def test_watchdog_stops_the_program_when_not_kicked(controller):
    with connected(controller) as (r, c):
        assert c.setWatchdog(10.0)
        for _ in range(10):                                    # kicked at 50 Hz: keeps running
            assert c.kickWatchdog()
            time.sleep(0.02)
        assert c.isProgramRunning()
        time.sleep(0.3)                                        # > 1/10 Hz without an input
        assert wait_for(lambda: r.getRuntimeState() == STOPPED, 1.0)
        assert "watchdog" in dashboard("sim fault") and wait_for(lambda: not c.isProgramRunning(), 0.5)


def test_freedrive_mode_round_trip(controller):
    with connected(controller) as (r, c):
        assert c.freedriveMode()
        assert c.getFreedriveStatus() == 1
        assert c.endFreedriveMode()
        assert c.getFreedriveStatus() == 0
        assert c.isProgramRunning()


def test_servo_gap_is_recorded_on_the_controller(controller):
    with connected(controller) as (r, c):
        q0 = np.array(r.getActualQ())
        assert dashboard("sim servo gap reset") == "Servo gap reset"
        assert all(servo_hold(c, q0 + np.array([0, 0, 0, 0, 0, 0.004]), 5))
        # the controller's RTDE thread reads the last package after servoJ returned: wait for it
        assert wait_for(lambda: int(dashboard("sim servo gap").split()[1]) >= 5, 1.0)
        gap, count = dashboard("sim servo gap").split()
        assert int(count) == 5 and 0.003 < float(gap) < 0.0045
        assert c.servoStop(2.0)


def test_servoj_setpoints_overwritten_by_another_command_are_never_replayed():
    """In-process: servoJ packages the script has not read yet are dropped when a package with
    another command (servoStop, moveJ) overwrites the register, as on a real
    controller; replayed later they made the next stream start with a 0.6 rad jump."""
    from sim.ur_controller.controller import Controller
    from sim.ur_controller.interpreter import ControlScript
    from sim.ur_controller.states import RuntimeState

    ctrl = Controller(ports=(0, 0, 0))
    try:
        ctrl.script = ControlScript(ctrl)
        ctrl.runtime_state = int(RuntimeState.PLAYING)
        package = {"input_int_register_0": 11, **{f"input_double_register_{k}": float(v) for k, v in
                                                   enumerate([*HOME_Q, 0.0, 0.0, 0.002, 0.05, 600.0])}}
        ctrl.write_inputs(package)
        ctrl.write_inputs(package)
        assert len(ctrl.take_servo_setpoints()) == 2
        ctrl.write_inputs(package)
        ctrl.write_inputs({"input_int_register_0": 16, "input_double_register_0": 10.0})   # servoStop
        assert ctrl.take_servo_setpoints() == []
    finally:
        ctrl.world.close()


def test_servoj_setpoints_queued_before_a_watchdog_kick_still_play():
    """In-process: the simulation host stalled, servoJ packages queued up, then ur-rtde's watchdog
    kick (command 0, as its register clear) arrived before the script read them. A real controller
    read each in its own cycle before the kick, so they play; dropped, the next setpoint was a jump
    the arm could not follow (9.35 rad/s on joint 1 in a CI run: a protective stop)."""
    from sim.ur_controller.controller import Controller
    from sim.ur_controller.interpreter import ControlScript
    from sim.ur_controller.states import RuntimeState, SafetyMode

    def servo_package(q):
        return {"input_int_register_0": 11, **{f"input_double_register_{k}": float(v) for k, v in
                                               enumerate([*q, 0.0, 0.0, 0.002, 0.05, 600.0])}}

    ctrl = Controller(ports=(0, 0, 0))
    try:
        ctrl.script = ControlScript(ctrl)
        ctrl.runtime_state = int(RuntimeState.PLAYING)
        q0, step = np.array(HOME_Q, float), np.array([0.002, 0.0, 0.0, 0.0, 0.0, 0.0])   # 1 rad/s
        ctrl.write_inputs(servo_package(q0))
        ctrl.script.tick()
        for k in range(1, 30):                                  # 58 ms of setpoints, none read
            ctrl.write_inputs(servo_package(q0 + k * step))
        ctrl.write_inputs({"input_int_register_0": 0})          # kickWatchdog
        ctrl.script.tick()
        assert np.allclose(ctrl.motion.last_setpoint, q0 + 29 * step)
        ctrl.write_inputs(servo_package(q0 + 30 * step))
        ctrl.script.tick()
        assert ctrl.safety_mode == SafetyMode.NORMAL, ctrl.fault_text
        assert np.allclose(ctrl.motion.last_setpoint, q0 + 30 * step)
    finally:
        ctrl.world.close()
