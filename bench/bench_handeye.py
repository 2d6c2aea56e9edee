"""Hand-eye accuracy against the number of poses and the rotation spread, refined vs closed form.

Synthetic views of the reference scene (calib.synthetic.reference_scene: D455-like 1280 x 720
camera, 7 x 5 x 30 mm board) in one of two noise regimes (`--regime`):
  hardware: 0.25 px corner noise, 0.01 deg / 0.05 mm flange-pose noise (pessimistic);
  sim:      0.045 px and 8e-5 deg / 1 um, the simulated cell's measured corner noise and its
            flange poses averaged over 50 reads at rest (calib.routine.FlangeSampling).
For every (poses, spread) cell, `--runs` data sets; prints the medians as a table, writes
handeye_bench_<regime>.json and .png to OUT (default /tmp). The end-to-end rendered cell is
bench/bench_handeye_sim.py.

    python bench/bench_handeye.py [--regime hardware|sim] [--out DIR] [--runs 8] [--seed 0]

"closed form" is the smallest error over the five OpenCV methods per metric, with ground
truth (an upper bound on what any choice among them achieves); "picked" is the method the
solver picks by consistency, as the refinement's starting point.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from calib.errors import DegenerateData
from calib.handeye import solve_hand_eye
from calib.poses import ViewpointOptions, sample_viewpoints
from calib.report import point_error_mm, transform_error
from calib.synthetic import reference_scene, synthesize_dataset

SPREADS = {
    "small": ViewpointOptions(tilt_min_deg=3.0, tilt_max_deg=10.0, roll_spread_deg=10.0),
    "medium": ViewpointOptions(tilt_min_deg=8.0, tilt_max_deg=22.0, roll_spread_deg=35.0),
    "large": ViewpointOptions(),     # the generator's default: tilt 15-40 deg, roll +-70 deg
}
POSE_COUNTS = (5, 10, 15, 25)
REGIMES = {   # corner noise (px), flange rotation noise (deg per axis), flange translation noise (m)
    "hardware": (0.25, 0.01, 5e-5),
    "sim": (0.045, 8e-5, 1e-6),
}


def run_cell(n: int, spread: str, runs: int, seed: int, regime: str) -> dict:
    scene = reference_scene()
    px, rot_deg, trans_m = REGIMES[regime]
    rows, refused, times, spreads = [], 0, [], []
    for r in range(runs):
        rng = np.random.default_rng([seed, n, r, list(SPREADS).index(spread)])
        cams = sample_viewpoints(scene.board, scene.intrinsics, scene.T_base_target, n, rng, SPREADS[spread])
        ds = synthesize_dataset(scene.board, scene.intrinsics, cams, scene.T_flange_cam, scene.T_base_target, rng,
                                noise_px=px, robot_rot_deg=rot_deg, robot_trans_m=trans_m)
        t0 = time.perf_counter()
        try:
            res = solve_hand_eye(ds.views, ds.T_base_flange, scene.intrinsics, outline_target=scene.board.outline_target())
        except DegenerateData:
            refused += 1
            continue
        times.append(time.perf_counter() - t0)
        spreads.append(res.rotation_spread_deg[1])
        X = scene.T_flange_cam
        cf = {m: transform_error(c.T_flange_cam, X) + (point_error_mm(c.T_flange_cam, X, scene.intrinsics),)
              for m, c in res.closed_form.items()}
        picked = cf[res.best_closed_form]
        rows.append(transform_error(res.T_flange_cam, X) + (point_error_mm(res.T_flange_cam, X, scene.intrinsics),)
                    + tuple(min(e[k] for e in cf.values()) for k in range(3)) + picked)
    out = {"poses": n, "spread": spread, "runs": runs, "refused": refused}
    if rows:
        med = np.median(np.array(rows), axis=0)
        keys = ["refined_rot_deg", "refined_trans_mm", "refined_point_mm", "cf_rot_deg", "cf_trans_mm", "cf_point_mm",
                "picked_rot_deg", "picked_trans_mm", "picked_point_mm"]
        out.update({k: float(v) for k, v in zip(keys, med)})
        out["second_rotation_spread_deg"] = float(np.median(spreads))
        out["solve_ms"] = 1000.0 * float(np.median(times))
    return out


def plot(cells: list[dict], path: Path, regime: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    for spread, colour in zip(SPREADS, ("tab:red", "tab:orange", "tab:blue")):
        sel = [c for c in cells if c["spread"] == spread and "refined_rot_deg" in c]
        ns = [c["poses"] for c in sel]
        for ax, key, label in zip(axes, ("rot_deg", "trans_mm", "point_mm"),
                                  ("rotation error (deg)", "translation error (mm)", "point error at 0.4 m (mm)")):
            ax.plot(ns, [c["refined_" + key] for c in sel], "-o", color=colour, label=f"refined, {spread} spread")
            ax.plot(ns, [c["cf_" + key] for c in sel], "--s", color=colour, alpha=0.6, label=f"best closed form, {spread}")
            ax.set_xlabel("poses")
            ax.set_ylabel(label)
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    px, rot_deg, trans_m = REGIMES[regime]
    fig.suptitle(f"hand-eye accuracy (median), synthetic D455 views, {px:g} px corners, "
                 f"{rot_deg:g} deg / {1000 * trans_m:g} mm robot noise ({regime} regime)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp"))
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--regime", choices=sorted(REGIMES), default="hardware",
                    help="noise levels: hardware (0.25 px, 0.01 deg / 0.05 mm) or sim (0.045 px, 8e-5 deg / 1 um)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    cells = [run_cell(n, s, args.runs, args.seed, args.regime) for s in SPREADS for n in POSE_COUNTS]
    head = (f"{'spread':7s} {'poses':>5s} {'spread2':>7s} | {'refined deg':>11s} {'mm':>6s} {'pt mm':>6s} | "
            f"{'best cf deg':>11s} {'mm':>6s} {'pt mm':>6s} | {'picked':>7s} {'mm':>6s} | {'rot x':>5s} {'tr x':>5s} "
            f"{'pt x':>5s} | {'ms':>5s} refused")
    print(head)
    print("-" * len(head))
    for c in cells:
        if "refined_rot_deg" not in c:
            print(f"{c['spread']:7s} {c['poses']:5d}  all {c['refused']} runs refused")
            continue
        print(f"{c['spread']:7s} {c['poses']:5d} {c['second_rotation_spread_deg']:7.1f} | {c['refined_rot_deg']:11.4f} "
              f"{c['refined_trans_mm']:6.3f} {c['refined_point_mm']:6.3f} | {c['cf_rot_deg']:11.4f} {c['cf_trans_mm']:6.3f} "
              f"{c['cf_point_mm']:6.3f} | {c['picked_rot_deg']:7.4f} {c['picked_trans_mm']:6.3f} | "
              f"{c['cf_rot_deg'] / c['refined_rot_deg']:5.2f} {c['cf_trans_mm'] / c['refined_trans_mm']:5.2f} "
              f"{c['cf_point_mm'] / c['refined_point_mm']:5.2f} | {c['solve_ms']:5.0f} {c['refused']}/{c['runs']}")
    stem = args.out / f"handeye_bench_{args.regime}"
    stem.with_suffix(".json").write_text(json.dumps(cells, indent=2))
    plot(cells, stem.with_suffix(".png"), args.regime)
    print(f"wrote {stem}.json and {stem}.png")


if __name__ == "__main__":
    main()
