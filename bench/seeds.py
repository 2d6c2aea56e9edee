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

Report rounds. A round's seeds are spent once a change is made after looking at them: they
move to SPENT_* (data one may now diagnose on, like TUNE_*) and a new round, fixed in this file
before it is run, becomes REPORT_*.
- Round 1 (fixed 2026-12-15, commit 5e934e6): Test tier 2027, scenes 5000-5029. Spent: its
  wrong pointings (screw_e cut at the head by the touching-part split) led to the split's
  dark-dropout fill and leftover claim.
- Round 2 (fixed 2026-12-15, before any run on it): Test tier 3031, scenes 6000-6029.

ARMS_DEPLOY: scene seeds for comparing the arms (issue 19: the same part sets on the UR3e, UR5e
and UR10e configs of bench/arms/), fixed 2026-12-20 before any run on them; nothing was tuned
for any arm.

TEACH_DEPLOY / ONBOARD_LIVE_DEPLOY: scene seeds for issue 15's acceptance, fixed 2026-12-20
before any run on them and used for nothing else: `caliper-cell sim` with the paper's part sets on
an inventory whose screw_h and screw_i were taught on the simulated cell (`caliper-cell teach
--sim`), beside the shipped inventory on the same scenes (TEACH_DEPLOY); and with the inventory
that `caliper-cell onboard --live --sim` builds from nothing (ONBOARD_LIVE_DEPLOY). The teach
view set and gates (cell/teach.py) were chosen before these seeds were run and are not tuned on them.
ONBOARD_LIVE round 1 (8100-8109) is spent: its 162/180 (all misses not sure on look-alike pairs)
led to calibrating onboard --live's fusion on the cell's posterior instead of argmax accuracy
(perception.fusion.calibrate objective "log_posterior"), chosen and checked on TUNE_DEPLOY scenes
(1000-1009) only; round 2 (8300-8309) was fixed here before any run on it.

THROUGHPUT_DEPLOY: scene seeds for issue 16's acceptance (the throughput cycle against the
stop-and-go one, `bench/bench_cell.py --seeds report`: paper part set (S mod 3) + 1 settled with
seed S, as `caliper-cell sim --seed S`), fixed 2026-12-20 before any run on them. The re-check's
threshold (cell/recheck.py) and the cycle's shape were chosen on TUNE_DEPLOY scenes only.
Round 1 (9000-9019) is spent: its scenes were looked at in round 1, and 8 of them were run again
through rtde after driver changes (bench/reports/throughput_round2b.txt). Round 2 (9100-9119) was
fixed here on 2026-12-20, before any run on it, after the driver changes of that evening (the
ur-rtde threads' priorities, the GIL switch interval, the loopback clock), which were chosen and
checked on TUNE_DEPLOY scenes 1000-1007 only; it is spent (run in round 3, 8 of its scenes
through rtde). Round 3 (9200-9219) was fixed here on 2026-12-21, before any run on it, after the
loopback controller's cheaper cycle and the benchmark's host-CPU and controller-timing columns,
which were checked on TUNE_DEPLOY scenes 1000-1002 only. Round 3 is spent: its one wrong pointing
(scene 9217, a lone screw_i cut in two by the touching-part split) led to the shadow-crack fill of
perception/split_touching.py, found and checked on TUNE_LONE_PART seed 1118 and the tune tiers.
Round 4 (9300-9319; throughput.md calls its run round 5) was fixed here on 2026-12-21, before any
run on it.

TUNE_LONE_PART: seeds of `bench/bench_lone_parts.py`, every class alone on the table (a scene of
one part, `caliper-cell sim --parts CLASS --seed S`): the touching-part split must leave a single
part whole. Tune data, chosen 2026-12-21 (none of them was in another set).
"""
from __future__ import annotations

TUNE_TEST_TIER_SEEDS: tuple[int, ...] = (11, 12)
REPORT_TEST_TIER_SEEDS: tuple[int, ...] = (3031,)
SPENT_TEST_TIER_SEEDS: tuple[int, ...] = (2027,)

TUNE_DEPLOY_SEEDS: tuple[int, ...] = tuple(range(1000, 1010))
REPORT_DEPLOY_SEEDS: tuple[int, ...] = tuple(range(6000, 6030))
SPENT_DEPLOY_SEEDS: tuple[int, ...] = tuple(range(5000, 5030))
ARMS_DEPLOY_SEEDS: tuple[int, ...] = tuple(range(7000, 7030))
TEACH_DEPLOY_SEEDS: tuple[int, ...] = tuple(range(8200, 8210))
SPENT_TEACH_DEPLOY_SEEDS: tuple[int, ...] = tuple(range(8000, 8010))
ONBOARD_LIVE_DEPLOY_SEEDS: tuple[int, ...] = tuple(range(8300, 8310))
SPENT_ONBOARD_LIVE_DEPLOY_SEEDS: tuple[int, ...] = tuple(range(8100, 8110))
THROUGHPUT_DEPLOY_SEEDS: tuple[int, ...] = tuple(range(9300, 9320))
SPENT_THROUGHPUT_DEPLOY_SEEDS: tuple[int, ...] = (tuple(range(9000, 9020)) + tuple(range(9100, 9120))
                                                 + tuple(range(9200, 9220)))
TUNE_LONE_PART_SEEDS: tuple[int, ...] = tuple(range(1100, 1140))
