"""What the tool-speed bound (issue 13, defect 10) costs: cycle plan durations and check time.

    python bench/bench_tool_speed.py                 # the default cell (UR5e, speed_fraction 0.5)
    python bench/bench_tool_speed.py --limit-mm-s 500 --speed 1.0

Plans the cell's cycle (home -> above the part -> approach -> retreat -> drop -> home) to a few
part positions on the table with the plain TrajectoryPlanner and with the ToolSpeedPlanner the cell
uses, both checked by the cell's PlanChecker (config's camera mount, tool points), and prints per
segment: duration (s) and the fastest tool point's peak speed (mm/s) for each; then the median
time (ms) of one check with and without the tool-speed part. Part positions are fixed (no seeds).
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from cell.config import CellConfig
from cell.safety import cell_planner, plan_checker, planning_model
from motion.checks import PlanChecker
from motion.trajectory import TrajectoryPlanner, cycle_goals
from motion.transforms import make_T, rot_x

PARTS_XY = ((0.45, -0.35), (0.25, -0.55), (-0.30, -0.50), (0.05, -0.70))   # m, base frame, on the table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--limit-mm-s", type=float, default=250.0, help="tool speed bound (mm/s)")
    ap.add_argument("--speed", type=float, default=None, help="speed fraction (default: the config's 0.5)")
    ap.add_argument("--runs", type=int, default=5)
    a = ap.parse_args()
    cfg = CellConfig()
    cfg = dataclasses.replace(cfg, max_tool_speed_mps=a.limit_mm_s / 1000,
                              speed_fraction=cfg.speed_fraction if a.speed is None else a.speed)
    model = planning_model(cfg)
    checker = plan_checker(cfg, model, cfg.camera_mount_design)
    unbounded = PlanChecker(model, dataclasses.replace(checker.cell, max_tool_speed_mps=None))
    plain, bounded = TrajectoryPlanner(model, dt=1 / cfg.control_frequency_hz), cell_planner(cfg, model, checker)
    T_drop = model.fk_tcp(cfg.drop_q)
    print(f"UR5e, speed_fraction {cfg.speed_fraction}, tool speed limit {a.limit_mm_s:.0f} mm/s")
    print(f"{'part (m)':>14s} {'segment':>10s} {'plain s':>8s} {'peak mm/s':>9s} {'bounded s':>9s} {'peak mm/s':>9s}")
    totals = [0.0, 0.0]
    check_ms = {"with tool speed": [], "without": []}
    for x, y in PARTS_XY:
        goals = cycle_goals(cfg.home_q, make_T(rot_x(np.pi), [x, y, 0.08]), cfg.approach_m, T_drop)
        p0 = plain.plan(cfg.home_q, goals, cfg.speed_fraction)
        p1 = bounded.plan(cfg.home_q, goals, cfg.speed_fraction)
        v0, v1 = checker.tool_speeds(p0).max(axis=1), checker.tool_speeds(p1).max(axis=1)
        for s0, s1 in zip(p0.segments, p1.segments):
            print(f"{f'({x:+.2f},{y:+.2f})':>14s} {s0.label:>10s} {s0.duration:8.2f} {v0[s0.start:s0.stop + 1].max() * 1e3:9.0f} "
                  f"{s1.duration:9.2f} {v1[s1.start:s1.stop + 1].max() * 1e3:9.0f}")
        checker.check(p1)
        totals[0] += p0.duration
        totals[1] += p1.duration
        for name, ch in (("with tool speed", checker), ("without", unbounded)):
            for _ in range(a.runs):
                t0 = time.perf_counter()
                ch.check(p1)
                check_ms[name].append((time.perf_counter() - t0) * 1e3)
    print(f"total cycle time over {len(PARTS_XY)} parts: plain {totals[0]:.1f} s, bounded {totals[1]:.1f} s "
          f"(x{totals[1] / totals[0]:.2f})")
    for name, ms in check_ms.items():
        print(f"PlanChecker.check of a bounded cycle plan, {name}: median {np.median(ms):.1f} ms")


if __name__ == "__main__":
    main()
