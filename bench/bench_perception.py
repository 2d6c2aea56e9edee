"""Per-scene CPU latency of CALIPER recognition, split into segment / embed / score+fuse, and
appearance-only vs fused accuracy of the offline backbone candidates, on analytic RGB-D scenes
(perception.synth; no sim/ needed).

    python bench/bench_perception.py [--parts 10] [--runs 5] [--no-vit]

Backbones timed: every offline registry backbone, and a ViT-B/14-shaped ONNX with random
weights (DINOv2's I/O contract: [N, 3, 224, 224] -> [N, 768] CLS), built here with torch and
written to a temporary directory (never committed). Prints medians over --runs.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

import numpy as np

from perception.backbone_onnx import Dinov2OnnxBackbone, export_onnx_encoder
from perception.builtin_models import make_backbone, offline_backbone_names
from perception.inventory import Inventory
from perception.recognizer import Recognizer
from perception.segment_depth import DepthSegmenter
from perception.synth import SynthPart, default_intrinsics, look_down_pose, render_scene

K = default_intrinsics(1280, 720)
GREY = (170, 170, 180)
CLASSES = {  # name: (coarse, kind, size, colour): a scale-degenerate screw pair plus distinct parts
    "screw_m14": ("screw", "cylinder", (0.050, 0.005), GREY),
    "screw_m20": ("screw", "cylinder", (0.070, 0.007), GREY),
    "screw_long": ("screw", "cylinder", (0.090, 0.005), (150, 150, 160)),
    "nut_gold": ("nut", "box", (0.030, 0.030, 0.012), (210, 160, 40)),
    "nut_small": ("nut", "box", (0.020, 0.020, 0.010), (200, 170, 60)),
    "plate_blue": ("gear", "box", (0.050, 0.040, 0.006), (50, 80, 200)),
    "plate_red": ("gear", "box", (0.045, 0.045, 0.006), (200, 50, 50)),
}


def _part(name, xy, yaw):
    _, kind, size, rgb = CLASSES[name]
    return SynthPart(kind, size, xy, yaw, rgb)


def _views(name, n, rng):
    frames, masks = [], []
    for _ in range(n):
        frame, ids = render_scene(K, look_down_pose(rng.uniform(0.35, 0.5), rng.uniform(0, 0.3)),
                                  [_part(name, tuple(rng.uniform(-0.05, 0.05, 2)), rng.uniform(0, np.pi))],
                                  depth_noise_m=0.0005, rng=rng)
        frames.append(frame)
        masks.append(ids == 1)
    return frames, masks


def _scene(n_parts, rng):
    names = list(CLASSES)
    grid = [(x, y) for x in np.linspace(-0.16, 0.16, 5) for y in (-0.07, 0.07)]
    chosen = [names[i % len(names)] for i in range(n_parts)]
    parts = [_part(n, tuple(np.add(grid[i], rng.uniform(-0.01, 0.01, 2))), rng.uniform(0, np.pi))
             for i, n in enumerate(chosen)]
    frame, ids = render_scene(K, look_down_pose(0.45, 0.1), parts, depth_noise_m=0.0005, rng=rng)
    return frame, ids, chosen


def _vit_b14(tmp: Path) -> Dinov2OnnxBackbone:
    import torch
    from torch import nn

    class ViTB14(nn.Module):
        def __init__(self):
            super().__init__()
            self.patch = nn.Conv2d(3, 768, 14, 14)
            self.cls = nn.Parameter(torch.zeros(1, 1, 768))
            self.pos = nn.Parameter(torch.randn(1, 257, 768) * 0.02)
            layer = nn.TransformerEncoderLayer(768, 12, 3072, dropout=0.0, activation="gelu",
                                               batch_first=True, norm_first=True)
            self.blocks = nn.TransformerEncoder(layer, 12, enable_nested_tensor=False)
            self.norm = nn.LayerNorm(768)

        def forward(self, x):
            t = self.patch(x).flatten(2).transpose(1, 2)
            t = torch.cat([self.cls.expand(t.shape[0], -1, -1), t], 1) + self.pos
            return self.norm(self.blocks(t))[:, 0]

    torch.manual_seed(0)
    path = tmp / "vitb14_random.onnx"
    export_onnx_encoder(ViTB14().eval(), path, 224, atol=1e-3, rtol=1e-2)
    return Dinov2OnnxBackbone(path, "vitb14")


def _build(backbone, tmp: Path, rng) -> Recognizer:
    root = tmp / f"inv_{backbone.name}"
    Inventory.create(root, backbone.identity)
    rec = Recognizer.load(root, backbone=backbone, segmenter=DepthSegmenter())
    for name, (coarse, *_rest) in CLASSES.items():
        rec.enroll(name, coarse, *_views(name, 5, rng))
    return rec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--parts", type=int, default=10)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--accuracy-scenes", type=int, default=6)
    ap.add_argument("--no-vit", action="store_true")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    scenes = [_scene(args.parts, rng) for _ in range(max(args.runs, args.accuracy_scenes))]
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        backbones = [make_backbone(n) for n in offline_backbone_names()]
        if not args.no_vit:
            backbones.append(_vit_b14(tmp))
        print(f"{'backbone':<16} {'segment ms':>10} {'embed ms':>9} {'score+fuse ms':>13} {'total ms':>9} "
              f"{'non-backbone %':>14} {'app. acc':>8} {'fused acc':>9}")
        for bb in backbones:
            rec = _build(bb, tmp, np.random.default_rng(1))
            times = {"segment": [], "embed": [], "score_fuse": []}
            ok_app = ok = total = 0
            for i, (frame, ids, chosen) in enumerate(scenes):
                out = rec.recognize(frame)
                if i < args.runs:
                    for k in times:
                        times[k].append(rec.last_timing[k])
                if i < args.accuracy_scenes:
                    for r in out:
                        gt = chosen[np.bincount(ids[r.mask].ravel(), minlength=len(chosen) + 1)[1:].argmax()]
                        total += 1
                        ok += r.fine_class == gt
                        ok_app += max(r.appearance, key=r.appearance.get) == gt
            med = {k: 1000 * statistics.median(v) for k, v in times.items()}
            tot = sum(med.values())
            print(f"{bb.name:<16} {med['segment']:>10.1f} {med['embed']:>9.1f} {med['score_fuse']:>13.1f} "
                  f"{tot:>9.1f} {100 * (med['segment'] + med['score_fuse']) / tot:>13.1f}% "
                  f"{ok_app / max(total, 1):>8.3f} {ok / max(total, 1):>9.3f}")
    print(f"({args.parts} parts per 1280x720 scene, median of {args.runs} scenes; accuracy over "
          f"{args.accuracy_scenes} scenes, {len(CLASSES)} classes enrolled from 5 views each; 'embed' includes "
          "cropping, 'score+fuse' includes the metric measurement)")


if __name__ == "__main__":
    main()
