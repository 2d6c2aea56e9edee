"""The held-out protocol's seeds, fixed before any result on them was looked at (2026-12-15).

Tune and diagnose only on TUNE_*; report on REPORT_*. Nothing in the repository (θ, λ, the
sure/not-sure floors, segmenter thresholds, onboarding views) may be chosen by looking at a
REPORT_* result; a change made after looking at one must move the report to fresh seeds.

- TEST_TIER: `caliper-cell tiers --only Test --seed S` (186 images / 558 instances each).
  Seed 0 is the tier the shipped inventory's benchmark was built from (RLI12/SI10/TV1 seed 0);
  its Test tier is neither tune nor report data for the held-out protocol.
- DEPLOY: scene seeds for `caliper-cell sim --parts <set> --seed S` with each of the paper's
  three part sets and with random 5-10 part sets (`random_part_set(seed)` in bench_deploy.py).
  The paper scenes' own seeds (101, 202, 303) were diagnosed on and are in neither list.
"""
from __future__ import annotations

TUNE_TEST_TIER_SEEDS: tuple[int, ...] = (11, 12)
REPORT_TEST_TIER_SEEDS: tuple[int, ...] = (2027,)

TUNE_DEPLOY_SEEDS: tuple[int, ...] = tuple(range(1000, 1010))
REPORT_DEPLOY_SEEDS: tuple[int, ...] = tuple(range(5000, 5030))
