"""The console benchmark's jitter (bench/bench_console.py) counts periods within a plan only:
the pause between two plans, however short, is not a late setpoint, and a stall inside a plan is."""
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import bench_console  # noqa: E402

DT = 0.012


def test_a_short_pause_between_two_plans_is_not_a_period_and_a_stall_within_one_is():
    first, second = threading.Thread(), threading.Thread()
    starts = [0.0, 0.012, 0.024, 0.110, 0.122, 0.134, 0.180]    # a 86 ms gap to the next plan, then a 34 ms stall
    threads = [first, first, first, second, second, second, second]
    err = bench_console._period_errors_ms([(t, t + 1e-4) for t in starts], threads, DT)
    assert err == pytest.approx([0.0, 0.0, 0.0, 0.0, 34.0], abs=1e-9)


def test_one_plan_s_periods_are_all_counted():
    t = threading.Thread()
    starts = np.cumsum([0.0] + [DT] * 9 + [0.05])
    err = bench_console._period_errors_ms([(s, s) for s in starts], [t] * len(starts), DT)
    assert len(err) == 10 and err.max() == pytest.approx(38.0)
