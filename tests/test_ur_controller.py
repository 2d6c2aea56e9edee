"""The loopback UR controller (sim/ur_controller) exercised through the REAL ur-rtde 1.6.5 client.

The controller listens on fixed ports (30004/29999/30003, not configurable in the ur-rtde Python
bindings), so one controller process serves the whole module (`controller` fixture) and tests run
serially. Every test is guarded by faulthandler (a C-level timer that needs no GIL): a hang dumps
the stacks and ends the run instead of blocking CI; the controller exits when this process does.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from contextlib import contextmanager

import numpy as np
import pytest

rtde_control = pytest.importorskip("rtde_control")
rtde_receive = pytest.importorskip("rtde_receive")
rtde_io = pytest.importorskip("rtde_io")

from motion import ArmModel  # noqa: E402
from motion.trajectory import joint_path_deviation  # noqa: E402
from motion.transforms import T_from_pose_vector  # noqa: E402
from sim.factory_calibration import sim_robot_serial  # noqa: E402
from sim.layout import HOME_Q  # noqa: E402
from sim.ur_controller import launch, require_loopback, NotLoopback  # noqa: E402
from sim.ur_controller.loop_timing import LoopTiming, describe_timing  # noqa: E402
import loopback_helpers as loopback  # noqa: E402

HOST = "127.0.0.1"
TEST_TIMEOUT_S = 55.0
PSTOP_HOLD_S = 0.5            # the real controller's 5 s, shortened for the tests
FLAGS = rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT
MODEL = ArmModel.from_name("ur5e")


class ControllerHandle:
    """The module's controller process; `ensure()` (re)starts it, `kill()`/`stop()` end it."""

    def __init__(self) -> None:
        self.proc = None

    def ensure(self):
        if self.proc is None or not self.proc.alive():
            if self.proc is not None:
                self.proc.stop()                     # reap a killed one and drop its log
            self.proc = launch(HOST, idle_timeout_s=120.0,
                               extra_args=["--protective-stop-hold", str(PSTOP_HOLD_S)])
        return self.proc

    def kill(self) -> None:
        if self.proc is not None:
            self.proc.kill()

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.stop()
            self.proc = None


@pytest.fixture(scope="module")
def controller():
    handle = ControllerHandle()
    try:
        yield handle
    finally:
        handle.stop()


@pytest.fixture(autouse=True)
def hang_guard():
    with loopback.hang_guard(TEST_TIMEOUT_S):
        yield


def _close_control(c) -> None:
    if c.isConnected():
        c.stopScript()
    c.disconnect()


@contextmanager
def connected(controller, control: bool = True):
    """Receive (and control) interfaces of the real client, always disconnected afterwards. A test
    that fails midway can leave the controller protective-stopped or its program paused, where the
    next test's control interface cannot start its script: the controller is then stopped, and the
    next test gets a fresh one (`ensure`) instead of failing as well."""
    controller.ensure()
    r = rtde_receive.RTDEReceiveInterface(HOST)
    c = None
    passed = False
    try:
        if control:
            c = rtde_control.RTDEControlInterface(HOST, frequency=500.0, flags=FLAGS)
        yield r, c
        passed = True
    finally:
        if c is not None:
            _close_control(c)
        r.disconnect()
        if not passed:
            controller.stop()


def wait_for(predicate, timeout_s: float, period_s: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())


def program_ended(c) -> bool:
    """The control interface `c` sees its program no longer running, within 0.5 s: it reads the
    robot status from its own RTDE stream (ur_rtde's isProgramRunning reads robot_status_bits of
    the control interface's robot_state_), a package or more after the receive interface saw the
    stop, so checking it at once races that stream."""
    return wait_for(lambda: not c.isProgramRunning(), 0.5)


def dashboard(*commands: str) -> list[str]:
    """Send dashboard commands; returns [welcome, reply1, ...] as read (line endings kept)."""
    return loopback.dashboard_lines(HOST, *commands)


def recover(r, c) -> None:
    """Unlock a protective stop from the dashboard and re-upload the control script. The stop
    paused the program; the command register may still hold the streamed command that preceded
    it, which the new script would execute at once: a command refused while no program runs
    makes ur-rtde clear it first."""
    assert wait_for(lambda: "releasing" in dashboard("unlock protective stop")[1], 5.0)
    assert wait_for(lambda: not r.isProtectiveStopped(), 2.0)
    assert not c.servoStop()
    assert c.reuploadScript()
    assert wait_for(c.isProgramRunning, 5.0)


# ------------------------------------------------------------------------------------------ basics
def test_refuses_a_non_loopback_host():
    with pytest.raises(NotLoopback, match="loopback"):
        require_loopback("0.0.0.0")
    with pytest.raises(NotLoopback):
        require_loopback("192.168.1.10")
    assert require_loopback("localhost") == "127.0.0.1"
    out = subprocess.run([sys.executable, "-m", "sim.ur_controller", "--host", "0.0.0.0"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2
    assert "loopback" in out.stderr


def test_dashboard_answers_like_polyscope(controller):
    controller.ensure()
    lines = dashboard("PolyscopeVersion", "robotmode", "safetymode", "programState",
                      "is in remote control", "get serial number", "no such command", "quit")
    assert all(line.endswith("\n") and not line.endswith("\r\n") for line in lines)
    welcome, version, mode, safety, program, remote, serial, unknown, bye = (x.strip() for x in lines)
    assert welcome == "Connected: Universal Robots Dashboard Server"
    assert version.startswith("URSoftware 5.")
    assert mode == "Robotmode: RUNNING"
    assert safety == "Safetymode: NORMAL"
    assert program.split()[0] in ("STOPPED", "PLAYING")
    assert remote == "true" and serial == sim_robot_serial("ur5e")
    assert unknown.startswith("could not understand")
    assert bye == "Disconnected"


def test_receive_reports_the_simulated_arm(controller):
    with connected(controller, control=False) as (r, _):
        assert r.isConnected()
        q = np.array(r.getActualQ())
        assert np.abs(q - HOME_Q).max() < 2e-3        # the arm starts held at the cell's home pose
        # one package: the TCP pose is the FK of the reported joints (TCP = flange by default)
        T = T_from_pose_vector(r.getActualTCPPose())
        T_fk = MODEL.fk(np.array(r.getActualQ()))
        assert np.abs(T[:3, 3] - T_fk[:3, 3]).max() < 1e-4
        assert r.getRobotMode() == 7 and r.getSafetyMode() == 1
        assert not r.isProtectiveStopped() and not r.isEmergencyStopped()
        assert r.getRobotStatus() & 1                  # powered on
        t0 = r.getTimestamp()
        time.sleep(0.2)
        assert 0.05 < r.getTimestamp() - t0 < 0.5      # the controller clock runs in real time


def test_control_uploads_script_and_plays(controller):
    with connected(controller) as (r, c):
        assert c.isConnected() and c.isProgramRunning()
        # the receive interface's own RTDE stream can be a package behind the control interface's
        assert wait_for(lambda: r.getRuntimeState() == 2, 0.5), r.getRuntimeState()
        assert wait_for(lambda: r.getRobotStatus() & 0b11 == 0b11, 0.5)   # power on + program running
        assert "PLAYING" in dashboard("programState")[1]
        q = np.array(r.getActualQ())
        # IK round trip through the controller (commands 30 and 46)
        pose = r.getActualTCPPose()
        q_ik = np.array(c.getInverseKinematics(pose, q.tolist()))
        assert np.abs(q_ik - q).max() < 1e-6
        assert np.abs(np.array(c.getInverseKinematics(pose)) - q).max() < 1e-6
        # no arguments: actual q, active TCP (with q alone ur-rtde sends stale TCP registers, and
        # get_forward_kin(q, tcp) uses whatever they hold: not asserted)
        assert np.allclose(c.getForwardKinematics(), pose, atol=1e-6)
    assert wait_for(lambda: "STOPPED" in dashboard("programState")[1], 2.0)


# ------------------------------------------------------------------------------------------ motion
def test_movej_reaches_the_target(controller):
    with connected(controller) as (r, c):
        q0 = np.array(r.getActualQ())
        goal = q0 + np.array([0.3, -0.2, 0.25, 0.2, -0.3, 0.4])
        t = time.monotonic()
        assert c.moveJ(goal.tolist(), 1.0, 1.4)
        took = time.monotonic() - t
        assert np.abs(np.array(r.getActualQ()) - goal).max() < 1e-3
        # leading axis 0.4 rad at 1.0 rad/s, 1.4 rad/s^2: a 0.906 s triangle-free trapezoid
        assert 0.8 < took < 3.0
        assert c.moveJ(q0.tolist(), 1.0, 1.4)
        assert np.abs(np.array(r.getActualQ()) - q0).max() < 1e-3


def test_movel_moves_the_tcp_on_a_line(controller):
    with connected(controller) as (r, c):
        pose0 = np.array(r.getActualTCPPose())
        goal = pose0 + np.array([0.05, -0.04, -0.06, 0, 0, 0])
        assert c.moveL(goal.tolist(), 0.1, 0.5, True)      # async, so we can watch the path
        samples = []
        while not np.allclose(r.getActualTCPPose()[:3], goal[:3], atol=2e-4):
            samples.append(np.array(r.getActualTCPPose()[:3]))
            time.sleep(0.01)
            assert len(samples) < 1000, "moveL did not arrive"
        assert np.abs(np.array(r.getActualTCPPose()) - goal).max() < 1e-3
        u = (goal[:3] - pose0[:3]) / np.linalg.norm(goal[:3] - pose0[:3])
        off_line = [np.linalg.norm((p - pose0[:3]) - u * np.dot(p - pose0[:3], u)) for p in samples]
        assert max(off_line) < 1e-3                        # straight within 1 mm


def test_movej_outside_the_joint_limits_is_refused(controller):
    with connected(controller) as (r, c):
        q0 = np.array(r.getActualQ())
        bad = q0.copy()
        bad[2] = 3.5                                       # elbow limit is +-180 deg
        assert not c.moveJ(bad.tolist(), 1.0, 1.4)
        assert wait_for(lambda: not c.isProgramRunning(), 1.0)   # the program stops, like a fault
        assert np.abs(np.array(r.getActualQ()) - q0).max() < 1e-3
        assert c.reuploadScript() and wait_for(c.isProgramRunning, 5.0)
        assert c.moveJ(q0.tolist(), 1.0, 1.4)


def test_servoj_stream_tracks_the_joint_path(controller):
    """A smooth, curved 2 s joint path streamed with servoJ at 500 Hz (initPeriod/waitPeriod): the
    joint path the arm follows stays within 1 mrad of the planned path. Reported figures: the max
    distance of the reported actual q to the planned joint path, the max error against the plan
    sample at the best constant lag (timing included), the final error and the client's period."""
    with connected(controller) as (r, c):
        q0 = np.array(r.getActualQ())
        n = 1000
        s = np.linspace(0.0, 1.0, n + 1)[:, None]
        blend = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
        bump = np.sin(np.pi * s) ** 2
        plan = (q0 + blend * np.array([0.3, -0.2, 0.25, 0.0, -0.3, 0.4])
                + bump * np.array([0.0, 0.15, 0.0, 0.3, 0.1, 0.0]))
        actual, stamps = [], []
        for k in range(n + 1):
            t_start = c.initPeriod()
            assert c.servoJ(plan[k].tolist(), 0.5, 0.5, 0.002, 0.03, 2000.0)
            actual.append(r.getActualQ())
            stamps.append(time.monotonic())
            c.waitPeriod(t_start)
        for _ in range(150):                               # hold the goal while the arm settles
            t_start = c.initPeriod()
            c.servoJ(plan[-1].tolist(), 0.5, 0.5, 0.002, 0.03, 2000.0)
            c.waitPeriod(t_start)
        final = np.array(r.getActualQ())
        assert c.servoStop(2.0)
        actual = np.array(actual)
        path_err = joint_path_deviation(actual, plan)
        lag_err, lag = min((float(np.abs(actual[k:] - plan[:len(plan) - k]).max()), k) for k in range(10))
        final_err = float(np.abs(final - plan[-1]).max())
        period_ms = float(np.median(np.diff(stamps)) * 1e3)
        print(f"\nservoJ tracking: max distance to the planned joint path {path_err * 1e3:.3f} mrad; "
              f"max error vs the plan at the best lag ({lag} cycles) {lag_err * 1e3:.3f} mrad; final "
              f"error {final_err * 1e3:.4f} mrad; median client period {period_ms:.2f} ms")
        assert final_err < 1e-3
        assert path_err < 1e-3




def test_speed_slider_slows_motion(controller):
    with connected(controller) as (r, c):
        io = rtde_io.RTDEIOInterface(HOST)
        try:
            q0 = np.array(r.getActualQ())
            goal = q0 + 0.3
            times = {}
            for fraction in (1.0, 0.5):
                assert io.setSpeedSlider(fraction)
                assert wait_for(lambda: abs(r.getTargetSpeedFraction() - fraction) < 1e-9, 1.0)
                t = time.monotonic()
                assert c.moveJ(goal.tolist(), 1.0, 1.4)
                times[fraction] = time.monotonic() - t
                assert np.abs(np.array(r.getActualQ()) - goal).max() < 1e-3
                assert c.moveJ(q0.tolist(), 1.0, 1.4)
            assert times[0.5] > 1.6 * times[1.0]           # time-scaled by the slider (2x ideal)
        finally:
            io.setSpeedSlider(1.0)
            io.disconnect()


# ------------------------------------------------------------------------------------------ safety
def test_protective_stop_mid_move_holds_until_unlock_and_reupload(controller):
    with connected(controller) as (r, c):
        q0 = np.array(r.getActualQ())
        goal = q0 + np.array([0.8, 0, 0, 0, 0, 0])
        assert c.moveJ(goal.tolist(), 0.5, 1.0, True)       # asynchronous: returns at once
        time.sleep(0.4)
        c.triggerProtectiveStop()
        assert wait_for(r.isProtectiveStopped, 1.0)
        assert c.isJointsWithinSafetyLimits(q0.tolist()) is False   # refused: the robot is stopped
        assert r.getSafetyMode() == 3 and r.getSafetyStatusBits() & (1 << 2)
        assert "PROTECTIVE_STOP" in dashboard("safetymode")[1]
        assert program_ended(c)
        # PolyScope 5 pauses the program on a protective stop (it does not end it)
        assert r.getRuntimeState() == 4 and "PAUSED" in dashboard("programstate")[1]
        time.sleep(0.3)                                     # braked to rest short of the goal
        q_stop = np.array(r.getActualQ())
        assert np.abs(np.array(r.getActualQd())).max() < 1e-3
        assert 0.05 < q_stop[0] - q0[0] < 0.7
        # nothing moves while stopped: commands are refused
        assert not c.moveJ(q0.tolist(), 1.0, 1.4)
        time.sleep(0.1)
        assert np.abs(np.array(r.getActualQ()) - q_stop).max() < 1e-4
        # unlocking too early is refused, as PolyScope refuses it within its hold time
        reply = dashboard("unlock protective stop")[1]
        assert reply.startswith("Cannot unlock") or "releasing" in reply
        time.sleep(PSTOP_HOLD_S)
        assert "releasing" in dashboard("unlock protective stop")[1]
        assert wait_for(lambda: not r.isProtectiveStopped(), 1.0)
        # after the unlock the program is still paused: still nothing moves until a reupload
        assert not c.moveJ(q0.tolist(), 1.0, 1.4)
        assert np.abs(np.array(r.getActualQ()) - q_stop).max() < 1e-4
        assert c.reuploadScript() and wait_for(c.isProgramRunning, 5.0)
        assert c.moveJ(q0.tolist(), 1.0, 1.4)
        assert np.abs(np.array(r.getActualQ()) - q0).max() < 1e-3


def test_servoj_jump_beyond_the_speed_limit_is_a_protective_stop(controller):
    with connected(controller) as (r, c):
        q0 = np.array(r.getActualQ())
        jump = q0 + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5])   # 0.5 rad in 2 ms = 250 rad/s
        c.servoJ(jump.tolist(), 0.5, 0.5, 0.002, 0.1, 300.0)
        assert wait_for(r.isProtectiveStopped, 1.0)
        time.sleep(0.2)
        assert np.abs(np.array(r.getActualQ()) - q0).max() < 5e-3
        time.sleep(PSTOP_HOLD_S)
        recover(r, c)
        assert c.moveJ(q0.tolist(), 1.0, 1.4)


# ------------------------------------------------------------------------------------------ lifetime
def test_killed_controller_is_reported_and_reconnect_works(controller):
    proc = controller.ensure()
    r = rtde_receive.RTDEReceiveInterface(HOST)
    c = rtde_control.RTDEControlInterface(HOST, frequency=500.0, flags=FLAGS)
    try:
        q0 = np.array(r.getActualQ())
        assert c.moveJ((q0 + 0.6).tolist(), 0.4, 1.0, True)
        time.sleep(0.3)
        t = time.monotonic()
        proc.kill()                                          # SIGKILL mid-move: no goodbye
        assert wait_for(lambda: not r.isConnected() and not c.isConnected(), 5.0)
        print(f"\ndisconnection reported {time.monotonic() - t:.3f} s after the kill")
        controller.ensure()                                  # a fresh controller at home
        assert r.reconnect() and r.isConnected()
        assert c.reconnect() and c.isConnected()
        assert wait_for(c.isProgramRunning, 5.0)
        assert np.abs(np.array(r.getActualQ()) - HOME_Q).max() < 2e-3
        assert c.moveJ((HOME_Q + 0.1).tolist(), 1.0, 1.4)
        assert np.abs(np.array(r.getActualQ()) - (HOME_Q + 0.1)).max() < 1e-3
    finally:
        _close_control(c)
        r.disconnect()


def test_orderly_shutdown_releases_a_blocked_movej(controller):
    import threading

    proc = controller.ensure()
    with connected(controller) as (r, c):
        q0 = np.array(r.getActualQ())
        result = {}
        worker = threading.Thread(target=lambda: result.setdefault("ok", c.moveJ((q0 + 0.8).tolist(), 0.3, 1.0)))
        worker.start()
        time.sleep(0.4)
        proc.stop()                                          # SIGTERM
        worker.join(10.0)
        assert not worker.is_alive() and result["ok"] is False
        assert wait_for(lambda: not r.isConnected(), 5.0)


def test_controller_exits_when_idle_and_when_its_parent_dies(controller):
    controller.stop()                                        # frees the fixed ports
    idle = launch(HOST, idle_timeout_s=1.0)
    try:
        assert idle.proc.wait(timeout=15) == 0
        assert any("idle" in line for line in idle.stdout_lines)
    finally:
        idle.stop()
    timing = idle.timing()                                   # its loop's punctuality, printed as it exited
    assert timing is not None and timing["period_s"] == 0.002
    assert timing["cycles"] > 0 and 0 <= timing["very_late"] <= timing["late"] <= timing["cycles"]
    # a parent that launches the controller and dies without stopping it
    code = ("import sys, os; sys.path.insert(0, %r); from sim.ur_controller import launch; "
            "p = launch(idle_timeout_s=600); print(p.pid, p.log_path, flush=True); os._exit(0)"
            % os.getcwd())
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    pid, log_path = out.stdout.split()[-2:]
    assert wait_for(lambda: not _pid_alive(int(pid)), 10.0), "the orphaned controller is still running"
    os.unlink(log_path)


def test_loop_timing_counts_late_and_very_late_cycles():
    timing = LoopTiming(0.002)
    for lateness in (-0.001, 0.0, 0.0019, 0.0021, 0.0059, 0.0061, 0.012):
        timing.record(lateness)
    assert (timing.cycles, timing.late, timing.very_late) == (7, 4, 2)
    assert timing.worst_s == 0.012
    assert "4 of 7 control cycles" in timing.describe() and "12.0 ms" in timing.describe()
    assert describe_timing(timing.to_dict()) == timing.describe()          # read back from the TIMING line
    assert "no timing" in describe_timing(None)


def _pid_alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_dashboard_fault_injection_is_a_protective_stop(controller):
    with connected(controller) as (r, c):
        assert dashboard("sim protective stop injected by the test")[1].startswith("Protective stop")
        assert wait_for(r.isProtectiveStopped, 1.0)
        assert "injected by the test" in dashboard("sim fault")[1]
        assert program_ended(c)
        time.sleep(PSTOP_HOLD_S)
        recover(r, c)
        assert c.moveJ(HOME_Q.tolist(), 1.0, 1.4)


def test_protective_stop_pauses_the_program_and_play_resumes_it(controller):
    """PolyScope 5: a protective stop pauses the program; after the unlock, `play` resumes the same
    program (no re-upload), while `play` during the stop is refused."""
    with connected(controller) as (r, c):
        assert dashboard("sim protective stop paused by the test")[1].startswith("Protective stop")
        assert wait_for(r.isProtectiveStopped, 1.0)
        assert r.getRuntimeState() == 4 and program_ended(c)
        assert dashboard("play")[1].startswith("Failed")             # refused while stopped
        time.sleep(PSTOP_HOLD_S)
        assert "releasing" in dashboard("unlock protective stop")[1]
        assert wait_for(lambda: not r.isProtectiveStopped(), 1.0)
        assert dashboard("play")[1] == "Starting program\n"
        assert wait_for(c.isProgramRunning, 2.0)
        assert c.moveJ(HOME_Q.tolist(), 1.0, 1.4)
        assert np.abs(np.array(r.getActualQ()) - HOME_Q).max() < 1e-3
