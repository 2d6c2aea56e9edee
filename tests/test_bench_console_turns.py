"""The by-turns console benchmark (bench/bench_console_turns.py): a period counts for the turn it
lies in, and the processes it freezes are stopped while frozen and always let go on afterwards."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import bench_console_turns as turns  # noqa: E402
from host_cpu import process_stat  # noqa: E402

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc, signals processes")


def test_a_period_counts_for_its_turn_and_one_across_a_change_or_outside_the_turns_for_neither():
    marks = [(0.0, True), (1.0, False), (2.0, True), (3.0, False)]    # the last: the thaw on exit
    begin = np.array([-0.5, 0.1, 0.9, 1.2, 1.95, 2.5, 3.1])
    halves = turns.split_by_turns(begin, begin + 0.06, marks)
    assert halves["frozen"].tolist() == [1, 2, 5]
    assert halves["running"].tolist() == [3]


def test_each_half_s_periods_keep_the_motion_they_were_streamed_in():
    motions = [["HOVER", 3], ["DROP", 4]]                       # periods 0-2 HOVER, 3-6 DROP
    assert turns.half_motions(np.array([0, 2, 3, 6]), motions) == [["HOVER", 2], ["DROP", 2]]
    assert turns.half_motions(np.array([4, 5]), motions) == [["DROP", 2]]
    assert turns.half_motions(np.array([], dtype=int), motions) == []


def test_the_report_splits_running_against_frozen_by_motion_where_the_runs_recorded_it():
    rng = np.random.default_rng(5)
    motions = [["HOVER", 40], ["DROP", 40]]
    figures = [{"motions": motions, "half_motions": {"frozen": [["HOVER", 20], ["DROP", 20]],
                                                     "running": [["HOVER", 20], ["DROP", 20]]}}] * 4
    rows = {"frozen": {"errors": [rng.random(40) for _ in range(4)], "figures": figures},
            "running": {"errors": [np.concatenate([rng.random(20), 3 * rng.random(20)]) for _ in range(4)],
                        "figures": figures}}
    lines = turns._motion_rows(rows)
    assert [line.split(" (95")[0] for line in lines] == [
        "| p99, running vs frozen, HOVER only", "| std, running vs frozen, HOVER only",
        "| p99, running vs frozen, DROP only", "| std, running vs frozen, DROP only"]
    assert float(lines[3].split("|")[3].split("%")[0]) > 100.0      # DROP's running errors three times larger
    assert abs(float(lines[1].split("|")[3].split("%")[0])) < 50.0
    rows["running"]["figures"] = rows["frozen"]["figures"] = [{"motions": motions}] * 4   # saved before
    assert turns._motion_rows(rows) == []


def _state(pid: int) -> str:
    return process_stat(pid)[0]


def _wait_state(pid: int, wanted: set[str], timeout_s: float = 2.0) -> str:
    deadline = time.monotonic() + timeout_s
    while (state := _state(pid)) not in wanted and time.monotonic() < deadline:
        time.sleep(0.005)
    return state


def test_the_whole_tree_is_stopped_while_frozen_and_continued_after():
    parent = subprocess.Popen(["sh", "-c", "sleep 30 & echo $!; wait"], stdout=subprocess.PIPE, text=True)
    child = None
    try:
        child = int(parent.stdout.readline())
        assert child in turns.process_tree([parent.pid])
        frozen = turns.FrozenByTurns([parent.pid], turn_s=0.3, frozen=True)
        with frozen:
            assert _wait_state(child, {"T"}) == "T" and _state(parent.pid) == "T"
            assert _wait_state(child, {"S", "R"}) in {"S", "R"}          # the next turn runs
            assert _wait_state(child, {"T"}) == "T"                      # and the one after is frozen again
        assert _state(child) in {"S", "R"} and _state(parent.pid) in {"S", "R"}
        assert [f for _, f in frozen.turns[:3]] == [True, False, True] and frozen.turns[-1][1] is False
    finally:
        for pid in (child, parent.pid):
            if pid is not None:
                os.kill(pid, signal.SIGCONT)
                os.kill(pid, signal.SIGKILL)
        parent.wait()
