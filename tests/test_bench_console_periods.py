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


def _rows(seed, n):
    rng = np.random.default_rng(seed)
    return {c: {"errors": [rng.random(5) for _ in range(n)], "figures": [{"host_steal_pct": float(seed)}] * n}
            for c in ("no console", "console + browser")}


def _merge(rows, path):
    return bench_console.merge_saved_rounds(bench_console.load_saved_rounds(path, tuple(rows)), rows, path)


def test_saved_rounds_are_pooled_with_a_new_run_and_written_back(tmp_path):
    path = tmp_path / "rounds.json"
    first = _merge(_rows(1, 2), path)                                     # no file yet: this run's rounds
    assert len(first["no console"]["errors"]) == 2
    second = _merge(_rows(2, 3), path)
    assert [len(second[c]["errors"]) for c in second] == [5, 5]
    np.testing.assert_allclose(second["console + browser"]["errors"][0], first["console + browser"]["errors"][0],
                               atol=1e-3)                                 # the saved round first, at 1 us
    assert [f["host_steal_pct"] for f in second["no console"]["figures"]] == [1.0, 1.0, 2.0, 2.0, 2.0]
    again = _merge({c: {"errors": [], "figures": []} for c in second}, path)
    assert len(again["no console"]["errors"]) == 5                       # the file holds all five


def test_saved_rounds_of_other_conditions_are_refused_before_measuring(tmp_path):
    path = tmp_path / "rounds.json"
    _merge(_rows(1, 2), path)
    with pytest.raises(SystemExit, match="pass another --rounds file .bench_console.py: or --conditions to match it."):
        bench_console.load_saved_rounds(path, ("no console", "console without a page"))


def test_a_corrupt_rounds_file_is_refused_before_measuring_and_left_alone(tmp_path):
    path = tmp_path / "rounds.json"
    path.write_text('{"no console": {"errors": [[0.1, 0.2')
    with pytest.raises(SystemExit, match="is not valid JSON"):
        bench_console.load_saved_rounds(path, ("no console", "console + browser"))
    assert path.read_text() == '{"no console": {"errors": [[0.1, 0.2'


def test_each_condition_runs_first_once_every_three_rounds_and_warm_up_keeps_the_given_order():
    conditions = ("no console", "console + browser", "console + browser + stalled client")
    orders = [bench_console.round_order(conditions, k) for k in range(6)]
    assert [o[0] for o in orders[:3]] == list(conditions) and orders[3:] == orders[:3]
    assert all(sorted(o) == sorted(conditions) for o in orders)
    assert bench_console.round_order(conditions, -1) == conditions


def test_a_quiet_round_is_one_whose_every_run_had_little_stolen_time():
    steal = [(1.0, 2.0), (1.0, 30.0), (11.0, 0.0), (10.0, 10.0), (None, 1.0)]   # per round: each condition's run
    rows = {c: {"errors": [np.zeros(3)] * len(steal),
                "figures": [{} if s[j] is None else {"host_steal_pct": s[j]} for s in steal]}
            for j, c in enumerate(("no console", "console + browser"))}
    assert bench_console.quiet_rounds(rows) == [0, 3]


def test_a_quiet_round_is_judged_by_the_cycle_s_own_steal_where_the_run_measured_it():
    figures = [({"host_steal_pct": 30.0, "cycle_steal_pct": 2.0}, {"host_steal_pct": 1.0}),      # setup stolen only
               ({"host_steal_pct": 1.0, "cycle_steal_pct": 12.0}, {"host_steal_pct": 1.0})]     # the cycle stolen
    rows = {c: {"errors": [np.zeros(3)] * 2, "figures": [f[j] for f in figures]}
            for j, c in enumerate(("no console", "console + browser"))}
    assert bench_console.quiet_rounds(rows) == [0]


def test_each_plan_s_periods_are_named_after_the_state_it_began_in():
    hover, drop = threading.Thread(), threading.Thread()
    states = [("HOME", 0.0), ("HOVER", 1.0), ("DROP", 2.0), ("RETURN_HOME", 3.0)]
    starts = [1.01, 1.02, 1.03, 2.01, 2.02]
    calls, threads = [(t, t) for t in starts], [hover, hover, hover, drop, drop]
    motions = bench_console.plan_motions(calls, threads, states)
    assert motions == [["HOVER", 2], ["DROP", 1]]
    err = bench_console._period_errors_ms(calls, threads, DT)
    split = bench_console.errors_by_motion(err, motions)
    np.testing.assert_allclose(split["HOVER"], err[:2])
    np.testing.assert_allclose(split["DROP"], err[2:])
    with pytest.raises(ValueError, match="3 period errors for plans of 4 periods"):
        bench_console.errors_by_motion(err, motions + [["RETURN_HOME", 1]])


def test_the_report_splits_the_jitter_by_motion_only_where_every_run_recorded_its_plans():
    rng = np.random.default_rng(3)
    def run(scale):
        return {"errors": [np.concatenate([rng.random(40), scale * rng.random(40)]) for _ in range(4)],
                "figures": [{"motions": [["HOVER", 40], ["DROP", 40]]}] * 4}
    rows = {"no console": run(1.0), "console + browser": run(3.0)}
    lines = bench_console._motion_rows(rows)
    assert [line.split(" (95")[0] for line in lines] == [
        "| p99 vs no console, HOVER only", "| std vs no console, HOVER only",
        "| p99 vs no console, DROP only", "| std vs no console, DROP only"]
    drop_p99 = float(lines[2].split("|")[3].split("%")[0])
    assert drop_p99 > 100.0                          # three times the errors in DROP: about +200 %
    rows["no console"]["figures"] = [{}] * 4         # rounds saved before the plans were recorded
    assert bench_console._motion_rows(rows) == []


def test_the_console_benches_refuse_to_start_without_their_dev_tools_and_say_how_to_get_them(monkeypatch):
    import importlib.util

    import cell.console.browser as browser

    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "selenium" else real_find_spec(name, *a))
    with pytest.raises(SystemExit, match=r"^selenium not installed: .*pip install -e '\.\[dev\]'"):
        bench_console.require_bench_tools(browser=True)
    bench_console.require_bench_tools(browser=False)              # without a browser selenium is not needed
    monkeypatch.setattr(importlib.util, "find_spec", real_find_spec)
    monkeypatch.setattr(browser, "CHROMEDRIVER", "/nonexistent/chromedriver")
    with pytest.raises(SystemExit, match="chromedriver not found: apt-get install -y chromium chromium-driver"):
        bench_console.require_bench_tools(browser=True)
