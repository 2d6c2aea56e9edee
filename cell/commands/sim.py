"""`caliper-cell sim`: a dry run of the cell in MuJoCo, cycling until the table is clear."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from cell.console.options import ConsoleStartError, add_console_options, check_console_options, start_console
from cell.policies import class_policy_names, policies_help, policy_names, selection_policy
from motion.executed import KINDS

# wall time with --record / without (cell/video.py renders off the control loop, 10 fps): 27.3 s / 10.1 s
# on held-out scene 9000, throughput cycle at speed 1.0 (bench/bench_cell.py --record-cost, 2 shared
# cores, EGL, load average ~10; bench/reports/throughput.md)
RECORD_SLOWDOWN = 3


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim", help="dry-run the pick-and-point cycle in the MuJoCo cell (no hardware)",
        description="Build a simulated scene (by seed, or the paper's three deployment part sets), then run the real "
                    "cell state machine on the simulated arm of the configuration ([robot] model: UR5e by default, "
                    "or any row of motion/data/arms.toml) and D455: capture, CALIPER classification, hand-eye "
                    "back-projection with the calibration file (by default the shipped one of the simulated arm; one "
                    "made for another arm model is refused), ruckig trajectories to the part and the drop pose, "
                    "home. A part the cell is not sure of gets a second look from a view centred over it before "
                    "it is reported. After each pointing the part is taken away, as an operator would. Writes a "
                    "run directory with cycles.jsonl, annotated captures and summary.json (which names the arm, its "
                    "serial and the calibration file used). Each scene prints the "
                    "`caliper-cell sim --parts ... --seed ...` (or `--tier-image ...`) and `caliper-cell scene ...` "
                    "lines that rebuild it.")
    p.add_argument("--config", type=Path, default=None, help="cell TOML (default: the built-in defaults, a UR5e)")
    scene = p.add_mutually_exclusive_group()
    scene.add_argument("--paper-scenes", action="store_true",
                       help="run the paper's three part sets (7, 6, 5 parts: all 18 classes once), settled with "
                            "the paper's seeds 101, 202, 303, or with S, S+1, S+2 given --seed S")
    scene.add_argument("--parts", default=None, help="comma-separated classes for one scene")
    scene.add_argument("--tier-image", default=None, metavar="TIER:SEED:INDEX[:quick]",
                       help="run on the scene of image INDEX of tier RLI12 or Test of `caliper-cell tiers --seed SEED` "
                            "(:quick: of `tiers --quick`), e.g. Test:0:17: its parts at the poses the tier settled "
                            "them in, with its lighting; the arm, calibration and camera are this cell's (--config). "
                            "Give the dataset's --drop / --touching too; not with --seed")
    p.add_argument("--seed", type=int, default=None,
                   help="scene seed: with --parts the scene's seed (default 0); with --paper-scenes the first of "
                        "three (see there); alone, the paper's part set (S mod 3) + 1 settled with seed S "
                        "(default: paper scene 1, seed 101). Each scene prints the command that rebuilds it. "
                        "Not the dataset seed of `caliper-cell tiers` (see --tier-image)")
    p.add_argument("--drop", choices=("stable", "random"), default="stable",
                   help="stable: every part in its most stable pose (default); random: each part dropped at a random "
                        "orientation and settled by physics (gear hub up or down, nut on either face)")
    p.add_argument("--touching", action="store_true", help="place some parts against a neighbour (0-1 mm gap)")
    p.add_argument("--inventory", default=None, help="inventory directory (default: config / shipped)")
    p.add_argument("--calibration", default=None,
                   help="hand-eye calibration file (default: config / the shipped one of the configured arm)")
    p.add_argument("--speed", type=float, default=None, help="speed fraction 0 < f <= 1 (default: config)")
    p.add_argument("--policy", choices=policy_names(), default=None,
                   help=f"selection policy (default: the config's [recognition] selection_policy): {policies_help()}")
    p.add_argument("--request", default=None,
                   help=f"class to point at with --policy {' or '.join(class_policy_names())}")
    p.add_argument("--record", type=Path, default=None,
                   help="write an MP4 from the scene camera with annotations (renders a frame every 1/10 s of "
                        f"simulated motion: the run takes about {RECORD_SLOWDOWN}x as long)")
    p.add_argument("--runs-dir", type=Path, default=Path("runs"), help="where run directories go (default runs/)")
    p.add_argument("--report", type=Path, default=None, help="write the JSON summary here too")
    p.add_argument("--through-rtde", action="store_true",
                   help="drive the arm with the real driver (UrRtdeArm, ur-rtde client) through the loopback UR "
                        "controller (started on 127.0.0.1 for the run, with the scene robot's factory calibration) "
                        "instead of the in-process simulated arm; the camera follows the controller's joints")
    add_console_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import time
    from dataclasses import replace

    from cell.artifacts import ArtifactError, RunIdentity, calibration_path, load_cell_calibration, load_recognizer
    from cell.config import CellConfig, ConfigError, check_class_name, load_config, where_in_file
    from cell.cycle import CellRunner
    from cell.records import RunRecorder, new_run_dir, summary_table
    from cell.report import write_report
    from cell.sim_cell import build_sim_scene, device_seed, reproduce_commands, scene_plan, seed_fields, sim_devices
    from cell.video import SceneRecorder
    from sim.d455 import d455_intrinsics
    from sim.factory_calibration import sim_robot_serial
    from sim.world import SceneError

    try:
        config = load_config(args.config) if args.config else CellConfig()
        overrides = {}
        if args.speed is not None:
            overrides["speed_fraction"] = args.speed
        if args.policy:
            overrides["selection_policy"] = args.policy
        if args.request:
            overrides["requested_class"] = args.request
        if args.inventory is not None:
            overrides["inventory_dir"] = args.inventory
        if args.calibration is not None:
            overrides["calibration_file"] = args.calibration
        config = replace(config, **overrides)
        if not 0.0 < config.speed_fraction <= 1.0:
            raise ConfigError(f"--speed must be in (0, 1], got {config.speed_fraction}")
        needs_class = selection_policy(config.selection_policy).needs_class
        if needs_class and not config.requested_class:
            raise ConfigError(f"--policy {config.selection_policy} needs --request CLASS")
        if args.request and not needs_class:
            raise ConfigError(f"--request {args.request} is used only with --policy "
                              f"{' or '.join(class_policy_names())} (the policy here is {config.selection_policy}); "
                              "add it or drop --request")
        recognizer = load_recognizer(config.inventory_dir)
        if config.requested_class:
            check_class_name(config.requested_class, recognizer.class_names,
                             "--request" if args.request else where_in_file(args.config, "recognition",
                                                                            "requested_class"))
        calibration = load_cell_calibration(config, d455_intrinsics(*config.camera_resolution), simulated=True)
        if args.through_rtde and args.record:
            raise ConfigError("--record follows the in-process simulated arm; it cannot be combined with "
                              "--through-rtde (the arm then moves in the controller process)")
        scenes = scene_plan(args.parts, args.seed, args.paper_scenes, args.tier_image)
        if check_console_options(args):
            raise ConfigError(check_console_options(args))
    except (ConfigError, ArtifactError, SceneError, ValueError) as err:
        print(f"caliper-cell sim: {err}", file=sys.stderr)
        return 2

    identity = RunIdentity(config.robot_model, sim_robot_serial(config.robot_model),
                           calibration_path(config.calibration_file, config.robot_model), calibration)
    print(identity.line())
    run_dir = new_run_dir(args.runs_dir, "sim")
    cycles: list[dict] = []
    video = SceneRecorder(args.record) if args.record else None
    if video is not None:
        print(f"recording {args.record}: rendering the scene camera every 1/{video.fps:g} s of simulated motion makes "
              f"the run about {RECORD_SLOWDOWN}x slower (a progress line follows each scene)")
    summaries = []
    controller = console = None
    try:
        try:
            console = start_console(args, "sim", config.robot_model)
        except ConsoleStartError as err:
            print(f"caliper-cell sim: {err}", file=sys.stderr)
            return 2
        if args.through_rtde:
            from cell.rtde_cell import launch_cell_controller
            from sim.ur_controller import ControllerStartError

            try:
                controller = launch_cell_controller(config)
            except ControllerStartError as err:
                print(f"caliper-cell sim: {err}", file=sys.stderr)
                return 2
        for k, (classes, seed) in enumerate(scenes):
            print(scene_header(k, len(scenes), classes, seed, args))
            started = time.perf_counter()
            try:
                scene = build_sim_scene(classes, seed, config, drop=args.drop, touching=args.touching)
            except SceneError as err:
                print(f"caliper-cell sim: {err}", file=sys.stderr)
                return 2
            if args.through_rtde:
                from cell.rtde_cell import rtde_devices

                devices, arm, _ = rtde_devices(scene, config, recognizer, calibration.T_flange_cam,
                                               seed=device_seed(seed))
            else:
                devices, arm, _ = sim_devices(scene, config, recognizer, calibration.T_flange_cam,
                                              seed=device_seed(seed))
            runner = CellRunner(devices, config, RunRecorder(run_dir, scene=k + 1), identity=identity.to_dict())
            if console is not None:
                show_on_console(console, runner, scene, arm, args.through_rtde)
            if video is not None:
                video.attach(scene.world, runner, arm)
            rebuild = reproduce_commands(classes, seed, args.config, args.drop, args.touching)[0]
            summaries.append(dict(runner.run(), **seed_fields(seed), classes=list(classes), reproduce=rebuild))
            cycles.extend(runner.rec.cycles)
            print(scene_progress(k, len(scenes), summaries[-1], time.perf_counter() - started, video))
            if summaries[-1]["final_state"] == "STOPPED":
                break
    finally:
        if video is not None:
            video.close()
        if console is not None:
            console.close()
        if controller is not None:
            controller.stop()
    extra = {}
    if args.through_rtde:
        # how punctual the loopback controller was: a late one replays setpoints (violations)
        extra = {"arm": "UrRtdeArm via the loopback controller", "loopback_controller_timing": controller.timing()}
    summary = merge_summaries(summaries, run_dir, **identity.to_dict(), **extra)
    write_report(run_dir / "summary.json", summary)
    print(summary_table(cycles))
    print_summary(summary)
    if args.through_rtde:
        print_loopback_timing(summary["loopback_controller_timing"])
    if video is not None:
        print(f"video: {args.record} ({video.frames} frames at {video.fps:g} fps)")
    write_report(args.report, summary)
    if args.report is not None:
        print(f"report: {args.report}")
    return 0 if summary["final_state"] == "DONE" else 1


def show_on_console(console, runner, scene, arm, through_rtde: bool) -> None:
    """Steer `runner` from `console` and show the scene's live wrist camera there. The in-process
    simulated arm then moves in real time (a pause is something to see) and is paused through its
    flags; through the loopback controller the arm is the real driver's and the wrist view follows
    the joints the captures place it at."""
    if not through_rtde:
        arm.realtime = True
    console.attach(runner)
    console.show_live(scene.world)


def scene_header(k: int, n: int, classes, seed, args: argparse.Namespace) -> str:
    """The lines printed before scene k of n: its seed (cell.sim_cell.SceneSeed) and classes, and
    the commands that rebuild it (with the --config, --drop and --touching of `args`, the parsed
    `sim` options)."""
    from cell.sim_cell import reproduce_commands, seed_text

    sim_cmd, scene_cmd = reproduce_commands(classes, seed, args.config, args.drop, args.touching)
    return (f"scene {k + 1}/{n} ({seed_text(seed)}): {', '.join(classes)}\n"
            f"  rebuild it: {sim_cmd}\n"
            f"          or: {scene_cmd}")


def scene_progress(k: int, n: int, summary: dict, wall_s: float, video=None) -> str:
    """The line printed after scene k of n: its counts and the wall-clock time it took (s)."""
    line = (f"scene {k + 1}/{n} done in {wall_s:.0f} s (wall): identified {summary['identified']}/"
            f"{summary['parts_total']}, wrong {summary['wrong']}, not sure {summary['not_sure']}, "
            f"missed {summary['missed']}")
    return line + (f"; {video.frames} video frames so far" if video is not None else "")


def merge_summaries(summaries: list[dict], run_dir: Path, **extra) -> dict:
    """One summary over several scenes (the paper's deployment test). Each scene's counts add
    up (cell.cycle), so their totals do: identified + wrong + not_sure + missed == parts_total.
    `extra` are run-level fields (the arm and calibration, cell.artifacts.RunIdentity): stated
    once, not repeated per scene."""
    def total(key):
        return sum(s[key] or 0 for s in summaries)

    counts = {key: total(key) for key in ("parts_total", "identified", "wrong", "not_sure", "missed")}
    if counts["identified"] + counts["wrong"] + counts["not_sure"] + counts["missed"] != counts["parts_total"]:
        raise RuntimeError(f"the run report's part counts do not add up: {counts}")

    errors = [e for s in summaries for e in s.get("_pointing_errors_mm", [])]
    times = [t for s in summaries for t in s.get("_cycle_times_s", [])]
    return {
        "scenes": len(summaries), **counts, "pointed": total("pointed"),
        "second_looks": total("second_looks"), "second_look_resolved": total("second_look_resolved"),
        "second_looks_skipped": total("second_looks_skipped"),
        "pointing_error_mm_max": max(errors) if errors else None,
        "pointing_error_mm_median": float(np.median(errors)) if errors else None,
        "limit_violations": total("limit_violations"),
        "limit_violations_by_kind": {kind: sum(s["limit_violations_by_kind"][kind] for s in summaries)
                                     for kind in KINDS},
        "cycle_time_s_median": float(np.median(times)) if times else None,
        "state_time_s_median": _median_state_times(summaries),
        "faults": [f for s in summaries for f in s["faults"]],
        "final_state": "DONE" if all(s["final_state"] == "DONE" for s in summaries) else "STOPPED",
        "per_scene": [{k: v for k, v in s.items() if not k.startswith("_") and k not in extra} for s in summaries],
        "run_dir": str(run_dir), **extra,
    }


def _median_state_times(summaries: list[dict]) -> dict:
    merged: dict[str, list[float]] = {}
    for s in summaries:
        for state, values in s.get("_state_times_s", {}).items():
            merged.setdefault(state, []).extend(values)
    return {state: float(np.median(v)) for state, v in merged.items()}


def _mm(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def print_loopback_timing(timing: dict | None) -> None:
    """One line on how punctually the loopback controller's 2 ms loop ran (a real controller is
    never late; this one shares the host's CPUs, and a late cycle replays the last setpoint)."""
    from sim.ur_controller.loop_timing import describe_timing

    note = (": acceleration violations through rtde on this host can be its lateness, not the plans "
            "(bench/reports/throughput.md, round 4)" if timing and timing["very_late"] else "")
    print(f"loopback controller: {describe_timing(timing)}{note}")


def print_summary(summary: dict) -> None:
    print(f"identified {summary['identified']}/{summary['parts_total']}, wrong {summary['wrong']}, "
          f"not sure {summary['not_sure']}, missed {summary['missed']} (second looks {summary['second_looks']}, "
          f"{summary['second_look_resolved']} made sure); "
          f"pointing error median {_mm(summary['pointing_error_mm_median'])} mm, max {_mm(summary['pointing_error_mm_max'])} mm; limit violations {summary['limit_violations']}; "
          f"faults {len(summary['faults'])}")
    print(f"run directory: {summary['run_dir']}")
