"""Cell dry-run benchmark: parts per hour of the stop-and-go cycle against the throughput cycle
(`[cycle] mode`), at speed fractions 0.5 and 1.0, over seeded scenes, with each state's share of
the time, the accuracy of the same runs, the real-time factor, and what `--record` costs.

Run: python bench/bench_cell.py [--seeds tune|report] [--n-seeds N] [--through-rtde] [--record-cost]
The scenes: paper part set (S mod 3) + 1 settled with seed S (`caliper-cell sim --seed S`) for
every S of bench/seeds.py's TUNE_DEPLOY (tune) or THROUGHPUT_DEPLOY (report) seeds. Every mode
and speed runs the same scenes, so the rows differ only by the cycle and the speed.

A run's time is the sum of its cycles' times: the arm's motion in simulated time (the executed
plans' durations), plus the wall time of the computing states (capture, classification,
selection, back-projection, planning, re-check) less the simulated camera's CPU renders, plus
the D455's own latency in simulated time for each frame rendered for a capture (two frame
periods at 30 fps; `sim.sim_camera.SimCamera`): the cell's own computing stays in wall time on
this machine (so it depends on its load), the simulator's camera cost does not, and the renders'
wall time is printed beside it (with the s/part it would give), not hidden. s/part is the run's
time over the parts pointed at, parts/h its inverse, and the median is over the parts' own cycle
records (a throughput cycle record also carries the move home and the capture that preceded
it). RTF = the run's time / the wall time it took. --through-rtde adds the throughput cycle at each speed driven through the real ur-rtde
driver and the loopback controller (its own process, real time). --record-cost runs the first
scene once more with and once without `caliper-cell sim --record`'s SceneRecorder attached.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cell.artifacts import load_cell_calibration, load_recognizer
from cell.config import CYCLE_MODES, CellConfig
from cell.cycle import CellRunner, state_seconds
from cell.records import RunRecorder, new_run_dir
from cell.sim_cell import build_sim_scene, sim_devices
from cell.states import State
from sim.d455 import d455_intrinsics
from sim.scenes import PAPER_SCENES

sys.path.insert(0, str(Path(__file__).resolve().parent))
from host_cpu import CpuTimes, cpu_shares  # noqa: E402
from seeds import THROUGHPUT_DEPLOY_SEEDS, TUNE_DEPLOY_SEEDS  # noqa: E402

SPEEDS = (0.5, 1.0)
SPLIT = ("motion_time_s", "compute_time_s", "camera_time_s", "sim_render_s")
POINTED = ("identified", "wrong", "pointed")


@dataclass
class Row:
    """One mode at one speed over every scene: counts, times (s) and per-state totals (s)."""

    mode: str
    speed: float
    arm: str = "SimArm"
    parts_total: int = 0
    identified: int = 0
    wrong: int = 0
    not_sure: int = 0
    missed: int = 0
    limit_violations: int = 0
    faults: int = 0
    run_time_s: float = 0.0
    split_s: dict = field(default_factory=dict)    # run_time_s's parts (cell.cycle summary) and the renders
    violations_by_kind: dict = field(default_factory=dict)
    wall_s: float = 0.0
    errors_mm: list = field(default_factory=list)
    part_times_s: list = field(default_factory=list)
    state_s: dict = field(default_factory=dict)
    scenes: list = field(default_factory=list)     # per scene: seed, run time (s), parts pointed at, wall (s)
    host_cpu: dict | None = None                   # the host's CPU shares over the row (host_cpu.cpu_shares)
    controller_timing: dict | None = None          # through rtde: the loopback loop's punctuality

    def add(self, summary: dict, cycles: list[dict], wall_s: float, seed: int, host_cpu: dict | None) -> None:
        for key in ("parts_total", "identified", "wrong", "not_sure", "missed", "limit_violations"):
            setattr(self, key, getattr(self, key) + (summary[key] or 0))
        self.faults += len(summary["faults"])
        self.run_time_s += summary["run_time_s"]
        for key in SPLIT:
            self.split_s[key] = self.split_s.get(key, 0.0) + summary[key]
        for kind, n in summary["limit_violations_by_kind"].items():
            self.violations_by_kind[kind] = self.violations_by_kind.get(kind, 0) + n
        self.scenes.append({"seed": seed, "run_time_s": summary["run_time_s"], "pointed": summary["pointed"],
                            "identified": summary["identified"], "wall_s": wall_s,
                            "limit_violations": summary["limit_violations"], "host_cpu": host_cpu})
        self.wall_s += wall_s
        self.errors_mm += summary["_pointing_errors_mm"]
        self.part_times_s += [c["cycle_time_s"] for c in cycles if c["outcome"] in POINTED]
        in_process = self.arm == "SimArm"    # else the loopback controller moves the arm, in real time
        for c in cycles:
            for s in c["states"]:
                self.state_s[s["state"]] = self.state_s.get(s["state"], 0.0) + state_seconds(s, in_process)

    @property
    def pointed(self) -> int:
        return self.identified + self.wrong

    @property
    def s_per_part(self) -> float:
        return self.run_time_s / self.pointed if self.pointed else float("nan")

    def to_dict(self) -> dict:
        total = sum(self.state_s.values()) or 1.0
        return {
            "mode": self.mode, "speed": self.speed, "arm": self.arm, "parts_total": self.parts_total,
            "identified": self.identified, "wrong": self.wrong, "not_sure": self.not_sure, "missed": self.missed,
            "identified_pct": 100.0 * self.identified / self.parts_total if self.parts_total else None,
            "pointing_error_mm_max": max(self.errors_mm, default=None),
            "pointing_error_mm_median": float(np.median(self.errors_mm)) if self.errors_mm else None,
            "limit_violations": self.limit_violations, "limit_violations_by_kind": self.violations_by_kind,
            "faults": self.faults,
            "s_per_part": self.s_per_part,
            **{f"{key[:-2]}_s_per_part": v / self.pointed if self.pointed else None for key, v in self.split_s.items()},
            "s_per_part_with_renders": ((self.run_time_s - self.split_s.get("camera_time_s", 0.0)
                                         + self.split_s.get("sim_render_s", 0.0)) / self.pointed
                                        if self.pointed else None), "parts_per_hour": 3600.0 / self.s_per_part if self.pointed else None,
            "cycle_s_median": float(np.median(self.part_times_s)) if self.part_times_s else None,
            "run_time_s": self.run_time_s, "wall_s": self.wall_s, "rtf": self.run_time_s / self.wall_s,
            "state_share": {k: v / total for k, v in sorted(self.state_s.items(), key=lambda kv: -kv[1])},
            "scenes": self.scenes, "host_cpu": self.host_cpu, "controller_timing": self.controller_timing,
        }


def scenes(seed_set: str, n: int | None) -> list[tuple[tuple[str, ...], int]]:
    seeds = {"tune": TUNE_DEPLOY_SEEDS, "report": THROUGHPUT_DEPLOY_SEEDS}[seed_set]
    seeds = seeds[:n] if n else seeds
    return [(tuple(PAPER_SCENES[s % len(PAPER_SCENES)]), s) for s in seeds]


def run_one(cfg: CellConfig, classes, seed: int, recognizer, T_flange_cam, work: Path, rtde: str = "",
            video_path: Path | None = None) -> tuple[dict, list[dict], float, int]:
    """One scene: (summary, cycle records, wall s, video frames); `rtde`: the loopback controller's
    host to drive the arm through ("" = the in-process SimArm)."""
    scene = build_sim_scene(classes, seed, cfg)
    try:
        if rtde:
            from cell.rtde_cell import rtde_devices

            devices, arm, _ = rtde_devices(scene, cfg, recognizer, T_flange_cam, seed=seed, host=rtde)
        else:
            devices, arm, _ = sim_devices(scene, cfg, recognizer, T_flange_cam, seed=seed)
        runner = CellRunner(devices, cfg, RunRecorder(new_run_dir(work, f"{cfg.cycle_mode}-{cfg.speed_fraction}")),
                            log=lambda _m: None)
        video = None
        if video_path is not None:
            from cell.video import SceneRecorder

            video = SceneRecorder(video_path)
            video.attach(scene.world, runner, arm)
        wall0 = time.perf_counter()
        try:
            summary = runner.run()
        finally:
            if video is not None:
                video.close()
        return summary, runner.rec.cycles, time.perf_counter() - wall0, video.frames if video else 0
    finally:
        scene.world.close()


def table(rows: list[dict]) -> str:
    head = (f"| {'cycle':<11} | {'arm':<9} | speed | s/part | median s | parts/h | identified | wrong | not sure | "
            f"missed | err max mm | violations | faults | RTF |")
    lines = [head, "|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|"]
    for r in rows:
        lines.append(f"| {r['mode']:<11} | {r['arm']:<9} | {r['speed']:>5.2f} | {r['s_per_part']:>6.2f} | "
                     f"{r['cycle_s_median']:>8.2f} | {r['parts_per_hour']:>7.0f} | "
                     f"{r['identified']:>4d}/{r['parts_total']:<3d} {r['identified_pct']:>3.0f}% | {r['wrong']:>5d} | "
                     f"{r['not_sure']:>8d} | {r['missed']:>6d} | {r['pointing_error_mm_max']:>10.2f} | "
                     f"{r['limit_violations']:>10d} | {r['faults']:>6d} | {r['rtf']:>3.1f} |")
    return "\n".join(lines)


def split(rows: list[dict]) -> str:
    """Per part: the arm's motion (simulated), the cell's computing (wall, renders out), the
    D455's latency (simulated), s/part (their sum); the simulated camera's renders (wall, not
    counted) and the s/part counting them instead of the D455's latency."""
    lines = ["| cycle | arm | speed | motion s/part (sim) | computing s/part (wall) | camera s/part (D455, sim) | "
             "s/part | sim renders s/part (wall, not counted) | s/part with the renders instead |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['mode']} | {r['arm']} | {r['speed']:.2f} | {r['motion_time_s_per_part']:.2f} | "
                     f"{r['compute_time_s_per_part']:.2f} | {r['camera_time_s_per_part']:.2f} | {r['s_per_part']:.2f} | "
                     f"{r['sim_render_s_per_part']:.2f} | {r['s_per_part_with_renders']:.2f} |")
    return "\n".join(lines)


def shares(rows: list[dict]) -> str:
    states = [s.value for s in State if any(s.value in r["state_share"] for r in rows)]
    states = [s for s in states if max(r["state_share"].get(s, 0.0) for r in rows) >= 0.005]
    head = "| cycle | arm | speed | " + " | ".join(states) + " |"
    lines = [head, "|" + "|".join("---" for _ in range(3 + len(states))) + "|"]
    for r in rows:
        lines.append(f"| {r['mode']} | {r['arm']} | {r['speed']:.2f} | "
                     + " | ".join(f"{100 * r['state_share'].get(s, 0.0):.0f}%" for s in states) + " |")
    return "\n".join(lines)


def host(rows: list[dict]) -> str:
    """The host's CPU over each row (busy, idle, stolen by the hypervisor) and, through rtde, how
    punctually the loopback controller's 2 ms loop ran: a real controller is never late."""
    lines = ["| cycle | arm | speed | host busy | idle | steal | scenes' steal min-max | controller cycles "
             "late > 2 ms | > 6 ms | latest ms | violations |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cpu, t = r["host_cpu"] or {}, r["controller_timing"]
        steals = [x["host_cpu"]["steal"] for x in r["scenes"] if x["host_cpu"]]
        pct = {k: f"{100 * v:.0f} %" for k, v in cpu.items()}
        loop = (f"{t['late']} of {t['cycles']} | {t['very_late']} | {1e3 * t['worst_s']:.0f}" if t else "- | - | -")
        span = f"{100 * min(steals):.0f}-{100 * max(steals):.0f} %" if steals else "n/a"
        lines.append(f"| {r['mode']} | {r['arm']} | {r['speed']:.2f} | {pct.get('busy', 'n/a')} | "
                     f"{pct.get('idle', 'n/a')} | {pct.get('steal', 'n/a')} | {span} | {loop} | {r['limit_violations']} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", choices=("tune", "report"), default="tune",
                    help="TUNE_DEPLOY (default) or THROUGHPUT_DEPLOY, the held-out seeds of bench/seeds.py")
    ap.add_argument("--n-seeds", type=int, default=None, help="only the first N seeds of the set")
    ap.add_argument("--modes", nargs="+", choices=CYCLE_MODES, default=list(CYCLE_MODES))
    ap.add_argument("--speeds", nargs="+", type=float, default=list(SPEEDS))
    ap.add_argument("--through-rtde", action="store_true",
                    help="also run the throughput cycle through the ur-rtde driver and the loopback controller")
    ap.add_argument("--rtde-seeds", type=int, default=None, help="only the first N scenes through rtde")
    ap.add_argument("--rtde-host", default="127.0.0.2",
                    help="the loopback controller's address (default 127.0.0.2: beside a controller on 127.0.0.1)")
    ap.add_argument("--record-cost", action="store_true", help="measure --record's cost on the first scene")
    ap.add_argument("--inventory", default="")
    ap.add_argument("--calibration", default="")
    ap.add_argument("--json", type=Path, default=None, help="write every row here")
    args = ap.parse_args()
    base = CellConfig(inventory_dir=args.inventory, calibration_file=args.calibration)
    recognizer = load_recognizer(base.inventory_dir)
    T_flange_cam = load_cell_calibration(base, d455_intrinsics(*base.camera_resolution), simulated=True).T_flange_cam
    jobs = scenes(args.seeds, args.n_seeds)
    work = Path(tempfile.mkdtemp(prefix="bench_cell_"))
    print(f"{len(jobs)} scenes ({args.seeds} seeds {jobs[0][1]}..{jobs[-1][1]}), runs in {work}", flush=True)
    rows = []
    plan = [(m, f, "", jobs) for m in args.modes for f in args.speeds]
    if args.through_rtde:
        plan += [("throughput", f, args.rtde_host, jobs[:args.rtde_seeds] if args.rtde_seeds else jobs)
                 for f in args.speeds]
    for mode, speed, rtde, scene_jobs in plan:
        cfg = replace(base, speed_fraction=speed, cycle_mode=mode)
        row = Row(mode, speed, arm="UrRtdeArm" if rtde else "SimArm")
        controller = None
        cpu_row = CpuTimes.read()
        if rtde:
            from cell.rtde_cell import launch_cell_controller

            controller = launch_cell_controller(cfg, host=rtde)
        try:
            for classes, seed in scene_jobs:
                cpu_scene = CpuTimes.read()
                summary, cycles, wall, _ = run_one(cfg, classes, seed, recognizer, T_flange_cam, work, rtde=rtde)
                row.add(summary, cycles, wall, seed, cpu_shares(cpu_scene, CpuTimes.read()))
        finally:
            if controller is not None:
                controller.stop()
                row.controller_timing = controller.timing()
        row.host_cpu = cpu_shares(cpu_row, CpuTimes.read())
        rows.append(row.to_dict())
        r = rows[-1]
        print(f"{mode:<11} {row.arm:<9} speed {speed:.2f}: {r['s_per_part']:.2f} s/part, {r['parts_per_hour']:.0f} "
              f"parts/h, identified {r['identified']}/{r['parts_total']}, wrong {r['wrong']}, violations "
              f"{r['limit_violations']}, RTF {r['rtf']:.1f}", flush=True)
    print()
    print(table(rows))
    print()
    print("per part, the run's time split (motion simulated, computing wall less the simulated camera's renders, "
          "camera the D455's latency simulated):")
    print(split(rows))
    print()
    print("limit violations of the executed motion, by kind:")
    for r in rows:
        print(f"  {r['mode']} {r['arm']} speed {r['speed']:.2f}: {r['limit_violations_by_kind']}")
    print()
    print("the host's CPU over each row (steal: time the hypervisor gave this VM's CPUs to others) and the "
          "loopback controller's punctuality:")
    print(host(rows))
    print()
    print("each state's share of the run's time (motion simulated, computing wall less renders plus the D455's latency):")
    print(shares(rows))
    for r in rows:
        if r["arm"] == "SimArm":
            continue
        seeds = {x["seed"] for x in r["scenes"]}
        sim = next((x for x in rows if x["arm"] == "SimArm" and x["mode"] == r["mode"] and x["speed"] == r["speed"]), None)
        if sim is not None:
            same = [x for x in sim["scenes"] if x["seed"] in seeds]
            s_sim = sum(x["run_time_s"] for x in same) / max(1, sum(x["pointed"] for x in same))
            r["in_process_s_per_part_same_scenes"] = s_sim
            print(f"through rtde, {r['mode']} at {r['speed']:.2f}: {r['s_per_part']:.2f} s/part against {s_sim:.2f} "
                  f"in-process on the same {len(seeds)} scenes ({100 * (r['s_per_part'] / s_sim - 1):+.1f} %)")
    record = None
    if args.record_cost:
        cfg = replace(base, speed_fraction=1.0, cycle_mode="throughput")
        (classes, seed), times = jobs[0], {}
        for label, path in (("without", None), ("with", work / "record.mp4")):
            summary, _, wall, frames = run_one(cfg, classes, seed, recognizer, T_flange_cam, work, video_path=path)
            times[label] = (wall, summary["run_time_s"], frames)
        record = {"scene_seed": seed, "wall_without_s": times["without"][0], "wall_with_s": times["with"][0],
                  "frames": times["with"][2], "slowdown": times["with"][0] / times["without"][0]}
        print(f"\n--record (throughput, speed 1.0, scene seed {seed}): wall {record['wall_without_s']:.1f} s without, "
              f"{record['wall_with_s']:.1f} s with ({record['frames']} frames): {record['slowdown']:.1f}x")
    if args.json is not None:
        args.json.write_text(json.dumps({"seeds": args.seeds, "scenes": [s for _, s in jobs], "rows": rows,
                                         "record": record}, indent=1))


if __name__ == "__main__":
    main()
