"""`caliper-cell scene`: build a seeded simulated scene and save what the wrist camera sees."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "scene", help="render a seeded simulated scene (RGB, depth, ground truth) to a folder",
        description="Drop parts on the simulated table by seed, settle them with physics, and save the wrist "
                    "camera's RGB (PNG), depth (16-bit PNG, millimetres), instance ids, an outside view and "
                    "the ground truth (JSON), in the benchmark layout. No hardware needed.")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    p.add_argument("--parts", default=None,
                   help="comma-separated class names (default: one of the paper's deployment scenes, by seed)")
    p.add_argument("--resolution", default="1280x720", help="wrist camera WxH, 16:9 (default 1280x720)")
    p.add_argument("--no-noise", action="store_true", help="save clean renders (no depth-noise model)")
    p.add_argument("--out", type=Path, default=Path("runs/scene"),
                   help="output folder (default runs/scene): rgb/, depth/ (16-bit mm), instance_ids/, "
                        "intrinsics.json, truth.json, outside_view.png; `caliper-cell recognize` reads it")
    p.add_argument("--report", type=Path, default=None, help="write a JSON summary to this file")
    p.set_defaults(func=run)


def parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as err:
        raise SystemExit(f"--resolution must look like 1280x720, got {text!r}") from err
    return w, h


def run(args: argparse.Namespace) -> int:
    import cv2

    from cell.report import write_report
    from sim.d455 import DepthNoiseModel
    from sim.scenes import PAPER_SCENES, generate_scene
    from sim.sim_camera import SimCamera
    from sim.world import SCENE_CAMERA, SceneError

    classes = args.parts.split(",") if args.parts else list(PAPER_SCENES[args.seed % len(PAPER_SCENES)])
    try:
        scene = generate_scene(classes, np.random.default_rng(args.seed), seed=args.seed,
                               resolution=parse_resolution(args.resolution))
    except (SceneError, ValueError) as err:
        raise SystemExit(f"caliper-cell scene: {err}") from err
    cam = SimCamera(scene.world, np.random.default_rng(args.seed + 1),
                    noise=None if args.no_noise else DepthNoiseModel())
    cam.start()
    frame = cam.capture()
    out = args.out
    from perception.benchmark.layout import write_depth, write_intrinsics, write_rgb

    name = f"seed{args.seed:04d}.png"
    for sub in ("rgb", "depth", "instance_ids"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    write_rgb(out / "rgb" / name, frame.rgb)
    write_depth(out / "depth" / name, frame.depth)
    write_intrinsics(out / "intrinsics.json", frame.intrinsics)
    cv2.imwrite(str(out / "instance_ids" / name), (frame.meta["instance_ids"].astype(np.int32) + 1).astype(np.uint16))
    outside, _, _ = scene.world.render(SCENE_CAMERA, depth=False, segmentation=False)
    cv2.imwrite(str(out / "outside_view.png"), cv2.cvtColor(outside, cv2.COLOR_RGB2BGR))
    truth = {
        "seed": args.seed, "intrinsics": frame.intrinsics.to_dict(), "q_rad": frame.q.tolist(),
        "T_world_cam": frame.meta["T_world_cam"].tolist(),
        "parts": [{"index": t.index, "class": t.cls, "coarse": t.coarse, "T_world_part": t.T_world_part.tolist(),
                   "visible_fraction": t.visible_fraction} for t in scene.truths],
        "files": {"rgb": f"rgb/{name}", "depth": f"depth/{name} (uint16 millimetres, 0 = invalid)",
                  "instance_ids": f"instance_ids/{name} (uint16, 0 = no part, k + 1 = part k)"},
    }
    (out / "truth.json").write_text(json.dumps(truth, indent=2))
    print(f"scene seed {args.seed}: {len(scene.truths)} parts ({', '.join(classes)}) -> {out}/")
    write_report(args.report, {"seed": args.seed, "parts": classes, "out_dir": str(out)})
    return 0
