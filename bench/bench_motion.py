"""Motion planning timings and plan durations against ruckig's time-optimal durations.

    python bench/bench_motion.py            # ~30 s on one core
    python bench/bench_motion.py --arm ur10e --runs 50 --seed 1

Prints: ruckig calculate time per joint segment and per sampled segment, IK solve time
(closed form + polish, and all branches), the full cycle plan (home -> above -> approach ->
retreat -> drop -> home) compute and check time (medians over runs), and each cycle segment's
duration against ruckig's continuous time-optimal duration for the same joint end points and
limits (1.00 for joint segments up to one control period; the straight lines cost more).
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from motion import ArmModel, PlanChecker, TrajectoryPlanner, cycle_goals
from motion.transforms import make_T, rot_x


def _median_us(fn, runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arm", default="ur5e")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--speed", type=float, default=1.0, help="global speed fraction")
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    model = ArmModel.from_name(a.arm, T_flange_tcp=make_T(p=[0.0, 0.0, 0.05]))
    planner = TrajectoryPlanner(model)
    spec, lim = model.spec, planner.limits.scaled(a.speed)

    pairs = rng.uniform(spec.q_min, spec.q_max, size=(a.runs, 2, 6))
    it = iter(np.tile(pairs, (3, 1, 1)))

    def one_calc():
        q0, q1 = next(it)
        planner._ruckig(planner._otg6, q0, q1, lim.qd_max, lim.qdd_max, lim.qddd_max,
                        lim.q_min, lim.q_max, discrete=True)

    rows = [("ruckig calculate, 6-DoF joint segment", _median_us(one_calc, a.runs), "us")]
    it = iter(np.tile(pairs, (3, 1, 1)))
    rows.append(("joint segment planned + sampled @2 ms",
                 _median_us(lambda: planner.joint(*next(it), a.speed), a.runs) / 1e3, "ms"))

    qs = rng.uniform(spec.q_min, spec.q_max, size=(max(a.runs, 200), 6))
    poses = iter([model.fk_tcp(q) for q in qs] * 3)
    near = iter(list(rng.uniform(spec.q_min, spec.q_max, size=(len(qs), 6))) * 3)
    rows.append(("IK (closed form + polish, nearest)",
                 _median_us(lambda: model.ik_tcp(next(poses), next(near)), len(qs)), "us"))
    poses = iter([model.fk(q) for q in qs] * 3)
    rows.append(("IK, all analytic branches", _median_us(lambda: model.ik_all(next(poses)), len(qs)),
                 "us"))

    q_home = np.array([0.0, -1.571, 1.571, -1.571, -1.571, 0.0])
    T_hover = make_T(rot_x(np.pi), [0.45, 0.15, 0.06])
    T_drop = make_T(rot_x(np.pi), [0.0, -0.45, 0.25])
    goals = cycle_goals(q_home, T_hover, 0.08, T_drop)
    cycle_runs = max(3, a.runs // 4)
    plan = planner.plan(q_home, goals, a.speed)
    rows.append(("full cycle plan (5 segments)",
                 _median_us(lambda: planner.plan(q_home, goals, a.speed), cycle_runs) / 1e3, "ms"))
    checker = PlanChecker(model)
    rows.append((f"full cycle check ({len(plan)} samples)",
                 _median_us(lambda: checker.check(plan), cycle_runs) / 1e3, "ms"))

    print(f"motion benchmark: {a.arm}, speed fraction {a.speed}, seed {a.seed}, medians over "
          f"{a.runs} runs ({cycle_runs} for the cycle)\n")
    print(f"{'what':<44}{'median':>10}  unit")
    for name, value, unit in rows:
        print(f"{name:<44}{value:>10.1f}  {unit}")

    print(f"\ncycle plan: duration against ruckig's time-optimal joint-space duration")
    print(f"{'segment':<12}{'kind':<8}{'duration s':>11}{'optimal s':>11}{'ratio':>8}")
    for s in plan.segments:
        ratio = s.duration / s.optimal_duration if s.optimal_duration > 0 else float("nan")
        print(f"{s.label:<12}{s.kind:<8}{s.duration:>11.3f}{s.optimal_duration:>11.3f}{ratio:>8.2f}")
    print(f"{'total':<20}{plan.duration:>11.3f}{plan.optimal_duration:>11.3f}"
          f"{plan.duration / plan.optimal_duration:>8.2f}")
    ratios = []
    it = iter(pairs)
    for q0, q1 in it:
        p = planner.joint(q0, q1, a.speed)
        ratios.append(p.duration / p.segments[0].optimal_duration)
    print(f"\n{len(ratios)} random joint segments: duration / optimal median "
          f"{np.median(ratios):.4f}, max {np.max(ratios):.4f} (rounding up to whole 2 ms periods)")


if __name__ == "__main__":
    main()
