"""Hand-eye calibration of the rendered simulated cell over several seeds: refined against the
OpenCV closed forms on the same views, and the corner-pointing and back-projection checks.

Each seed is a whole `caliper-cell calibrate --sim --seed S` run (board yaw, pose set, camera
and encoder noise all follow the seed). "closed form" is the smallest error over the five
OpenCV methods per metric, with ground truth; the ratios are closed form / refined. The
summary also counts against `opencv_best_method` (the one method best on both metrics against
the limits, the report's key). Prints a row per seed and the medians, and writes
handeye_sim_bench.json to OUT (default /tmp).

    python bench/bench_handeye_sim.py [--seeds 0-7] [--out DIR]
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from cell.calibrate_sim import calibrate_in_simulation

COLUMNS = (("rotation_error_deg", "refined deg", 11, 4), ("opencv_min_rotation_error_deg", "cf deg", 7, 4),
           ("rotation_improvement", "rot x", 6, 2), ("translation_error_mm", "refined mm", 10, 4),
           ("opencv_min_translation_error_mm", "cf mm", 7, 4), ("translation_improvement", "tr x", 6, 2),
           ("point_error_improvement", "pt x", 6, 2), ("views_used", "views", 5, 0),
           ("corner_pointing_error_mm_max", "corner mm", 9, 3), ("backprojection_error_mm_max", "parts mm", 8, 2))


def seed_list(text: str) -> list[int]:
    """'0-7' or '0,3,5' -> seeds."""
    if "-" in text:
        lo, hi = (int(v) for v in text.split("-"))
        return list(range(lo, hi + 1))
    return [int(v) for v in text.split(",")]


def row(label: str, values: dict) -> str:
    cells = [f"{float(values[key]):{width}.{digits}f}" for key, _, width, digits in COLUMNS]
    return f"{label:>6s} | " + " ".join(cells)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=seed_list, default=seed_list("0-7"), help="e.g. 0-7 or 0,3,5 (default 0-7)")
    ap.add_argument("--out", type=Path, default=Path("/tmp"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    head = f"{'seed':>6s} | " + " ".join(f"{title:>{width}s}" for _, title, width, _ in COLUMNS)
    print(head)
    print("-" * len(head))
    reports = {}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            rep = calibrate_in_simulation(Path(tmp) / f"calibration_{seed}.json", seed=seed, log=lambda _s: None).report
            extra = ("opencv_best_method", "opencv_best_rotation_error_deg", "opencv_best_translation_error_mm")
            reports[seed] = {key: rep[key] for key, *_ in COLUMNS} | {key: rep[key] for key in extra}
            print(row(str(seed), reports[seed]), flush=True)
    medians = {key: float(np.median([r[key] for r in reports.values()])) for key, *_ in COLUMNS}
    print("-" * len(head))
    print(row("median", medians))
    for title, refined, cf_min, cf_best in (
            ("rotation", "rotation_error_deg", "opencv_min_rotation_error_deg", "opencv_best_rotation_error_deg"),
            ("translation", "translation_error_mm", "opencv_min_translation_error_mm", "opencv_best_translation_error_mm")):
        hits = sum(r[cf_min] >= 2.0 * r[refined] for r in reports.values())
        hits_best = sum(r[cf_best] >= 2.0 * r[refined] for r in reports.values())
        print(f"{title}: refined at least 2x better than the smallest closed-form error on {hits}/{len(reports)} "
              f"seeds, than the opencv_best_method's on {hits_best}/{len(reports)}")
    path = args.out / "handeye_sim_bench.json"
    path.write_text(json.dumps({"per_seed": reports, "median": medians}, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
