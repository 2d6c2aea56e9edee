"""Does the operator console hold up the arm? The streaming-period jitter of a whole simulated
cycle through the real driver, with and without a console and one browser.

Each run is one full cycle of `caliper-cell sim --through-rtde --parts nut_g` (the unchanged
CellRunner; UrRtdeArm streams servoJ at 500 Hz through the real ur-rtde client to the loopback
controller), in three conditions, alternating:

- `no console`: the plain run;
- `console + browser`: the console attached (state pushes, the decision images drawn and encoded
  on its worker, the live wrist camera rendered at 1280 x 720 on its thread) and one headless
  chromium showing the page, which presses Start;
- `console + browser + stalled client`: the same, plus a WebSocket client that connects and then
  never reads (a vanished browser: its socket fills and the server's send to it waits).

Every servoJ call's start is timed on the streaming thread (perf_counter); the period error is
|t[i+1] - t[i] - 2 ms| within each plan (the gaps between plans are not periods). Printed per
condition, median over runs: p50 / p99 / max period error and its standard deviation (ms), and
for the console: the images per second the browser received on each channel and the delay from
each transition of the cell to the page (JavaScript, same machine's clock), and how long the
console's observer calls took on the runner's thread (all the console ever does there).

    python bench/bench_console.py [--runs 3] [--out bench/reports/console.md]
    python bench/bench_console.py --screenshot bench/figures/console.png     # the README's picture
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_rtde import _Timed  # noqa: E402  (the servoJ timer of the driver's own bench)

CONDITIONS = ("no console", "console + browser", "console + browser + stalled client")
PARTS = ["nut_g"]


def _period_errors_ms(calls: list[tuple[float, float]], dt: float) -> np.ndarray:
    """|period - dt| (ms) between consecutive servoJ starts of one plan (a gap over 10 dt: the next plan)."""
    starts = np.array([a for a, _ in calls])
    periods = np.diff(starts)
    return np.abs(periods[periods < 10 * dt] - dt) * 1e3


def _timed(observe, durations: list[float]):
    """`observe` (a runner observer) timing each call on the runner's thread into `durations` (s)."""
    def timed(kind: str, payload: dict) -> None:
        t = time.perf_counter()
        observe(kind, payload)
        durations.append(time.perf_counter() - t)
    return timed


def one_run(condition: str, tmp: Path) -> dict:
    """One cycle through the loopback controller in `condition`; its statistics."""
    from cell.artifacts import load_recognizer
    from cell.config import CellConfig
    from cell.console.browser import headless_chromium
    from cell.console.live import SimLiveView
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

    def time_servoj(kind: str, payload: dict) -> None:       # connected in INIT: wrap the interface once
        if kind == "state" and payload["previous"] == "INIT":
            timers.append(_Timed(arm._control))
            arm._control = timers[-1]

    runner.observers.append(time_servoj)
    console = browser = stalled = None
    out: dict = {}
    hook_s: list[float] = []
    try:
        if condition != "no console":
            from websockets.sync.client import connect

            console = Console(recognizer=runner.dev.recognizer, truth=devices.truth, port=0).start()
            console.attach(runner)
            runner.observers[-2:] = [_timed(o, hook_s) for o in runner.observers[-2:]]   # the console's two
            console.show_live(SimLiveView(scene.world, console.hub, caption=console.hub.caption))
            browser = headless_chromium(tmp / f"profile-{time.monotonic_ns()}")
            browser.get(console.url)
            if "stalled" in condition:
                stalled = connect(f"ws://127.0.0.1:{console.port}/ws", max_queue=1).__enter__()
            t0 = time.monotonic()
            browser.execute_script("setTimeout(() => document.getElementById('btn-start').click(), 500)")
        else:
            t0 = time.monotonic()
        summary = runner.run()
        wall = time.monotonic() - t0
        if summary["final_state"] != "DONE":
            raise RuntimeError(f"{condition}: the run ended {summary['final_state']}: {summary['faults']}")
        err = _period_errors_ms(timers[0].calls, arm.control_period_s)
        out = {"p50": float(np.percentile(err, 50)), "p99": float(np.percentile(err, 99)), "max": float(err.max()),
               "std": float(np.std(err)), "n": float(err.size)}
        if browser is not None:
            stats = browser.execute_script("return window.consoleStats")
            out.update(live_fps=stats["images"]["live"] / wall, decision_images=float(stats["images"]["decision"]),
                       latency_p50_ms=1e3 * float(np.median(stats["latencies"])),
                       latency_max_ms=1e3 * float(np.max(stats["latencies"])),
                       live_published_fps=console.live.frames / wall,
                       hook_p99_us=1e6 * float(np.percentile(hook_s, 99)), hook_max_us=1e6 * float(np.max(hook_s)))
    finally:
        if stalled is not None:
            stalled.__exit__(None, None, None)
        if browser is not None:
            browser.quit()
        if console is not None:
            console.close()
        scene.world.close()
    return out


def jitter(runs: int, lines: list[str]) -> dict[str, dict[str, float]]:
    """Median per condition over `runs` alternating runs; each run's line is appended to `lines`."""
    from cell.config import CellConfig
    from cell.rtde_cell import launch_cell_controller

    rows: dict[str, dict[str, list[float]]] = {c: {} for c in CONDITIONS}
    with tempfile.TemporaryDirectory() as tmp, launch_cell_controller(CellConfig()):
        for k in range(runs):
            for condition in CONDITIONS:
                stats = one_run(condition, Path(tmp))
                lines.append(f"run {k + 1}/{runs} {condition}: " + ", ".join(f"{key} {v:.3f}" for key, v in stats.items()))
                print(lines[-1], flush=True)
                for key, v in stats.items():
                    rows[condition].setdefault(key, []).append(v)
    return {c: {key: float(np.median(v)) for key, v in r.items()} for c, r in rows.items()}


def report(med: dict[str, dict[str, float]], runs: int) -> str:
    base = med["no console"]
    lines = [f"servoJ period error over one cycle of `sim --through-rtde --parts {','.join(PARTS)}` at 500 Hz "
             f"(median of {runs} runs per condition, alternating; load average {os.getloadavg()[0]:.1f} on "
             f"{os.cpu_count()} CPUs)", "",
             "| metric | " + " | ".join(CONDITIONS) + " |", "|---|" + "---:|" * len(CONDITIONS)]
    for key, label in (("p50", "period error p50 (ms)"), ("p99", "period error p99 (ms)"),
                       ("max", "period error max (ms)"), ("std", "period error std (ms)"),
                       ("n", "periods")):
        lines.append(f"| {label} | " + " | ".join(f"{med[c][key]:.3f}" for c in CONDITIONS) + " |")
    for key, label in (("p99", "p99 vs no console"), ("std", "std vs no console")):
        lines.append(f"| {label} | " + " | ".join(f"{100 * (med[c][key] / base[key] - 1):+.1f} %" for c in CONDITIONS)
                     + " |")
    for key, label in (("live_fps", "live images received by the browser (/s)"),
                       ("live_published_fps", "live images published (/s)"),
                       ("decision_images", "decision images received"),
                       ("latency_p50_ms", "transition -> page p50 (ms)"),
                       ("latency_max_ms", "transition -> page max (ms)"),
                       ("hook_p99_us", "console's observers on the runner's thread p99 (us)"),
                       ("hook_max_us", "console's observers on the runner's thread max (us)")):
        lines.append(f"| {label} | " + " | ".join(f"{med[c][key]:.1f}" if key in med[c] else "-" for c in CONDITIONS)
                     + " |")
    return "\n".join(lines)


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
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None, help="also write the table here (markdown)")
    ap.add_argument("--screenshot", type=Path, default=None, help="only save the page's screenshot here")
    args = ap.parse_args()
    if args.screenshot is not None:
        screenshot(args.screenshot)
        return
    lines: list[str] = []
    table = report(jitter(args.runs, lines), args.runs)
    print(table)
    if args.out is not None:
        runs = "\n".join(f"    {line}" for line in lines)
        args.out.write_text(f"# Console vs control loop (issue 17)\n\n`python bench/bench_console.py --runs "
                            f"{args.runs}`\n\n{table}\n\nEach run:\n\n{runs}\n")


if __name__ == "__main__":
    main()
