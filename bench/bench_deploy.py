"""Deployment benchmark: the whole cell (`caliper-cell sim`) over many seeded scenes.

Every scene is one `caliper-cell sim --parts SET --seed S --report FILE` in its own process,
exactly what a user runs; the table sums the reports and lists every wrong pointing.

    python bench/bench_deploy.py --seeds tune                  # tune/diagnose (bench/seeds.py)
    python bench/bench_deploy.py --seeds report --json out.json   # the held-out report
    python bench/bench_deploy.py --seeds report --drop random --touching
    python bench/bench_deploy.py --quick                       # 2 scenes: a smoke test

Part sets: `paper` = the paper's three deployment sets (7, 6, 5 parts; all 18 classes once),
each settled with every seed; `random` = one random set of 5-10 distinct classes per seed
(`random_part_set`). Wrong is worse than not sure: a wrong pointing is a bad pick.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from seeds import (ARMS_DEPLOY_SEEDS, ONBOARD_LIVE_DEPLOY_SEEDS, REPORT_DEPLOY_SEEDS, SPENT_DEPLOY_SEEDS,  # noqa: E402
                   TEACH_DEPLOY_SEEDS, TUNE_DEPLOY_SEEDS)

from sim.parts import PROBE_CLASSES, TRAINING_CLASSES  # noqa: E402
from sim.scenes import PAPER_SCENES  # noqa: E402

ALL_CLASSES = TRAINING_CLASSES + PROBE_CLASSES


def random_part_set(seed: int, n_range: tuple[int, int] = (5, 10)) -> tuple[str, ...]:
    """5-10 distinct classes drawn by `seed` (its own stream, independent of the scene's)."""
    rng = np.random.default_rng([seed, 0xDE710])
    n = int(rng.integers(n_range[0], n_range[1] + 1))
    return tuple(ALL_CLASSES[i] for i in sorted(rng.choice(len(ALL_CLASSES), n, replace=False)))


def scene_jobs(sets: str, seeds: tuple[int, ...]) -> list[tuple[str, tuple[str, ...], int]]:
    """(label, classes, seed) of every scene to run."""
    jobs = []
    for s in seeds:
        if sets in ("paper", "both"):
            jobs += [(f"paper{k + 1}", tuple(c), s) for k, c in enumerate(PAPER_SCENES)]
        if sets in ("random", "both"):
            jobs.append(("random", random_part_set(s), s))
    return jobs


def run_scene(label: str, classes: tuple[str, ...], seed: int, work: Path, extra: list[str]) -> dict:
    """One `caliper-cell sim` run; its summary plus the wrong pointings from cycles.jsonl."""
    report = work / f"{label}_{seed}.json"
    cmd = [sys.executable, "-m", "cell.cli", "sim", "--parts", ",".join(classes), "--seed", str(seed),
           "--runs-dir", str(work / "runs"), "--report", str(report), *extra]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if not report.is_file():
        return {"label": label, "seed": seed, "classes": classes, "error": (proc.stderr or proc.stdout)[-800:]}
    summary = json.loads(report.read_text())
    wrong = []
    cycles = Path(summary["run_dir"]) / "cycles.jsonl"
    for line in cycles.read_text().splitlines() if cycles.is_file() else []:
        c = json.loads(line)
        if c.get("outcome") == "wrong":
            wrong.append({"pointed_as": c.get("target_class"), "true": c.get("true_class")})
    not_sure = [p.get("home_class", p.get("class")) for s in summary.get("per_scene", [])
                for p in s.get("not_sure_parts", [])]
    return {"label": label, "seed": seed, "classes": classes, "summary": summary, "wrong_pointings": wrong,
            "not_sure_classes": not_sure, "command": " ".join(cmd[3:])}


def aggregate(results: list[dict]) -> dict:
    """Totals over the scenes that ran, and the failures."""
    ok = [r for r in results if "summary" in r]
    tot = {k: int(sum(r["summary"][k] for r in ok))
           for k in ("parts_total", "identified", "wrong", "not_sure", "missed", "limit_violations")}
    errors_mm = [r["summary"]["pointing_error_mm_max"] for r in ok if r["summary"]["pointing_error_mm_max"] is not None]
    medians = [r["summary"]["pointing_error_mm_median"] for r in ok
               if r["summary"]["pointing_error_mm_median"] is not None]
    looks = [s.get("second_looks", 0) for r in ok for s in r["summary"].get("per_scene", [])]
    resolved = [s.get("second_look_resolved", 0) for r in ok for s in r["summary"].get("per_scene", [])]
    return dict(tot, scenes=len(ok), failed_runs=len(results) - len(ok),
                identified_pct=100.0 * tot["identified"] / max(tot["parts_total"], 1),
                pointing_error_mm_max=max(errors_mm) if errors_mm else None,
                pointing_error_mm_median_of_scenes=float(np.median(medians)) if medians else None,
                faults=int(sum(len(r["summary"]["faults"]) for r in ok)),
                second_looks=int(sum(looks)), second_look_resolved=int(sum(resolved)),
                wrong_pointings=[dict(w, seed=r["seed"], set=r["label"]) for r in ok for w in r["wrong_pointings"]],
                errors=[{k: r[k] for k in ("label", "seed", "error")} for r in results if "error" in r])


def print_table(groups: dict[str, dict]) -> None:
    head = (f"{'set':8s} {'scenes':>6s} {'parts':>5s} {'ident %':>7s} {'wrong':>5s} {'not sure':>8s} {'missed':>6s} "
            f"{'2nd looks':>9s} {'point med':>9s} {'point max':>9s} {'limits':>6s} {'faults':>6s}")
    print(head)
    print("-" * len(head))

    def mm(v):
        return "-" if v is None else f"{v:.2f}"

    for name, a in groups.items():
        print(f"{name:8s} {a['scenes']:6d} {a['parts_total']:5d} {a['identified_pct']:7.1f} {a['wrong']:5d} "
              f"{a['not_sure']:8d} {a['missed']:6d} {a['second_looks']:4d}/{a['second_look_resolved']:<4d} "
              f"{mm(a['pointing_error_mm_median_of_scenes']):>9s} {mm(a['pointing_error_mm_max']):>9s} "
              f"{a['limit_violations']:6d} {a['faults']:6d}")
    total = groups["all"]
    for w in total["wrong_pointings"]:
        print(f"  WRONG [{w['set']} seed {w['seed']}]: {w['true']} pointed at as {w['pointed_as']}")
    for e in total["errors"]:
        print(f"  RUN FAILED [{e['label']} seed {e['seed']}]: {e['error'].strip().splitlines()[-1]}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", choices=("tune", "spent", "report", "arms", "teach", "onboard_live"), default="tune",
                    help="seed set from bench/seeds.py (default tune; spent: an earlier report round, now "
                         "diagnosis data; report only for the held-out numbers; arms: the arm comparison's; "
                         "teach / onboard_live: issue 15's acceptance of taught inventories)")
    ap.add_argument("--sets", choices=("paper", "random", "both"), default="both")
    ap.add_argument("--n-seeds", type=int, default=None, help="use only the first N seeds of the set")
    ap.add_argument("--drop", choices=("stable", "random"), default="stable",
                    help="how parts are dropped (random: any orientation, settled by physics)")
    ap.add_argument("--touching", action="store_true", help="let some parts touch")
    ap.add_argument("--inventory", default=None)
    ap.add_argument("--config", type=Path, default=None,
                    help="cell TOML every scene runs with (the arm model, its table layout; default: built-in)")
    ap.add_argument("--jobs", type=int, default=2, help="scenes run in parallel (default 2: this machine's cores)")
    ap.add_argument("--work", type=Path, default=None, help="where reports and run dirs go (default a temp dir)")
    ap.add_argument("--json", type=Path, default=None, help="write every scene's result and the totals here")
    ap.add_argument("--quick", action="store_true", help="two scenes (smoke test)")
    args = ap.parse_args(argv)
    seeds = {"tune": TUNE_DEPLOY_SEEDS, "spent": SPENT_DEPLOY_SEEDS, "report": REPORT_DEPLOY_SEEDS,
             "arms": ARMS_DEPLOY_SEEDS, "teach": TEACH_DEPLOY_SEEDS, "onboard_live": ONBOARD_LIVE_DEPLOY_SEEDS}[args.seeds]
    if args.n_seeds is not None:
        seeds = seeds[:args.n_seeds]
    jobs = scene_jobs(args.sets, seeds)
    if args.quick:
        jobs = [jobs[0], scene_jobs("random", seeds[:1])[0]]
    extra = ["--drop", args.drop] + (["--touching"] if args.touching else [])
    if args.inventory:
        extra += ["--inventory", args.inventory]
    if args.config:
        extra += ["--config", str(args.config.resolve())]
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_deploy_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"{len(jobs)} scenes ({args.seeds} seeds, drop {args.drop}{', touching' if args.touching else ''}"
          f"{f', config {args.config}' if args.config else ''}) -> {work}")
    with ThreadPoolExecutor(max(args.jobs, 1)) as pool:
        results = list(tqdm(pool.map(lambda j: run_scene(*j, work, extra), jobs), total=len(jobs), desc="scenes"))
    groups = {"paper": aggregate([r for r in results if r["label"].startswith("paper")]),
              "random": aggregate([r for r in results if r["label"] == "random"])}
    groups = {k: v for k, v in groups.items() if v["scenes"] or v["failed_runs"]}
    groups["all"] = aggregate(results)
    print_table(groups)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"seeds": args.seeds, "seed_list": list(seeds), "drop": args.drop,
                                         "touching": args.touching, "totals": groups, "scenes": results},
                                        indent=1, default=str))
    return 0 if not groups["all"]["failed_runs"] else 1


if __name__ == "__main__":
    sys.exit(main())
