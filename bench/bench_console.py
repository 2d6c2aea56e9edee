"""Does the operator console hold up the arm? The streaming-period jitter of a whole simulated
cycle through the real driver, with and without a console and one browser.

Each run is one full cycle of `caliper-cell sim --through-rtde --parts nut_g` (the unchanged
CellRunner; UrRtdeArm streams a servoJ setpoint every SERVO_PERIODS control periods of the 500 Hz
loopback controller, 12 ms, through the real ur-rtde client), in three conditions, alternating:

- `no console`: the plain run;
- `console + browser`: the console attached (its process: the server's state pushes, the
  decision images drawn and encoded, the live wrist camera rendered at 1280 x 720 in its render
  process; in the cell's: the link) and one headless chromium showing the page, which presses
  Start once the page shows the state and a live image and has idled SETTLE_S;
- `console + browser + stalled client`: the same, plus a WebSocket client that connects and then
  never reads (a vanished browser: its socket fills and the server's send to it waits; a bare
  socket, no thread in the cell's process).

Every servoJ call's start is timed on the streaming thread (perf_counter); the period error is
|t[i+1] - t[i] - 12 ms| between two calls of one plan's stream thread (the gaps between plans are
not periods). Printed per condition over its periods pooled across runs: p50 / p99 / max period
error and its standard deviation (ms); the p99 and std against no console with a 95 % interval from
a bootstrap over rounds (READING says why and how to read it); for the console, median over runs:
the images per second the browser received and the server published, the delay from each transition
of the cell to the page (JavaScript, same machine's clock) and, for the slowest, where it went
(the console's process reading it, the wait for the push, the push to the page), and how long the
console's observer calls took on the runner's thread (all the console ever does there: the
controls' bookkeeping and one non-blocking pipe write).

    python bench/bench_console.py [--runs 10] [--warmup 1] [--out bench/reports/console.md]
    python bench/bench_console.py --screenshot bench/figures/console.png     # the README's picture
"""
from __future__ import annotations

import argparse
import base64
import contextlib
import importlib.util
import json
import os
import resource
import socket
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_rtde import _Timed  # noqa: E402  (the servoJ timer of the driver's own bench)
from host_cpu import CpuTimes, cpu_shares  # noqa: E402

from motion.ur_rtde_arm import SERVO_PERIODS  # noqa: E402
from perception.benchmark.layout import write_json  # noqa: E402

CONDITIONS = ("no console", "console + browser", "console + browser + stalled client")
DIAGNOSTIC = ("console without a page",     # --conditions: the console attached, started over HTTP, no page open
              "console + browser without the live camera")   # the page open, no scene shown (nothing rendered)
PARTS = ["nut_g"]
TARGET = 1.10                 # issue 17: the jitter with a console within 10 % of the run without
QUIET_STEAL_PCT = 10.0        # a quiet round: the hypervisor took at most this share of the CPU in each of its runs
BOOTSTRAP_DRAWS = 2000
SETTLE_S = 3.0                # the page open and idle this long before Start (s)
READING = """How to read it: the jitter is the servoJ period error of the streaming thread. A run's
own p99 moves by a factor of two or three from one run to the next on the same machine (the `p99 of
single runs` row), so one run per condition, or a median of three, cannot tell 10 % apart. The
figures above pool each condition's periods over all its runs, and the interval resamples whole
rounds (the runs of one round ran back to back, under the same load; periods within a run are not
independent, its stalls come in bursts) 2000 times. The 10 % target is met where the interval's
upper end is at most +10 %, missed where its lower end is above +10 %, and not decided where the
interval spans +10 %: then only more rounds narrow it (its width shrinks about as one over the
square root of the rounds; `--rounds FILE` keeps them, so later runs add to them). The same rows
over the quiet rounds only (every run of the round with the hypervisor taking at most 10 % of the
host's CPU time during its cycle; over the whole run, the console's start included, in rounds
saved before the cycle's own share was measured) say what the console does on a host that keeps
its CPUs, as a cell's own PC without a hypervisor does: on this VM the stolen share swings from 0
to 50 % within minutes, in the runs without a console as much as in those with one, and it stalls
the stream for tens of ms. The rows per motion (the plans streamed in HOVER, DROP, RETURN_HOME)
split each run's periods by the state the runner was in when the plan began, where every run
recorded it. Rounds run the conditions in an order rotated by one each round (the first 48 rounds
of bench/reports/console_rounds.json, saved before, in the order listed). Live images and
transition delays: the target is >= 2 images/s at the page (1280 x 720) and a transition on the
page within 200 ms."""


def require_bench_tools(browser: bool) -> None:
    """Exit with the fix, before the controller starts, when a console bench cannot run here: it
    needs httpx and, with a `browser`, selenium (the dev extra) and Debian's chromium."""
    from cell.console.browser import BrowserMissing, require_chromium

    missing = [m for m in ("httpx",) + (("selenium",) if browser else ()) if importlib.util.find_spec(m) is None]
    if missing:
        raise SystemExit(f"{', '.join(missing)} not installed: the console benches need the dev extra "
                         "(pip install -e '.[dev]')")
    if browser:
        try:
            require_chromium()
        except BrowserMissing as err:
            raise SystemExit(str(err)) from None


def _setpoint_period_s(arm) -> float:
    """The driver's period between setpoints (s): one control period, or `servo_periods` of them
    where the driver has each servoJ span several (motion.ur_rtde_arm.SERVO_PERIODS)."""
    return arm.control_period_s * getattr(arm, "servo_periods", 1)


def _period_errors_ms(calls: list[tuple[float, float]], threads: list, dt: float) -> np.ndarray:
    """|period - dt| (ms) between consecutive servoJ starts of one plan: two calls made by one
    stream thread (`_Timed.threads`; each plan streams from its own). The pause between two plans
    is not a period, however short."""
    begin, end = period_spans(calls, threads)
    return np.abs(end - begin - dt) * 1e3


def period_spans(calls: list[tuple[float, float]], threads: list) -> tuple[np.ndarray, np.ndarray]:
    """(begin, end) perf_counter s of each period: the starts of two consecutive servoJ calls made
    by one stream thread (`_period_errors_ms`)."""
    starts = np.array([a for a, _ in calls])
    same_plan = np.array([a is b for a, b in zip(threads[:-1], threads[1:])], dtype=bool)
    return starts[:-1][same_plan], starts[1:][same_plan]


def plan_motions(calls: list[tuple[float, float]], threads: list, states: list[tuple[str, float]]) -> list[list]:
    """Per plan streamed, in order: [the runner's state when its first servoJ started (`states`:
    (name, perf_counter s) of each transition), its periods]; the periods of `period_spans`, in
    the same order, split by plan."""
    names, times = [n for n, _ in states], np.array([t for _, t in states])
    out: list[list] = []
    for k, (start, _) in enumerate(calls):
        if k == 0 or threads[k] is not threads[k - 1]:
            at = int(np.searchsorted(times, start, side="right")) - 1
            out.append([names[at] if at >= 0 else "?", 0])
        else:
            out[-1][1] += 1
    return out


def errors_by_motion(errors: np.ndarray, motions: list[list]) -> dict[str, np.ndarray]:
    """A run's period errors (`period_spans` order) per motion (`plan_motions`; plans streamed in
    the same state pooled)."""
    bounds = np.cumsum([0] + [n for _, n in motions])
    if bounds[-1] != errors.size:
        raise ValueError(f"{errors.size} period errors for plans of {bounds[-1]} periods")
    out: dict[str, list[np.ndarray]] = {}
    for (name, _), a, b in zip(motions, bounds[:-1], bounds[1:]):
        out.setdefault(name, []).append(errors[a:b])
    return {name: np.concatenate(parts) for name, parts in out.items()}


def _timed(observe, durations: list[tuple[float, float, float]]):
    """`observe` (a runner observer) timing each call on the runner's thread into `durations`:
    (wall, this thread's CPU, start perf_counter) s; wall far over CPU is time spent waiting (for
    the interpreter lock or a core)."""
    def timed(kind: str, payload: dict) -> None:
        t, c = time.perf_counter(), time.thread_time()
        observe(kind, payload)
        durations.append((time.perf_counter() - t, time.thread_time() - c, t))
    return timed


@dataclass
class RunProbe:
    """What a `during` context of one_run sees of its run: the console and the browser (None
    without), the arm (motion.ur_rtde_arm.UrRtdeArm), the servoJ timers (`_Timed`, one once the
    cycle has connected) and the console's observer calls (`_timed`: wall, CPU, start s)."""
    console: Any
    browser: Any
    arm: Any
    timers: list
    hooks: list[tuple[float, float, float]]


def one_run(condition: str, tmp: Path, browser_as_root: bool = False,
            during: Callable[[RunProbe], Any] | None = None) -> tuple[np.ndarray, dict]:
    """One cycle through the loopback controller in `condition`: its servoJ period errors (ms) and
    the console's figures (empty without one). The browser runs as a user's would (without the
    capability to raise its priority) unless `browser_as_root`. `during(RunProbe)`, where given,
    makes the context manager the cycle runs in (bench_console_turns.py)."""
    import httpx

    from cell.artifacts import load_recognizer
    from cell.config import CellConfig
    from cell.console.browser import headless_chromium
    from cell.console.server import Console
    from cell.cycle import CellRunner
    from cell.records import RunRecorder, new_run_dir
    from cell.rtde_cell import rtde_devices
    from cell.sim_cell import build_sim_scene
    from sim.d455 import TRUE_T_FLANGE_CAM

    config = CellConfig()
    scene = build_sim_scene(PARTS, 7, config)
    devices, arm, _ = rtde_devices(scene, config, load_recognizer(config.inventory_dir), TRUE_T_FLANGE_CAM, seed=7)
    runner = CellRunner(devices, config, RunRecorder(new_run_dir(tmp, "bench")), log=lambda _m: None)
    timers: list[_Timed] = []
    states: list[tuple[str, float]] = []

    def time_servoj(kind: str, payload: dict) -> None:       # connected in INIT: wrap the interface once
        if kind != "state":
            return
        states.append((payload["state"], time.perf_counter()))
        if payload["previous"] == "INIT":
            timers.append(_Timed(arm._control))
            arm._control = timers[-1]

    runner.observers.append(time_servoj)
    children0 = _children_cpu_s()
    console = browser = stalled = None
    out: dict = {}
    hook_s: list[tuple[float, float, float]] = []
    try:
        if condition != "no console":
            console = Console(port=0).start()
            console.attach(runner)
            runner.observers[-2:] = [_timed(o, hook_s) for o in runner.observers[-2:]]   # the console's two
            if "without the live camera" not in condition:
                console.show_live(scene.world)
            if "browser" in condition:
                browser = headless_chromium(tmp / f"profile-{time.monotonic_ns()}", raise_priority=browser_as_root)
                browser.get(console.url)
                if "stalled" in condition:
                    stalled = _stalled_client(console.port)
                _settle(browser, live="without the live camera" not in condition)
                before = browser.execute_script("return window.consoleStats.images.live")
                published0 = httpx.get(f"{console.url}api/state", timeout=10.0).json()["images"].get("live", {})
                t0 = time.monotonic()
                browser.execute_script("document.getElementById('btn-start').click()")
            else:
                t0 = time.monotonic()
                threading.Timer(0.5, httpx.post, (f"{console.url}api/control/start",), {"json": {}}).start()
        else:
            t0 = time.monotonic()
        probe = RunProbe(console, browser, arm, timers, hook_s)
        cycle_cpu = CpuTimes.read()
        with during(probe) if during is not None else contextlib.nullcontext():
            summary = runner.run()
        cycle_shares = cpu_shares(cycle_cpu, CpuTimes.read())
        wall = time.monotonic() - t0
        if summary["final_state"] != "DONE":
            raise RuntimeError(f"{condition}: the run ended {summary['final_state']}: {summary['faults']}")
        err = _period_errors_ms(timers[0].calls, timers[0].threads, _setpoint_period_s(arm))
        out["motions"] = plan_motions(timers[0].calls, timers[0].threads, states)
        if cycle_shares is not None:
            out["cycle_steal_pct"] = 100.0 * cycle_shares["steal"]
        if console is not None:
            out.update(hook_p99_us=1e6 * float(np.percentile([w for w, _, _ in hook_s], 99)),
                       hook_max_us=1e6 * float(max(w for w, _, _ in hook_s)),
                       hook_cpu_p99_us=1e6 * float(np.percentile([c for _, c, _ in hook_s], 99)))
        if browser is not None:
            stats = browser.execute_script("return window.consoleStats")
            published = httpx.get(f"{console.url}api/state", timeout=10.0).json()["images"].get("live", {})
            worst = int(np.argmax(stats["latencies"]))
            read_s, push_s, page_s = stats["latencyParts"][worst]
            out.update(live_fps=(stats["images"]["live"] - before) / wall,
                       decision_images=float(stats["images"]["decision"]),
                       latency_p50_ms=1e3 * float(np.median(stats["latencies"])),
                       latency_max_ms=1e3 * float(stats["latencies"][worst]),
                       latency_worst_read_ms=1e3 * read_s, latency_worst_push_ms=1e3 * push_s,
                       latency_worst_page_ms=1e3 * page_s,
                       live_published_fps=(published.get("seq", 0) - published0.get("seq", 0)) / wall)
    finally:
        if stalled is not None:
            stalled.close()
        if browser is not None:
            browser.quit()
        children1 = _children_cpu_s()
        if console is not None:
            console.close()
        scene.world.close()
    if console is not None:                # the browser, then the console's process with its render process, ended
        out["browser_cpu"] = (children1 - children0) / wall
        out["console_cpu"] = (_children_cpu_s() - children1) / wall
    return err, out


def _settle(browser, live: bool) -> None:
    """Wait until the page shows the state (and, with `live`, a live image), then SETTLE_S more:
    the run starts with the browser and the console's processes open and idle, as an operator's
    page would be, not while chromium and the render process are still starting (seconds of CPU)."""
    from selenium.webdriver.support.ui import WebDriverWait

    WebDriverWait(browser, 60, poll_frequency=0.1).until(lambda d: d.execute_script(
        "return document.getElementById('state').textContent === 'INIT'"
        + (" && window.consoleStats.images.live > 0" if live else "")))
    time.sleep(SETTLE_S)


def _stalled_client(port: int) -> socket.socket:
    """A WebSocket client that opens /ws and then never reads (a vanished browser): a bare socket
    with no thread in this process, so the kernel's buffers fill and the server's sends to it wait."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    return sock


def _children_cpu_s() -> float:
    """CPU seconds (user + system) of this process's ended and waited-for children and theirs."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def load_saved_rounds(path: Path, conditions: tuple[str, ...]) -> dict:
    """The rounds an earlier run saved in `path` ({} when there is no file yet), checked before
    any measuring: a file that is not JSON, or holds rounds of other conditions, is refused then,
    not after the rounds it would have been pooled with."""
    if not path.is_file():
        return {}
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise SystemExit(f"--rounds {path} is not valid JSON ({err}); pass another file, or restore it from git")
    if set(saved) != set(conditions):
        raise SystemExit(f"--rounds {path} holds rounds of the conditions {sorted(saved)}, not {sorted(conditions)}; "
                         "pass another --rounds file (bench_console.py: or --conditions to match it)")
    return saved


def merge_saved_rounds(saved: dict, rows: dict, path: Path) -> dict:
    """`rows` (per condition: "errors", a list of one array per counted run, and "figures") with
    the `saved` rounds (`load_saved_rounds`) put first, and the union written back to `path` (JSON,
    replaced atomically, so a run killed mid-write keeps the earlier rounds; errors in ms at 1 us).
    The interval resamples whole rounds, so rounds measured on another day pool with these as they
    are."""
    merged = {c: {"errors": [np.asarray(e, float) for e in saved.get(c, {}).get("errors", [])] + rows[c]["errors"],
                  "figures": saved.get(c, {}).get("figures", []) + rows[c]["figures"]} for c in rows}
    write_json(path, {c: {"errors": [np.round(e, 3).tolist() for e in m["errors"]], "figures": m["figures"]}
                      for c, m in merged.items()})
    return merged


def _stats(err: np.ndarray) -> dict[str, float]:
    """p50 / p99 / max / std of period errors (ms) and how many."""
    return {"p50": float(np.percentile(err, 50)), "p99": float(np.percentile(err, 99)), "max": float(err.max()),
            "std": float(np.std(err)), "n": float(err.size)}


def jitter(runs: int, warmup: int, lines: list[str], browser_as_root: bool = False,
           conditions: tuple[str, ...] = CONDITIONS) -> tuple[dict, dict | None]:
    """`warmup` rounds not counted, then `runs` rounds of the conditions (`round_order`); each run's
    line is appended to `lines`. Returns per condition the period errors of each counted run
    ("errors", ms) and its console figures ("figures", with the share of the host's CPU time the
    hypervisor stole during the run), and the loopback loop's punctuality over all runs
    (`ControllerProcess.timing()`)."""
    from cell.config import CellConfig
    from cell.rtde_cell import launch_cell_controller

    rows: dict = {c: {"errors": [], "figures": []} for c in conditions}
    with tempfile.TemporaryDirectory() as tmp, launch_cell_controller(CellConfig()) as controller:
        for k in range(warmup + runs):
            for condition in round_order(conditions, k - warmup):
                cpu = CpuTimes.read()
                err, figures = one_run(condition, Path(tmp), browser_as_root)
                shares = cpu_shares(cpu, CpuTimes.read())
                if shares is not None:
                    figures["host_steal_pct"] = 100.0 * shares["steal"]
                label = f"warm-up {k + 1}/{warmup}" if k < warmup else f"run {k - warmup + 1}/{runs}"
                stats = dict(_stats(err), **figures)
                lines.append(f"{label} {condition}: " + ", ".join(f"{key} {v:.3f}" for key, v in stats.items()
                                                                    if isinstance(v, float)))
                print(lines[-1], flush=True)
                if k >= warmup:
                    rows[condition]["errors"].append(err)
                    rows[condition]["figures"].append(figures)
    return rows, controller.timing()


def round_order(conditions: tuple[str, ...], k: int) -> tuple[str, ...]:
    """The order of the conditions in counted round `k` (negative: a warm-up round, in the given
    order): rotated by one each round, so that no condition always runs first, after the same
    one, or at the same point of the host's slower rhythms."""
    shift = max(k, 0) % len(conditions)
    return conditions[shift:] + conditions[:shift]


def paired_bootstrap(errors: dict[str, list[np.ndarray]], metric: str, draws: int = BOOTSTRAP_DRAWS,
                     seed: int = 17, base: str = "no console") -> dict[str, tuple[float, float, float]]:
    """Per condition: the ratio of `metric` ("p99" or "std") of its pooled period errors to the
    pooled `base` condition's, and its 95 % interval, resampling whole rounds with replacement (a
    round's runs share the machine's state then, and periods within a run are not independent:
    its stalls come in bursts). Returns condition -> (ratio, low, high)."""
    rng = np.random.default_rng(seed)
    n = len(errors[base])
    stat = (lambda e: float(np.percentile(e, 99))) if metric == "p99" else (lambda e: float(np.std(e)))
    picks = [rng.integers(0, n, n) for _ in range(draws)]
    base_boot = [stat(np.concatenate([errors[base][i] for i in p])) for p in picks]
    out = {}
    for c in errors:
        ratio = stat(np.concatenate(errors[c])) / stat(np.concatenate(errors[base]))
        boot = np.array([stat(np.concatenate([errors[c][i] for i in p])) / b for p, b in zip(picks, base_boot)])
        lo, hi = np.percentile(boot, [2.5, 97.5])
        out[c] = (ratio, float(lo), float(hi))
    return out


def verdict(lo: float, hi: float, target: float = TARGET) -> str:
    """What a 95 % interval (lo, hi) of a ratio says about `target` (1.1: within 10 %)."""
    if hi <= target:
        return f"within {100 * (target - 1):.0f} %"
    if lo > target:
        return f"over {100 * (target - 1):.0f} %"
    return "not decided by these runs"


def rounds_for(runs: int, lo: float, hi: float, target: float = TARGET) -> int:
    """Rounds that would narrow a 95 % interval (lo, hi) of a ratio, got from `runs` rounds, to
    +/- (target - 1) (in log terms: its width shrinks as one over the square root of the rounds)."""
    half = (np.log(hi) - np.log(lo)) / 2
    return int(np.ceil(runs * (half / np.log(target)) ** 2))


def report(rows: dict, timing: dict | None, runs: int, warmup: int, load: tuple[float, float],
           browser_as_root: bool = False, saved: int = 0) -> str:
    """The markdown tables over `runs` counted rounds (`saved` of them from earlier runs' --rounds
    file; the warm-up, the load and the controller's timing are this run's)."""
    from sim.ur_controller.loop_timing import describe_timing

    conditions = tuple(rows)
    pooled = {c: _stats(np.concatenate(rows[c]["errors"])) for c in conditions}
    lines = [f"servoJ period error over one cycle of `sim --through-rtde --parts {','.join(PARTS)}` (a setpoint every "
             f"{SERVO_PERIODS} periods of the 500 Hz controller): "
             f"{runs} rounds of the {len(conditions)} conditions, alternating (rotated each round)"
             + (f" ({saved} of them saved by earlier runs, --rounds)" if saved else "")
             + f", after {warmup} warm-up round(s) not counted; "
             f"periods pooled over a condition's runs; load average {load[0]:.1f} at the start, {load[1]:.1f} at "
             f"the end, on {os.cpu_count()} CPUs; the browser "
             + ("as root's (its compositor and IO threads at nice -8)" if browser_as_root
                else "as a user's (it cannot raise its threads' priority)"),
             "", "The loopback controller over all runs, warm-up included: "
             + describe_timing(timing) + ".", "",
             "| metric | " + " | ".join(conditions) + " |", "|---|" + "---:|" * len(conditions)]
    for key, label in (("p50", "period error p50 (ms)"), ("p99", "period error p99 (ms)"),
                       ("max", "period error max (ms)"), ("std", "period error std (ms)"), ("n", "periods")):
        lines.append(f"| {label} | " + " | ".join(f"{pooled[c][key]:.3f}" if key != "n" else f"{pooled[c][key]:.0f}"
                                                    for c in conditions) + " |")
    lines += _interval_rows(rows, "")
    quiet = quiet_rounds(rows)
    if len(quiet) >= 2:
        lines += _interval_rows({c: {k: [v[i] for i in quiet] for k, v in rows[c].items()} for c in conditions},
                                f", quiet rounds only ({len(quiet)} of {runs})")
    else:
        lines.append(f"| quiet rounds (every run's host steal at most {QUIET_STEAL_PCT:g} %) | {len(quiet)} of {runs}: "
                     "too few for an interval |" + " - |" * (len(conditions) - 1))
    lines += _motion_rows(rows)
    per_run = {c: [_stats(e)["p99"] for e in rows[c]["errors"]] for c in conditions}
    lines.append("| p99 of single runs, min .. max (ms) | " + " | ".join(
        f"{min(per_run[c]):.2f} .. {max(per_run[c]):.2f}" for c in conditions) + " |")
    for key, label in (("live_fps", "live images received by the browser (/s)"),
                       ("live_published_fps", "live images published (/s)"),
                       ("decision_images", "decision images received"),
                       ("latency_p50_ms", "transition -> page p50 (ms)"),
                       ("latency_max_ms", "transition -> page max (ms)"),
                       ("hook_p99_us", "console's observers on the runner's thread p99 (us)"),
                       ("hook_max_us", "console's observers on the runner's thread max (us)"),
                       ("hook_cpu_p99_us", "... their CPU time on that thread p99 (us)"),
                       ("console_cpu", "CPU of the console's process and its render process (cores, start included)"),
                       ("browser_cpu", "CPU of the browser (chromedriver and what it waited for; cores)"),
                       ("host_steal_pct", "host CPU time stolen by the hypervisor (%)"),
                       ("cycle_steal_pct", "... over the cycle alone (%)")):
        cells = []
        for c in conditions:
            values = [f[key] for f in rows[c]["figures"] if key in f]
            if not values:
                cells.append("-")
                continue
            worst = min(values) if "fps" in key or "images" in key else max(values)
            digits = 2 if key.endswith("_cpu") else 1
            cells.append(f"{np.median(values):.{digits}f} (worst {worst:.{digits}f})")
        lines.append(f"| {label}, median over runs | " + " | ".join(cells) + " |")
    lines.append("| the slowest transition of all runs: console's process read it + push waited + to the page (ms) | "
                 + " | ".join(_slowest_transition(rows[c]["figures"]) for c in conditions) + " |")
    return "\n".join(lines)


def quiet_rounds(rows: dict) -> list[int]:
    """The rounds (indexes) in which the hypervisor took at most QUIET_STEAL_PCT % of the host's CPU
    time in every condition's run: over its cycle where the run measured that ("cycle_steal_pct"),
    else over the whole run with its console's start ("host_steal_pct"; rounds saved before the
    cycle's own was measured). A round without either figure is not one."""
    figures = [rows[c]["figures"] for c in rows]
    return [i for i in range(len(figures[0])) if all(run_steal_pct(f[i]) <= QUIET_STEAL_PCT for f in figures)]


def run_steal_pct(figures: dict) -> float:
    """The share of the host's CPU time the hypervisor stole in a run (%; `quiet_rounds`), inf unknown."""
    return figures.get("cycle_steal_pct", figures.get("host_steal_pct", np.inf))


def motion_intervals(split: dict[str, list[dict[str, np.ndarray]]], names: list[str],
                     base: str) -> dict[str, dict[str, dict[str, tuple[float, float, float]]]]:
    """Per motion of `names` (in order) that every run of every condition in `split` (condition ->
    per run: motion -> period errors, `errors_by_motion`) has: per metric ("p99", "std") the
    `paired_bootstrap` ratios against `base`."""
    out: dict = {}
    for name in dict.fromkeys(names):
        if all(name in run for runs in split.values() for run in runs):
            out[name] = {metric: paired_bootstrap({c: [run[name] for run in runs] for c, runs in split.items()},
                                                  metric, base=base) for metric in ("p99", "std")}
    return out


def ratio_text(ratio: float, lo: float, hi: float) -> str:
    """A ratio and its 95 % interval as percentages: '+5.2 % (-15.2 .. +27.4 %)'."""
    return f"{100 * (ratio - 1):+.1f} % ({100 * (lo - 1):+.1f} .. {100 * (hi - 1):+.1f} %)"


def _motion_rows(rows: dict) -> list[str]:
    """The p99 and std against no console per motion the cycle streams (`plan_motions`), over all
    rounds, where every run recorded its plans (rounds saved before that: no rows)."""
    conditions = tuple(rows)
    if not all("motions" in f for c in conditions for f in rows[c]["figures"]):
        return []
    split = {c: [errors_by_motion(np.asarray(e), f["motions"]) for e, f in zip(rows[c]["errors"], rows[c]["figures"])]
             for c in conditions}
    names = [n for n, _ in rows["no console"]["figures"][0]["motions"]]
    return [f"| {metric} vs no console, {name} only (95 % interval) | "
            + " | ".join(ratio_text(*ci[c]) for c in conditions) + " |"
            for name, metrics in motion_intervals(split, names, "no console").items() for metric, ci in metrics.items()]


def _interval_rows(rows: dict, which: str) -> list[str]:
    """The table's rows of the p99 and std against no console, with their intervals and verdicts,
    over `rows`' rounds (`which`: how they were chosen, for the row's label)."""
    conditions, runs, lines = tuple(rows), len(rows["no console"]["errors"]), []
    for metric in ("p99", "std"):
        ci = paired_bootstrap({c: rows[c]["errors"] for c in conditions}, metric)
        lines.append(f"| {metric} vs no console (95 % interval){which} | "
                     + " | ".join(ratio_text(*ci[c]) for c in conditions) + " |")
        lines.append(f"| {metric}: the 10 % target{which} | - | "
                     + " | ".join(verdict(*ci[c][1:]) for c in conditions[1:]) + " |")
        lines.append(f"| {metric}: rounds for a +/-10 % interval (estimate){which} | - | " + " | ".join(
            f"{rounds_for(runs, *ci[c][1:])}" for c in conditions[1:]) + " |")
    return lines


def _slowest_transition(figures: list[dict]) -> str:
    """'total = read + push + page' (ms) of the slowest transition over a condition's runs, '-' where
    no run timed its parts (no browser, or rounds saved before the parts were measured)."""
    timed = [f for f in figures if "latency_worst_read_ms" in f]
    if not timed:
        return "-"
    f = max(timed, key=lambda f: f["latency_max_ms"])
    return (f"{f['latency_max_ms']:.0f} = {f['latency_worst_read_ms']:.0f} + {f['latency_worst_push_ms']:.0f} + "
            f"{f['latency_worst_page_ms']:.0f}")


def screenshot(path: Path) -> None:
    """The page during a simulated run (in-process arm, real time), with the first decision drawn."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from console_helpers import start_console_run

    from cell.console.browser import headless_chromium
    from cell.states import State

    with tempfile.TemporaryDirectory() as tmp:
        run = start_console_run(Path(tmp), parts=("nut_g", "screw_h", "gear_a"))
        browser = headless_chromium(Path(tmp) / "profile", window=(1600, 1250))
        try:
            browser.get(run.console.url)
            time.sleep(1.0)
            browser.find_element("id", "btn-start").click()
            run.wait_for(lambda: run.runner.state is State.HOVER, 60.0, "HOVER")
            time.sleep(1.5)
            browser.find_element("id", "btn-pause").click()
            time.sleep(1.5)
            path.parent.mkdir(parents=True, exist_ok=True)
            browser.save_screenshot(str(path))
            browser.find_element("id", "btn-stop").click()
            run.finish()
        finally:
            browser.quit()
            run.console.close()
    print(f"screenshot: {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=10, help="rounds counted (each runs the three conditions)")
    ap.add_argument("--warmup", type=int, default=1, help="rounds run first and not counted")
    ap.add_argument("--browser-as-root", action="store_true",
                    help="let chromium raise its threads to nice -8 as it does when run by root (by default it "
                         "runs as a user's browser does, without that capability)")
    ap.add_argument("--conditions", default=",".join(CONDITIONS),
                    help=f"the conditions, comma-separated, 'no console' first (default: the three above; also "
                         f"{', '.join(repr(c) for c in DIAGNOSTIC)})")
    ap.add_argument("--out", type=Path, default=None, help="also write the report here (markdown)")
    ap.add_argument("--rounds", type=Path, default=None,
                    help="JSON of the counted rounds: earlier runs' rounds in it are pooled with this run's, "
                         "and the file is rewritten with all of them (narrows the interval across sessions)")
    ap.add_argument("--screenshot", type=Path, default=None, help="only save the page's screenshot here")
    args = ap.parse_args()
    if args.screenshot is not None:
        require_bench_tools(browser=True)
        screenshot(args.screenshot)
        return
    if args.runs < 2:
        ap.error("--runs must be at least 2 (the interval resamples rounds)")
    conditions = tuple(c.strip() for c in args.conditions.split(","))
    unknown = [c for c in conditions if c not in CONDITIONS + DIAGNOSTIC]
    if unknown or conditions[0] != "no console":
        ap.error(f"--conditions: 'no console' first, then of {', '.join(CONDITIONS[1:] + DIAGNOSTIC)}; "
                 f"got {args.conditions!r}")
    require_bench_tools(browser=any("browser" in c for c in conditions))
    saved = load_saved_rounds(args.rounds, conditions) if args.rounds is not None else {}
    lines: list[str] = []
    load0 = os.getloadavg()[0]
    rows, timing = jitter(args.runs, args.warmup, lines, args.browser_as_root, conditions)
    if args.rounds is not None:
        rows = merge_saved_rounds(saved, rows, args.rounds)
    rounds = len(rows["no console"]["errors"])
    table = report(rows, timing, rounds, args.warmup, (load0, os.getloadavg()[0]), args.browser_as_root,
                   saved=rounds - args.runs)
    print(table)
    if args.out is not None:
        runs = "\n".join(f"    {line}" for line in lines)
        command = " ".join(["python bench/bench_console.py", f"--runs {args.runs}", f"--warmup {args.warmup}"]
                           + (["--browser-as-root"] if args.browser_as_root else [])
                           + ([f"--conditions '{args.conditions}'"] if conditions != CONDITIONS else [])
                           + ([f"--rounds {args.rounds}"] if args.rounds is not None else []))
        args.out.write_text(f"# Console vs control loop (issue 17)\n\n`{command}`\n\n{table}\n\n{READING}\n\n"
                            f"Each run:\n\n{runs}\n")


if __name__ == "__main__":
    main()
