"""Limit violations counted on the motion the arm made (motion/executed.py): each bound on each side
of its tolerance on synthetic measured trajectories, repeated and missing samples, and the measured
joints of the real SimArm (a full-speed plan: none; a drive that overspeeds one joint: caught on
that joint) and of UrRtdeArm against the loopback controller, and the cell's count of a faulted
move."""
from __future__ import annotations

import numpy as np
import pytest

from motion import ArmModel
from motion.arm import ArmFault
from motion.checks import CellGeometry, check_limits
from motion.executed import (ACCEL_STRIDE_S, ACCEL_TOL, POSITION_TOL_RAD, VELOCITY_TOL, WORKSPACE_TOL_M,
                             MeasuredMotion, executed_violations)
from motion.trajectory import JointLimits, TrajectoryPlanner
from motion.transforms import make_T
from sim.layout import HOME_Q
from sim.sim_arm import SimArm
from sim.world import WorldSpec, build_world

TCP = make_T(p=(0.0, 0.0, 0.12))
MODEL = ArmModel.from_name("ur5e", T_flange_tcp=TCP)
LIM = JointLimits.from_spec(MODEL.spec)
DT = 0.002


def _motion(q: np.ndarray) -> MeasuredMotion:
    """q (N, 6) sampled every DT from t = 0."""
    return MeasuredMotion(np.arange(len(q)) * DT, q)


def _ramp(joint: int, velocity: float, n: int = 50) -> MeasuredMotion:
    """Joint `joint` (0-based) at constant `velocity` rad/s from HOME_Q, the others still."""
    q = np.tile(HOME_Q, (n, 1))
    q[:, joint] += velocity * np.arange(n) * DT
    return _motion(q)


def _held(joint: int, value: float, n: int = 10) -> MeasuredMotion:
    q = np.tile(HOME_Q, (n, 1))
    q[:, joint] = value
    return _motion(q)


def _counts(v) -> tuple[int, int, int, int]:
    return v.position, v.velocity, v.acceleration, v.workspace


# --- synthetic trajectories -------------------------------------------------------------------
def test_still_and_in_limit_motion_counts_nothing():
    found = executed_violations(_ramp(0, 0.9 * LIM.qd_max[0]), LIM)
    assert _counts(found) == (0, 0, 0, 0) and found.total == 0 and found.first == ()


@pytest.mark.parametrize("bound", ["upper", "lower"])
def test_position_each_bound_just_inside_is_accepted_and_just_outside_counted(bound):
    j = 1                                                     # q2
    limit = LIM.q_max[j] if bound == "upper" else LIM.q_min[j]
    out = 1.0 if bound == "upper" else -1.0
    inside = executed_violations(_held(j, limit + out * 0.9 * POSITION_TOL_RAD), LIM)
    assert inside.total == 0
    found = executed_violations(_held(j, limit + out * 1.1 * POSITION_TOL_RAD), LIM)
    assert _counts(found) == (10, 0, 0, 0)
    first = found.first_of("position")
    assert (first.joint, first.axis, first.t_s, first.bound) == (2, None, 0.0, limit)
    assert first.value == pytest.approx(limit + out * 1.1 * POSITION_TOL_RAD, abs=1e-12)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_velocity_of_one_joint_just_inside_is_accepted_and_just_outside_counted(sign):
    j = 2                                                     # q3
    assert executed_violations(_ramp(j, sign * (1 + 0.9 * VELOCITY_TOL) * LIM.qd_max[j]), LIM).total == 0
    found = executed_violations(_ramp(j, sign * (1 + 1.1 * VELOCITY_TOL) * LIM.qd_max[j]), LIM)
    assert _counts(found) == (0, 49, 0, 0)                    # every one of the 49 differences
    first = found.first_of("velocity")
    assert (first.joint, first.t_s, first.bound) == (3, pytest.approx(DT), sign * LIM.qd_max[j])
    assert first.value == pytest.approx(sign * (1 + 1.1 * VELOCITY_TOL) * LIM.qd_max[j], rel=1e-9)
    assert found.first == (first,)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_acceleration_of_one_joint_just_inside_is_accepted_and_just_outside_counted(sign):
    j = 4                                                     # q5
    n = 100
    t = np.arange(n) * DT

    def accelerating(a: float) -> MeasuredMotion:
        q = np.tile(HOME_Q, (n, 1))
        q[:, j] += 0.5 * a * t ** 2                           # exact for the second difference
        return _motion(q)

    assert executed_violations(accelerating(sign * (1 + 0.9 * ACCEL_TOL) * LIM.qdd_max[j]), LIM).total == 0
    found = executed_violations(accelerating(sign * (1 + 1.1 * ACCEL_TOL) * LIM.qdd_max[j]), LIM)
    stride = round(ACCEL_STRIDE_S / DT)
    assert _counts(found) == (0, 0, n - 2 * stride, 0)        # every estimate; the speed stays in limits
    first = found.first_of("acceleration")
    assert (first.joint, first.t_s, first.bound) == (5, pytest.approx(stride * DT), sign * LIM.qdd_max[j])
    assert first.value == pytest.approx(sign * (1 + 1.1 * ACCEL_TOL) * LIM.qdd_max[j], rel=1e-6)


def test_acceleration_is_estimated_over_the_stride_so_encoder_noise_counts_nothing():
    rng = np.random.default_rng(3)
    noisy = _ramp(0, 0.5, n=2000)
    noisy = MeasuredMotion(noisy.t_s, noisy.q_rad + rng.normal(0.0, 1e-5, noisy.q_rad.shape))
    assert executed_violations(noisy, LIM).total == 0
    one_period = np.abs(np.diff(noisy.q_rad, 2, axis=0)).max() / DT ** 2
    assert one_period > LIM.qdd_max.max()                    # what a one-period difference would count


@pytest.mark.parametrize("axis, side", [(0, "max"), (2, "max"), (2, "min")])
def test_workspace_each_face_just_inside_is_accepted_and_just_outside_counted(axis, side):
    q = np.tile(HOME_Q, (5, 1))
    p = MODEL.fk_tcp(HOME_Q)[:3, 3]

    def box(beyond: float) -> CellGeometry:
        lo, hi = p - 0.2, p + 0.2
        if side == "max":
            hi[axis] = p[axis] - beyond                       # the TCP is `beyond` m past this face
        else:
            lo[axis] = p[axis] + beyond
        return CellGeometry(workspace_min=tuple(lo), workspace_max=tuple(hi))

    inside = executed_violations(_motion(q), LIM, workspace=box(0.9 * WORKSPACE_TOL_M), model=MODEL)
    assert inside.total == 0
    geometry = box(1.1 * WORKSPACE_TOL_M)
    found = executed_violations(_motion(q), LIM, workspace=geometry, model=MODEL)
    assert _counts(found) == (0, 0, 0, 5)
    first = found.first_of("workspace")
    face = (geometry.workspace_max if side == "max" else geometry.workspace_min)[axis]
    assert (first.joint, first.axis, first.t_s, first.bound, first.value) == (None, "xyz"[axis], 0.0, face,
                                                                              pytest.approx(p[axis], abs=1e-12))
    assert executed_violations(_motion(q), LIM).workspace == 0    # no geometry: not checked


def test_a_repeated_package_is_dropped_and_a_missed_period_widens_one_difference():
    v = 0.9 * LIM.qd_max[0]
    t = np.array([0.0, 1, 1, 2, 4, 5]) * DT                  # package 1 read twice, package 3 missed
    q = np.tile(HOME_Q, (6, 1))
    q[:, 0] += v * t
    assert executed_violations(MeasuredMotion(t, q), LIM).total == 0
    # the q of t = 2 DT paired with the time of the package before it (the receive buffer changed
    # between the two getters): twice the speed, what the driver's double read of the time refuses
    mismatched = MeasuredMotion(np.array([0.0, 1, 4]) * DT, q[[0, 3, 4]])
    assert executed_violations(mismatched, LIM).velocity == 1


def test_non_finite_samples_count_and_a_half_given_workspace_is_refused():
    q = np.tile(HOME_Q, (4, 1))
    q[2, 5] = np.nan
    found = executed_violations(_motion(q), LIM)
    assert found.position == 1 and found.first_of("position").joint == 6
    assert found.first_of("position").t_s == pytest.approx(2 * DT)
    with pytest.raises(ValueError, match="both"):
        executed_violations(_motion(q), LIM, workspace=CellGeometry())


def test_an_empty_or_single_sample_motion_counts_nothing():
    assert executed_violations(MeasuredMotion.from_samples([], []), LIM).total == 0
    assert executed_violations(MeasuredMotion.from_samples([0.0], [HOME_Q]), LIM).total == 0


# --- the simulated arm ------------------------------------------------------------------------
@pytest.fixture
def arm():
    world = build_world(WorldSpec(resolution=(320, 180), T_flange_tcp=TCP))
    world.set_arm_q(HOME_Q)
    a = SimArm(world, MODEL)
    a.connect()
    yield a
    a.close()
    world.close()


def _peak_ratios(m: MeasuredMotion) -> tuple[np.ndarray, np.ndarray]:
    """Per joint: peak |velocity| / qd_max and peak |acceleration| / qdd_max of the measured
    motion (uniform samples; acceleration over a 20 ms stride), recomputed here."""
    dt = np.diff(m.t_s)
    assert np.allclose(dt, DT)
    v = np.abs(np.diff(m.q_rad, axis=0)) / DT
    w = 10
    a = np.abs(m.q_rad[2 * w:] - 2 * m.q_rad[w:-w] + m.q_rad[:-2 * w]) / (w * DT) ** 2
    return v.max(axis=0) / LIM.qd_max, a.max(axis=0) / LIM.qdd_max


def test_sim_arm_full_speed_plan_measures_no_violation(arm):
    goal = HOME_Q + np.array([2.5, -0.8, 1.0, 2.0, -2.5, 3.0])
    plan = TrajectoryPlanner(MODEL).joint(HOME_Q, goal, speed_fraction=1.0)
    assert np.abs(plan.qd / LIM.qd_max).max() > 0.99 and np.abs(plan.qdd / LIM.qdd_max).max() > 0.99
    report = arm.execute(plan)
    m = report.measured
    assert len(m) == 1 + len(plan) + 10                       # at rest, every setpoint, the settling
    np.testing.assert_allclose(m.q_rad[0], HOME_Q, atol=1e-9)
    np.testing.assert_allclose(m.q_rad[-1], goal, atol=1e-4)
    v, a = _peak_ratios(m)
    print(f"\nmeasured peak velocity / qd_max {v.max():.4f}, acceleration / qdd_max {a.max():.4f}")
    assert v.max() < 1.005 and a.max() < 1.03                 # the margins VELOCITY_TOL / ACCEL_TOL cover
    found = executed_violations(m, LIM, workspace=CellGeometry(workspace_min=(-1.5, -1.5, -1.5),
                                                               workspace_max=(1.5, 1.5, 1.5)), model=MODEL)
    assert found.total == 0


def test_sim_arm_overspeeding_drive_is_caught_on_its_joint_although_the_plan_was_fine(arm):
    goal = HOME_Q + np.array([1.0, 0.0, 0.0, 3.0, 0.0, 0.0])
    plan = TrajectoryPlanner(MODEL).joint(HOME_Q, goal, speed_fraction=1.0)
    check_limits(plan, LIM)                                   # the plan is within every limit
    j = 3                                                     # q4, which cruises at its speed limit
    cruise = int(np.argmax(np.abs(plan.qd[:, j]) >= 0.99 * LIM.qd_max[j]))
    assert cruise > 0
    t_inject = float(plan.t[cruise])
    arm.inject_overspeed(j, 1.1, from_plan_time_s=t_inject)
    with pytest.raises(ArmFault, match="following error") as err:   # the drive's error grows until it faults
        arm.execute(plan)
    m = err.value.measured
    assert m is not None and m.t_s[-1] < plan.duration
    v, _ = _peak_ratios(m)
    assert v[j] > 1 + 2 * VELOCITY_TOL and np.all(np.delete(v, j) < 1.005)   # only q4 ran too fast
    found = executed_violations(m, LIM)
    assert found.position == 0 and found.velocity > 20
    first = found.first_of("velocity")
    assert first.joint == j + 1 and first.t_s >= t_inject and first.value > (1 + VELOCITY_TOL) * LIM.qd_max[j]
    assert {f.joint for f in found.first} == {j + 1}


def test_sim_arm_protective_stop_records_up_to_the_stop_and_counts_nothing(arm):
    plan = TrajectoryPlanner(MODEL).joint(HOME_Q, HOME_Q + np.array([1.0, -0.5, 0.5, 0.0, 0.0, 0.0]), 1.0)
    arm.inject_protective_stop(at_plan_time_s=plan.duration / 2)
    with pytest.raises(Exception) as err:
        arm.execute(plan)
    m = err.value.measured
    assert m.t_s[-1] == pytest.approx(plan.duration / 2, abs=2 * DT)   # not the braking after it
    assert executed_violations(m, LIM).total == 0


# --- UrRtdeArm on the loopback controller ---------------------------------------------------
LOOPBACK_HOST = "127.0.0.73"       # a loopback address of its own: no clash with a controller on 127.0.0.1


def test_ur_rtde_arm_records_actual_q_on_the_controller_clock():
    pytest.importorskip("rtde_control")
    import loopback_helpers as loopback
    from motion.ur_rtde_arm import SERVO_PERIODS, UrRtdeArm
    from sim.ur_controller import launch

    speed = 0.5
    with loopback.hang_guard(55.0):
        proc = launch(LOOPBACK_HOST, idle_timeout_s=60.0)
        try:
            with loopback.controller_log_on_failure(proc), UrRtdeArm(LOOPBACK_HOST, MODEL) as ur:
                q0 = ur.q()
                goal = q0 + np.array([0.6, -0.4, 0.5, 0.4, -0.6, 0.8])
                plan = TrajectoryPlanner(MODEL).joint(q0, goal, speed_fraction=speed)
                report = ur.execute(plan)
        finally:
            proc.stop()
    m = report.measured
    span = SERVO_PERIODS * DT                                 # one streamed setpoint's servoJ time
    assert np.all(np.diff(m.t_s) > 0) and m.t_s[0] == 0.0
    # the stream, then the settling; the last spans of the plan's ramp-down lie inside the final
    # tolerance, so the settling may end up to two spans before the plan's duration
    assert plan.duration - 2 * span <= m.t_s[-1] < plan.duration + 1.5
    assert len(m) > 0.25 * plan.duration / DT                 # the periods the loop kept up with (66-85 % here)
    np.testing.assert_allclose(m.q_rad[-1], goal, atol=1e-3)
    found = executed_violations(m, LIM)
    # the host's streaming stalls stop and restart the loopback arm at times (the controller queues
    # every setpoint and holds the last one when the queue runs dry): acceleration is printed
    assert found.position == found.velocity == 0
    steps = np.diff(m.t_s)
    v = np.abs(np.diff(m.q_rad, axis=0)) / steps[:, None]
    # a setpoint skipped along the plan (two within one span: the controller keeps the newest)
    # would move the arm twice the plan's speed for a span
    assert (v / LIM.qd_max).max() < 1.2 * np.abs(plan.qd / LIM.qd_max).max()
    print(f"\nloopback: {len(m)} samples over {m.t_s[-1]:.3f} s (median step {np.median(steps) * 1e3:.2f} ms); "
          f"peak velocity / qd_max {(v / LIM.qd_max).max():.4f} (plan {np.abs(plan.qd / LIM.qd_max).max():.4f}); "
          f"{found}")


# --- the cell's count -------------------------------------------------------------------------
def test_the_cell_counts_the_measured_motion_of_a_faulted_move(tmp_path):
    """A joint that seizes mid-move stops dead: far harder than its acceleration limit. The cell
    counts that from the fault's measured joints (the plan was fine) and logs the first one."""
    from cell.config import CellConfig
    from cell.cycle import CellRunner
    from cell.records import RunRecorder, new_run_dir
    from cell.sim_cell import build_sim_scene, sim_devices
    from cell.sim_enroll import enroll_from_simulation
    from sim.d455 import TRUE_T_FLANGE_CAM

    config = CellConfig(min_posterior=0.5)
    recognizer = enroll_from_simulation(tmp_path / "inventory", ("nut_g", "screw_e"), views=2, seed=3)
    scene = build_sim_scene(["nut_g"], 7, config)
    devices, arm, _ = sim_devices(scene, config, recognizer, TRUE_T_FLANGE_CAM, seed=7)
    log: list[str] = []
    runner = CellRunner(devices, config, RunRecorder(new_run_dir(tmp_path, "test")), max_cycles=1, log=log.append)
    arm.inject_frozen_joint(2, from_plan_time_s=1.0)          # q3 near its peak speed of the hover move
    summary = runner.run()
    assert summary["faults"] and "following error" in summary["faults"][0]["why"]
    assert summary["limit_violations"] > 0
    assert summary["limit_violations_by_kind"] == {"position": 0, "velocity": 0, "workspace": 0,
                                                   "acceleration": summary["limit_violations"]}
    counted = [m for m in log if m.startswith("executed motion outside the limits")]
    assert counted and "acceleration: q3 = " in counted[0]
