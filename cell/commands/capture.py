"""`caliper-cell capture`: record RGB-D frames of the live camera into the benchmark layout, with proposed masks."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "capture", help="record RGB-D images from the cell's camera into the benchmark layout, with proposed masks",
        description="Take frames with the wrist camera (from home, or where the arm stands with --here) and write "
                    "them to --out in the benchmark layout (rgb/, 16-bit depth/, intrinsics.json, annotations.json; "
                    "perception/benchmark/LAYOUT.md), each with the segmenter's masks as proposed COCO annotations "
                    "(category unlabelled_gear / _nut / _screw) and the flange pose it was taken from. Rename or "
                    "correct the masks in any COCO tool and the folder is a tier for `caliper-cell eval` or "
                    "`caliper-cell enroll --images`. Runs again into the same folder append. On hardware the "
                    "preflight runs first; between frames you rearrange the parts (Enter = next frame, q = stop).")
    p.add_argument("--config", type=Path, default=None, help="cell TOML (required on hardware)")
    p.add_argument("--out", type=Path, required=True, help="folder to write (created, or appended to)")
    p.add_argument("--count", type=int, default=1, help="frames to take (default 1)")
    p.add_argument("--here", action="store_true", help="capture where the arm stands instead of moving home first")
    p.add_argument("--inventory", type=Path, default=None,
                   help="inventory whose segmenter proposes the masks (default: config / shipped)")
    p.add_argument("--sim", action="store_true", help="capture in the MuJoCo cell (no hardware)")
    p.add_argument("--parts", default=None, help="with --sim: comma-separated classes on the table (as `sim --parts`)")
    p.add_argument("--seed", type=int, default=None, help="with --sim: the scene seed (as `sim --seed`)")
    p.add_argument("--yes", action="store_true", help="on hardware: answer yes to the preflight's questions")
    p.add_argument("--report", type=Path, default=None, help="write the JSON summary here too")
    p.set_defaults(func=run)


def next_frame_prompt(k: int) -> bool:
    """Between frames: wait for the operator (Enter = take frame k, q = stop); no terminal: go on."""
    if not sys.stdin or not sys.stdin.isatty():
        return True
    return input(f"Rearrange the parts for frame {k + 1}, then [Enter = capture, q = stop] ").strip().lower() not in ("q",
                                                                                                             "quit")


def run(args: argparse.Namespace) -> int:
    from cell.artifacts import ArtifactError, load_cell_calibration, load_recognizer
    from cell.capture import CaptureRoutine
    from cell.config import CellConfig, ConfigError, load_config
    from cell.cycle import CellFault
    from cell.preflight import PreflightFailed
    from cell.report import write_report
    from motion.arm import ArmError
    from motion.errors import PlanRejected
    from perception.frames import CameraError, CameraTimeout
    from sim.world import SceneError

    if not args.sim and (args.parts or args.seed is not None):
        print("caliper-cell capture: --parts and --seed go with --sim", file=sys.stderr)
        return 2
    if args.count < 1:
        print(f"caliper-cell capture: --count must be at least 1, got {args.count}", file=sys.stderr)
        return 2
    scene = None
    try:
        if args.sim:
            from cell.sim_cell import build_sim_scene, scene_plan, sim_devices
            from sim.d455 import d455_intrinsics

            config = load_config(args.config) if args.config else CellConfig()
            recognizer = load_recognizer(str(args.inventory or config.inventory_dir or ""))
            calibration = load_cell_calibration(config, d455_intrinsics(*config.camera_resolution), simulated=True)
            [(classes, seed)] = scene_plan(args.parts, args.seed)
            scene = build_sim_scene(classes, seed, config)
            devices, _, _ = sim_devices(scene, config, recognizer, calibration.T_flange_cam, seed=seed)
            next_frame = None
        else:
            from cell.hardware_cell import hardware_devices

            if args.config is None:
                raise ConfigError("on hardware capture needs --config cell.toml (or --sim for the simulated cell)")
            recognizer = load_recognizer(str(args.inventory or load_config(args.config).inventory_dir or ""))
            devices, config = hardware_devices(args.config, recognizer, args.yes, "capture", move_home=not args.here)
            next_frame = next_frame_prompt
        written = CaptureRoutine(devices, config, args.out, args.count, at_home=not args.here,
                                 next_frame=next_frame).run()
    except (ConfigError, ArtifactError, SceneError, ValueError, ImportError, PreflightFailed, CameraError,
            CameraTimeout, CellFault, PlanRejected, ArmError) as err:
        print(f"caliper-cell capture: {err}", file=sys.stderr)
        return 2
    finally:
        if scene is not None:
            scene.world.close()
    summary = {"out": str(args.out), "images": [im["file_name"] for im in written],
               "proposed_masks": sum(im["proposed_masks"] for im in written)}
    print(f"{len(written)} frame(s), {summary['proposed_masks']} proposed masks -> {args.out} (annotations.json: "
          "rename the unlabelled_* categories to the fine classes, or fix the masks, in any COCO tool)")
    write_report(args.report, summary)
    return 0
