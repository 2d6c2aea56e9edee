"""Per-class outcomes of `bench_deploy.py --json` runs, side by side (issue 15's teach acceptance).

    python bench/teach_compare.py taught=runs/x/deploy_taught.json shipped=runs/x/deploy_shipped.json \
        --classes screw_h,screw_i
    python bench/teach_compare.py taught=runs/x/deploy_taught/ shipped=runs/x/deploy_shipped/   # --work folders

Only the scenes every run finished are compared (a folder of per-scene reports may hold a run
still going). For each run and class: parts on the tables, identified, wrong (pointed at as another class, and
another class pointed at as this one), not sure and missed, from each scene's cycles.jsonl
(pointings, with the true class) and summary (not-sure parts, by the part under the mask).
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path


def scene_summaries(path: Path) -> dict[str, dict]:
    """{"<set>_<seed>": summary} of a `bench_deploy.py --json` file, or of the per-scene reports in
    its --work folder (a run still going, or stopped: the scenes that finished)."""
    path = Path(path)
    if path.is_dir():
        return {p.stem: json.loads(p.read_text()) for p in sorted(path.glob("*_*.json"))}
    return {f"{sc['label']}_{sc['seed']}": sc["summary"] for sc in json.loads(path.read_text())["scenes"]
            if "summary" in sc}


def per_class(summaries: dict[str, dict]) -> dict[str, Counter]:
    """{class: Counter(parts, identified, wrong, taken_for_it, not_sure, missed)} over the scenes."""
    out: dict[str, Counter] = {}
    for summary in summaries.values():
        for s in summary["per_scene"]:
            classes = s["classes"]
            counts = {c: out.setdefault(c, Counter()) for c in classes}
            for c in classes:
                counts[c]["parts"] += 1
            seen = set()
            run_dir = Path(s["run_dir"])          # one scene per `caliper-cell sim` run (bench_deploy)
            for line in (run_dir / "cycles.jsonl").read_text().splitlines():
                c = json.loads(line)
                if c["outcome"] not in ("identified", "wrong"):
                    continue
                true, said = c["true_class"], c["target_class"]
                seen.add(true)
                if c["outcome"] == "identified":
                    counts[true]["identified"] += 1
                else:
                    counts[true]["wrong"] += 1
                    out.setdefault(said, Counter())["taken_for_it"] += 1
            for p in s["not_sure_parts"]:
                k = p.get("true_instance")
                if k is not None and classes[k] not in seen:
                    counts[classes[k]]["not_sure"] += 1
                    seen.add(classes[k])
            for c in classes:
                if c not in seen:
                    counts[c]["missed"] += 1
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="LABEL=bench_deploy.json, or LABEL=its --work folder")
    ap.add_argument("--classes", default=None, help="comma-separated classes to list (default all)")
    args = ap.parse_args(argv)
    scenes = {label: scene_summaries(Path(path)) for label, _, path in (r.partition("=") for r in args.runs)}
    common = set.intersection(*(set(s) for s in scenes.values()))
    print(f"{len(common)} scenes every run finished: {', '.join(sorted(common))}")
    runs = {label: per_class({k: v for k, v in s.items() if k in common}) for label, s in scenes.items()}
    for label, s in scenes.items():
        tot = Counter()
        for k in common:
            tot.update({key: s[k][key] for key in ("parts_total", "identified", "wrong", "not_sure", "missed")})
        print(f"{label}: identified {tot['identified']}/{tot['parts_total']}, wrong {tot['wrong']}, "
              f"not sure {tot['not_sure']}, missed {tot['missed']}")
    classes = args.classes.split(",") if args.classes else sorted({c for r in runs.values() for c in r})
    print("| class | inventory | parts | identified | wrong | another class taken for it | not sure | missed |")
    print("|---|---|---|---|---|---|---|---|")
    for c in classes:
        for label, r in runs.items():
            n = r.get(c, Counter())
            print(f"| {c} | {label} | {n['parts']} | {n['identified']} | {n['wrong']} | {n['taken_for_it']} | "
                  f"{n['not_sure']} | {n['missed']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
