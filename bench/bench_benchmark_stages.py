"""Wall time of each benchmark stage and peak memory (tier generation, onboarding, detection,
crops, features, head training, evaluation).

    python bench/bench_benchmark_stages.py --quick            # a couple of minutes
    python bench/bench_benchmark_stages.py --out runs/benchmark   # the full run (hours on 2 cores)

Caches are honoured: remove <out> first to time a cold run. Prints a table (seconds)."""
from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

from perception.backbones import DEFAULT_BACKBONE
from perception.builtin_models import offline_backbone_names


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backbone", default=DEFAULT_BACKBONE, choices=offline_backbone_names())
    a = ap.parse_args()
    out = a.out or Path("runs") / ("bench_stages_quick" if a.quick else "benchmark")
    from perception.benchmark.run import run_benchmark
    from sim.tiers.config import TierConfig
    from sim.tiers.generate import generate_tiers

    cfg = TierConfig.quick_config(a.seed) if a.quick else TierConfig.full(a.seed)
    t0 = time.perf_counter()
    m = generate_tiers(out / "tiers", cfg, progress=False)
    gen = time.perf_counter() - t0
    js = run_benchmark(out / "tiers", out / "eval", quick=a.quick, seed=a.seed, backbone=a.backbone,
                       command="bench/bench_benchmark_stages.py", progress=False)
    rows = [("tier generation (this run)", gen)] + [(f"  tier {k}", v) for k, v in m["timing_s"].items()]
    rows += [(k, v) for k, v in js["timing_s"].items() if isinstance(v, (int, float)) and k != "peak_rss_mb"]
    print(f"{'stage':<34}{'seconds':>10}")
    for name, v in rows:
        print(f"{name:<34}{v:>10.1f}")
    print(f"{'peak RSS (MB)':<34}{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:>10.0f}")


if __name__ == "__main__":
    main()
