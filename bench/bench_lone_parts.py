"""Lone-part benchmark: every class alone on the simulated table, one capture from home, and
how often the cell's recognizer returns that one part whole and right.

    python bench/bench_lone_parts.py                      # every class x TUNE_LONE_PART_SEEDS
    python bench/bench_lone_parts.py --classes screw_i --n-seeds 10 --drop random
    python bench/bench_lone_parts.py --quick              # two classes, two seeds (smoke test)

A part that touches nothing must come out as one recognition. The touching-part split
(perception/split_touching.py) cuts a component at its necks, so a rule that cuts one part in two
shows here first, before it costs a wrong pointing: half a screw measures as a shorter class
(bench/reports/throughput.md, round 4, scene 9217). Per scene the outcome is one of
- "whole": one recognition, of the scene's class;
- "wrong class": one recognition, of another class;
- "split": two or more recognitions (each is listed with its class and measured extents, mm);
- "missed": none.
The scene is `caliper-cell sim --parts CLASS --seed S` (the same settled part); only the first
capture from home is scored, with the shipped (or `--inventory`) recognizer.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from pathlib import Path

from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from seeds import TUNE_LONE_PART_SEEDS  # noqa: E402

OUTCOMES = ("whole", "wrong class", "split", "missed")


def outcome(cls: str, found: list[str]) -> str:
    """The outcome of one scene of `cls` whose recognitions have the classes `found`."""
    if not found:
        return "missed"
    if len(found) > 1:
        return "split"
    return "whole" if found[0] == cls else "wrong class"


def lone_part_scene(cls: str, seed: int, config, recognizer, drop: str) -> dict:
    """One scene of `cls` alone, settled with `seed`: its outcome and what was recognised."""
    from cell.sim_cell import build_sim_scene, sim_devices
    from sim.d455 import TRUE_T_FLANGE_CAM

    scene = build_sim_scene([cls], seed, config, drop=drop)
    try:
        _, _, camera = sim_devices(scene, config, recognizer, TRUE_T_FLANGE_CAM, seed=seed)
        camera.start()
        found = recognizer.recognize(camera.capture())
    finally:
        scene.world.close()
    names = [r.fine_class for r in found]
    return {"class": cls, "seed": seed, "outcome": outcome(cls, names),
            "recognitions": [{"class": r.fine_class,
                              "extents_mm": [round(1000 * e, 1) for e in (r.extents_m or ())]}
                             for r in found]}


def table(results: list[dict]) -> str:
    """Markdown: per class the count of each outcome, and a total row."""
    per = {}
    for r in results:
        per.setdefault(r["class"], Counter())[r["outcome"]] += 1
    total = sum(per.values(), Counter())
    lines = ["| class | scenes | " + " | ".join(OUTCOMES) + " |", "|---|---:|" + "---:|" * len(OUTCOMES)]
    for name, c in [*sorted(per.items()), ("all", total)]:
        lines.append(f"| {name} | {sum(c.values())} | " + " | ".join(str(c[o]) for o in OUTCOMES) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--classes", help="comma-separated classes (default: every class of the inventory)")
    ap.add_argument("--n-seeds", type=int, help="use only the first N of TUNE_LONE_PART_SEEDS")
    ap.add_argument("--drop", choices=("stable", "random"), default="stable",
                    help="how the part is dropped (random: any orientation, settled by physics)")
    ap.add_argument("--inventory", help="inventory directory (default: the shipped one)")
    ap.add_argument("--json", type=Path, help="write every scene's outcome here")
    ap.add_argument("--quick", action="store_true", help="two classes, two seeds (smoke test)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.n_seeds is not None and args.n_seeds < 1:
        ap.error(f"--n-seeds {args.n_seeds}: give at least 1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from cell.artifacts import load_recognizer
    from cell.config import CellConfig

    config = CellConfig()
    recognizer = load_recognizer(args.inventory or config.inventory_dir)
    known = list(recognizer.inventory.class_names)
    classes = [c.strip() for c in args.classes.split(",") if c.strip()] if args.classes else known
    unknown = sorted(set(classes) - set(known))
    if unknown:
        ap.error(f"--classes: {', '.join(unknown)} not in the inventory (it has {', '.join(known)})")
    seeds = TUNE_LONE_PART_SEEDS[:2 if args.quick else args.n_seeds]
    if args.quick:
        classes = classes[:2]
    jobs = [(c, s) for c in classes for s in seeds]
    results = []
    for cls, seed in tqdm(jobs, desc="lone parts", unit="scene", disable=args.no_progress):
        results.append(lone_part_scene(cls, seed, config, recognizer, args.drop))
    print(f"\n{len(classes)} classes x {len(seeds)} seeds ({seeds[0]}-{seeds[-1]}), drop {args.drop}, "
          f"inventory {args.inventory or 'shipped'}")
    print(table(results))
    for r in results:
        if r["outcome"] != "whole":
            found = ", ".join(f"{x['class']} {x['extents_mm']}" for x in r["recognitions"]) or "nothing"
            print(f"  {r['class']} seed {r['seed']}: {r['outcome']} ({found})")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"drop": args.drop, "inventory": args.inventory or "shipped",
                                         "seeds": list(seeds), "scenes": results}, indent=1))
        print(f"-> {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
