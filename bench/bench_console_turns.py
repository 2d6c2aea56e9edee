"""Does the console's work delay the arm's setpoints? The same cycle as bench_console.py's
`console + browser`, with the console's processes and the browser's frozen and running by turns.

bench_console.py compares runs with and without a console, and on this 2-core VM the host's
stolen time swings from 0 to 50 % within minutes, so two runs a minute apart differ more than the
console could make them: after 128 rounds its interval still spans the 10 % target. Here one run
holds both halves: while the cell runs its cycle, every TURN_S the console's process (with its
live view's render process) and chromium (with chromedriver) are stopped (SIGSTOP: no CPU, no
sockets served) or let go on (SIGCONT), from a random first turn. A period (two servoJ starts of
one plan, as in bench_console.py) counts for the turn it lies in; one that spans a change of turn
is left out. The host's slow swings then fall on both halves alike.

What it measures: the cost to the stream of everything the console and the browser *do* (their
CPU, their memory traffic, the requests the console's process makes to the cell's link thread).
What it does not: the console's observers on the runner's thread run in both halves (bench_console
times them: about 0.15 ms of CPU per transition, a few dozen transitions a cycle), and a frozen
console's pipe still takes the link's events.

Fixed before the first run: std and p99 of the pooled period errors, running over frozen, with a
95 % interval from resampling whole runs (bench_console.paired_bootstrap), against the 10 % target
(bench_console.verdict); TURN_S 0.5 s; the first turn drawn per run from --seed. Added later
(bench_console's batch 10 put the whole-run excess in the DROP motion): the same ratio per motion
(HOVER, DROP, RETURN_HOME), where every run recorded its halves' motions.

    python bench/bench_console_turns.py [--runs 24] [--warmup 1] [--out bench/reports/console_turns.md]
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_console import (RunProbe, _period_errors_ms, _setpoint_period_s, _stats, errors_by_motion,  # noqa: E402
                           load_saved_rounds, merge_saved_rounds, motion_intervals, one_run, paired_bootstrap,
                           period_spans, ratio_text, require_bench_tools, verdict)
from host_cpu import CpuTimes, cpu_shares, process_stat  # noqa: E402

TURN_S = 0.5
HALVES = ("frozen", "running")


def process_tree(roots: list[int]) -> list[int]:
    """`roots` and every process descended from them (from /proc), parents first."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            ppid = int(process_stat(int(entry))[1])
        except OSError:                          # ended while we looked
            continue
        children.setdefault(ppid, []).append(int(entry))
    out, todo = [], list(roots)
    while todo:
        pid = todo.pop(0)
        out.append(pid)
        todo += children.get(pid, [])
    return out


class FrozenByTurns:
    """While entered: the process trees of `roots` stopped and continued by turns of `turn_s`
    (perf_counter s), from a thread of its own, starting `frozen` or not; `turns` holds (time the
    turn began, frozen). Every process of the trees is continued on exit, whatever happened."""

    def __init__(self, roots: list[int], turn_s: float, frozen: bool):
        self.roots, self.turn_s, self.first = roots, turn_s, frozen
        self.turns: list[tuple[float, bool]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench:turns", daemon=True)

    def _signal(self, frozen: bool) -> None:
        for pid in process_tree(self.roots):     # parents first: a stopped parent starts no child
            try:
                os.kill(pid, signal.SIGSTOP if frozen else signal.SIGCONT)
            except ProcessLookupError:
                pass

    def _run(self) -> None:
        frozen = self.first
        while True:
            self._signal(frozen)
            self.turns.append((time.perf_counter(), frozen))
            if self._stop.wait(self.turn_s):
                return
            frozen = not frozen

    def __enter__(self) -> "FrozenByTurns":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self._signal(False)
        self.turns.append((time.perf_counter(), False))


def split_by_turns(begin: np.ndarray, end: np.ndarray, turns: list[tuple[float, bool]]) -> dict[str, np.ndarray]:
    """Per half ("frozen", "running"): the indexes of the periods (begin, end: perf_counter s)
    that lie within one turn of that half; periods before the first turn, after the last change
    or across a change are in neither."""
    starts = np.array([t for t, _ in turns])
    state = np.array([f for _, f in turns], dtype=bool)
    i = np.searchsorted(starts, begin, side="right") - 1
    j = np.searchsorted(starts, end, side="right") - 1
    inside = (i == j) & (i >= 0) & (i < len(turns) - 1)
    return {"frozen": np.flatnonzero(inside & state[np.clip(i, 0, None)]),
            "running": np.flatnonzero(inside & ~state[np.clip(i, 0, None)])}


def half_motions(idx: np.ndarray, motions: list[list]) -> list[list]:
    """The motions of one half's periods (`idx`: ascending indexes into the run's periods, as
    `split_by_turns` gives them), as [name, periods] runs in order (bench_console.plan_motions's
    form, so bench_console.errors_by_motion splits the half's errors)."""
    names = np.repeat([n for n, _ in motions], [c for _, c in motions])
    out: list[list] = []
    for name in names[idx]:
        if out and out[-1][0] == name:
            out[-1][1] += 1
        else:
            out.append([str(name), 1])
    return out


def periods_overlapping(begin: np.ndarray, end: np.ndarray, calls: list[tuple[float, float]]) -> int:
    """How many periods (begin, end: s) overlap at least one of `calls` ((start, end) s)."""
    hit = np.zeros(begin.size, dtype=bool)
    for a, b in calls:
        hit |= (begin < b) & (end > a)
    return int(hit.sum())


def one_turned_run(tmp: Path, turn_s: float, frozen_first: bool) -> tuple[dict[str, np.ndarray], dict]:
    """One `console + browser` cycle with the console and the browser frozen by turns: per half
    its period errors (ms), and the run's figures (turns, host steal)."""
    held: dict = {}

    def during(probe: RunProbe) -> FrozenByTurns:
        held.update(probe=probe, turns=FrozenByTurns([probe.console.process.pid, probe.browser.service.process.pid],
                                                     turn_s, frozen_first))
        return held["turns"]

    cpu = CpuTimes.read()
    _, figures = one_run("console + browser", tmp, during=during)
    shares = cpu_shares(cpu, CpuTimes.read())
    probe, turns = held["probe"], held["turns"].turns
    timer = probe.timers[0]
    begin, end = period_spans(timer.calls, timer.threads)
    err = _period_errors_ms(timer.calls, timer.threads, _setpoint_period_s(probe.arm))
    split = split_by_turns(begin, end, turns)
    halves = {h: err[idx] for h, idx in split.items()}
    figures = dict(figures, turns=len(turns) - 1, periods=int(err.size),
                   half_motions={h: half_motions(idx, figures["motions"]) for h, idx in split.items()},
                   left_out=int(err.size - sum(v.size for v in halves.values())),
                   periods_with_observer=periods_overlapping(begin, end, [(t, t + w) for w, _, t in probe.hooks]))
    if shares is not None:
        figures["host_steal_pct"] = 100.0 * shares["steal"]
    return halves, figures


def measure(runs: int, warmup: int, turn_s: float, seed: int, lines: list[str]) -> dict:
    """`warmup` runs not counted, then `runs`; per half ("frozen", "running") the period errors of
    each counted run ("errors") and its figures ("figures", the same in both halves), in
    bench_console's rows layout (its --rounds file pools them). Each run's line goes to `lines`."""
    from cell.config import CellConfig
    from cell.rtde_cell import launch_cell_controller

    rng = np.random.default_rng(seed)
    rows: dict = {h: {"errors": [], "figures": []} for h in HALVES}
    with tempfile.TemporaryDirectory() as tmp, launch_cell_controller(CellConfig()) as _controller:
        for k in range(warmup + runs):
            halves, figures = one_turned_run(Path(tmp), turn_s, bool(rng.integers(2)))
            label = f"warm-up {k + 1}/{warmup}" if k < warmup else f"run {k - warmup + 1}/{runs}"
            lines.append(f"{label}: " + ", ".join(
                [f"{h} p99 {_stats(halves[h])['p99']:.3f} std {np.std(halves[h]):.3f} n {halves[h].size}"
                 for h in HALVES] + [f"{key} {figures[key]:.3f}" for key in
                                     ("turns", "left_out", "periods_with_observer", "host_steal_pct", "live_fps")
                                     if key in figures]))
            print(lines[-1], flush=True)
            if k >= warmup:
                for h in HALVES:
                    rows[h]["errors"].append(halves[h])
                    rows[h]["figures"].append(figures)
    return rows


def report(rows: dict, warmup: int, turn_s: float, seed: int, saved: int = 0) -> str:
    """The markdown table: each half's pooled period errors, running against frozen with the
    interval over runs and the verdict (`saved` of the runs from earlier --rounds)."""
    runs, errors = len(rows["running"]["figures"]), {h: rows[h]["errors"] for h in HALVES}
    pooled = {h: _stats(np.concatenate(errors[h])) for h in HALVES}
    lines = [f"servoJ period error over one `console + browser` cycle each run (bench_console.py), the console's "
             f"and the browser's processes frozen and running by turns of {turn_s:g} s (this run's first turns drawn "
             f"from seed {seed}): {runs} runs"
             + (f" ({saved} of them saved by earlier runs, --rounds)" if saved else "")
             + f" after {warmup} warm-up run(s); periods pooled per half over the runs", "",
             "| metric | " + " | ".join(HALVES) + " |", "|---|---:|---:|"]
    for key, label in (("p50", "period error p50 (ms)"), ("p99", "period error p99 (ms)"),
                       ("max", "period error max (ms)"), ("std", "period error std (ms)"), ("n", "periods")):
        lines.append(f"| {label} | " + " | ".join(f"{pooled[h][key]:.0f}" if key == "n" else f"{pooled[h][key]:.3f}"
                                                    for h in HALVES) + " |")
    for metric in ("p99", "std"):
        ratio, lo, hi = paired_bootstrap(errors, metric, base="frozen")["running"]
        lines.append(f"| {metric}, running vs frozen (95 % interval over runs) | - | {ratio_text(ratio, lo, hi)} |")
        lines.append(f"| {metric}: the 10 % target | - | {verdict(lo, hi)} |")
    lines += _motion_rows(rows)
    for key, label in (("periods", "periods"), ("left_out", "periods across a change of turn, left out"),
                       ("turns", "turns"),
                       ("periods_with_observer", "periods (of all) during which a console observer ran on the "
                                                 "runner's thread"),
                       ("host_steal_pct", "host CPU time stolen by the hypervisor (%)"),
                       ("live_fps", "live images received by the browser (/s)")):
        values = [f[key] for f in rows["running"]["figures"] if key in f]
        if values:
            lines.append(f"| {label}, median over runs (range) | {np.median(values):.1f} "
                         f"({min(values):.1f} .. {max(values):.1f}) | |")
    return "\n".join(lines)


def _motion_rows(rows: dict) -> list[str]:
    """p99 and std, running vs frozen, per motion the cycle streams, where every run recorded its
    halves' motions (runs saved before that: no rows)."""
    figures = rows["running"]["figures"]
    if not all("half_motions" in f for f in figures):
        return []
    split = {h: [errors_by_motion(np.asarray(e), f["half_motions"][h]) for e, f in zip(rows[h]["errors"], figures)]
             for h in HALVES}
    return [f"| {metric}, running vs frozen, {name} only (95 % interval over runs) | - | {ratio_text(*ci['running'])} |"
            for name, metrics in motion_intervals(split, [n for n, _ in figures[0]["motions"]], "frozen").items()
            for metric, ci in metrics.items()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=24, help="runs counted (each one cycle, both halves)")
    ap.add_argument("--warmup", type=int, default=1, help="runs made first and not counted")
    ap.add_argument("--turn-s", type=float, default=TURN_S, help="length of a turn, frozen or running (s)")
    ap.add_argument("--seed", type=int, default=1, help="draws each run's first turn")
    ap.add_argument("--out", type=Path, default=None, help="also write the report here (markdown)")
    ap.add_argument("--rounds", type=Path, default=None,
                    help="JSON of the counted runs: earlier runs' in it are pooled with this one's, and the file "
                         "is rewritten with all of them")
    args = ap.parse_args()
    if args.runs < 2 or args.warmup < 0:
        ap.error("--runs must be at least 2 (the interval resamples runs), --warmup at least 0")
    if not 0.05 <= args.turn_s <= 5.0:
        ap.error(f"--turn-s {args.turn_s:g}: take 0.05 .. 5 s (a cycle streams for about 11 s; a turn shorter "
                 "than a few 12 ms periods leaves most of them across a change)")
    require_bench_tools(browser=True)
    saved = load_saved_rounds(args.rounds, HALVES) if args.rounds is not None else {}
    lines: list[str] = []
    rows = measure(args.runs, args.warmup, args.turn_s, args.seed, lines)
    if args.rounds is not None:
        rows = merge_saved_rounds(saved, rows, args.rounds)
    table = report(rows, args.warmup, args.turn_s, args.seed, saved=len(rows["running"]["errors"]) - args.runs)
    print(table)
    if args.out is not None:
        command = (f"python bench/bench_console_turns.py --runs {args.runs} --warmup {args.warmup} "
                   f"--turn-s {args.turn_s:g} --seed {args.seed}" + (f" --rounds {args.rounds}" if args.rounds else ""))
        each = "\n".join(f"    {line}" for line in lines)
        args.out.write_text(f"# Console frozen and running by turns (issue 17)\n\n`{command}`\n\n{table}\n\n"
                            f"Each run:\n\n{each}\n")


if __name__ == "__main__":
    main()
