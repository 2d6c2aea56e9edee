"""The controller's joint reference generators (sim/ur_controller/motions.py), in process."""
from __future__ import annotations

import numpy as np
import pytest

from motion import load_arm_spec
from sim.ur_controller.motions import (Chain, JointMove, MotionFault, Servo, Speed, Stop, trapezoid_position,
                                       trapezoid_times)

QD_MAX = load_arm_spec("ur5e").qd_max
DT = 0.002


def run(motion, q0, steps):
    q, qd, out = np.array(q0, float), np.zeros(6), []
    for _ in range(steps):
        q_new = motion.step(DT, q, qd)
        qd = (q_new - q) / DT
        q = q_new
        out.append(q.copy())
    return np.array(out)


def test_trapezoid_matches_closed_form():
    t_acc, t_total = trapezoid_times(1.0, 1.0, 2.0)            # 0.5 s ramps, 0.5 s cruise
    assert t_acc == pytest.approx(0.5) and t_total == pytest.approx(1.5)
    assert trapezoid_position(0.5, 1.0, 1.0, 2.0, t_acc, t_total) == pytest.approx(0.25)
    assert trapezoid_position(t_total, 1.0, 1.0, 2.0, t_acc, t_total) == 1.0
    t_acc, t_total = trapezoid_times(0.1, 1.0, 2.0)            # triangle: never reaches v
    assert t_total == pytest.approx(2 * np.sqrt(0.05))


def test_jointmove_is_synchronised_and_respects_the_speed_limit():
    q0, q1 = np.zeros(6), np.array([2.0, -1.0, 0.5, 0.0, 0.0, 0.0])
    move = JointMove(q0, q1, v=10.0, a=5.0, qd_max=QD_MAX)     # asks for more than 180 deg/s
    assert move.v == pytest.approx(QD_MAX[0])
    path = run(move, q0, int(move.duration / DT) + 2)
    assert move.done and np.allclose(path[-1], q1)
    speed = np.abs(np.diff(path, axis=0)) / DT
    assert speed.max() <= QD_MAX.max() * 1.001
    frac = (path - q0) / (q1 - q0 + 1e-30)
    assert np.allclose(frac[:, 0], frac[:, 1]) and np.allclose(frac[:, 0], frac[:, 2])   # straight in joint space


def test_servo_follows_queued_setpoints_in_order_and_refuses_jumps():
    q0 = np.zeros(6)
    servo = Servo(q0, QD_MAX)
    targets = [q0 + 0.001 * (k + 1) for k in range(20)]
    for t in targets:                                         # a burst, as after a host stall
        servo.set_target(t, 0.002, 0.03, 2000.0)
    path = run(servo, q0, 40)
    assert np.allclose(path[-1], targets[-1], atol=1e-9)
    assert np.all(np.diff(path[:, 0]) >= -1e-12)              # never skips back or overshoots
    with pytest.raises(MotionFault) as err:
        servo.set_target(targets[-1] + 0.5, 0.002, 0.03, 2000.0)
    assert err.value.protective and "servoJ" in str(err.value)


def test_servo_runs_a_setpoint_again_for_its_time_when_none_newer_came():
    """ur-rtde's script loops servoj(target, t): a setpoint of t = 8 ms that ran out with none
    newer runs again for 8 ms, so one arriving 2 ms late is taken at the next 8 ms take, not at
    once (the controller takes setpoints on a fixed grid of their time)."""
    q0 = np.zeros(6)
    servo = Servo(q0, QD_MAX)
    servo.set_target(q0 + 0.004, 0.008, 0.0, 2000.0)          # lookahead 0: no smoothing
    first = run(servo, q0, 5)                                  # 4 ticks to it; the 5th runs it again
    np.testing.assert_allclose(first[3:], np.tile(q0 + 0.004, (2, 1)), atol=1e-12)
    servo.set_target(q0 + 0.008, 0.008, 0.0, 2000.0)           # 2 ms after the take it was due at
    later = run(servo, first[-1], 8)
    np.testing.assert_allclose(later[:3], np.tile(q0 + 0.004, (3, 1)), atol=1e-12)   # held to the next take
    np.testing.assert_allclose(later[3:7, 0], 0.004 + 0.001 * np.arange(1, 5), atol=1e-12)


def test_the_controller_loop_keeps_real_time_and_resyncs_only_after_a_long_stall():
    """The client's servoJ slots assume the controller's clock keeps real time (a real one does):
    a few late ticks are caught up, also while servoJ streams; only a stall beyond
    MAX_CATCH_UP_S drops ticks."""
    from sim.ur_controller.controller import MAX_CATCH_UP_S, pace_action
    assert pace_action(0.001) == "sleep"
    assert pace_action(-0.001) == pace_action(-3 * DT) == "catch up"
    assert pace_action(-MAX_CATCH_UP_S - DT) == "resync"


def test_speed_ramps_and_expires_and_stop_decelerates():
    speed = Speed(np.zeros(6), np.zeros(6), QD_MAX)
    speed.set_target(np.full(6, 0.5), a=1.0, time_s=1.0)
    run(speed, np.zeros(6), 300)                              # 0.6 s: ramped (0.5 s) to 0.5 rad/s
    assert speed.v == pytest.approx(np.full(6, 0.5))
    run(speed, speed.q, 500)                                  # expired at 1 s: decelerated to rest
    assert np.abs(speed.v).max() == 0.0
    with pytest.raises(MotionFault):
        speed.set_target(np.full(6, 10.0), a=1.0, time_s=0.0)
    stop = Stop(np.zeros(6), np.full(6, 1.0), decel=10.0)
    path = run(stop, np.zeros(6), 60)
    assert stop.done and path[-1][0] == pytest.approx(0.05, abs=2e-3)   # v^2 / 2a


def test_chain_builds_later_parts_from_where_the_arm_stands():
    stop = Stop(np.zeros(6), np.full(6, 1.0), decel=10.0)
    chain = Chain(stop, lambda q: JointMove(q, np.zeros(6), 1.0, 2.0, QD_MAX))
    path = run(chain, np.zeros(6), 1000)
    assert chain.done and np.allclose(path[-1], 0.0, atol=1e-12)
