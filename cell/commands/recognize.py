"""`caliper-cell recognize`: run CALIPER on saved RGB-D images and write annotated PNGs + JSON."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "recognize", help="recognise parts in saved RGB-D images (annotated PNG + JSON per image)",
        description="IMAGE_OR_DIR is a colour PNG whose depth (16-bit PNG, millimetres, same stem) lies in a "
                    "sibling depth/ folder, or a folder with rgb/ and depth/ (the benchmark layout, "
                    "perception/benchmark/LAYOUT.md). Intrinsics come from --intrinsics or the nearest "
                    "intrinsics.json. Boxes: green = sure, orange = not sure (the cell would not point at it).")
    p.add_argument("image_or_dir", type=Path)
    p.add_argument("--inventory", default="", help="inventory directory (default: the shipped one)")
    p.add_argument("--intrinsics", type=Path, default=None, help="intrinsics JSON (fx, fy, cx, cy, width, height)")
    p.add_argument("--out", type=Path, default=Path("runs/recognize"), help="output folder (default runs/recognize)")
    p.add_argument("--min-margin", type=float, default=0.02, help="'sure' floor on the fused score margin")
    p.add_argument("--min-posterior", type=float, default=0.5, help="'sure' floor on the class posterior")
    p.add_argument("--report", type=Path, default=None, help="write a JSON summary to this file")
    p.set_defaults(func=run)


def _images(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    folder = path / "rgb" if (path / "rgb").is_dir() else path
    images = sorted(folder.glob("*.png"))
    if not images:
        raise FileNotFoundError(f"no PNG images in {folder}")
    return images


def _depth_for(rgb_path: Path) -> Path:
    for candidate in (rgb_path.parent.parent / "depth" / rgb_path.name, rgb_path.parent / "depth" / rgb_path.name,
                      rgb_path.with_name(rgb_path.stem + "_depth.png")):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(f"no depth image for {rgb_path}: put a 16-bit millimetre PNG with the same name in a "
                            "sibling depth/ folder")


def _intrinsics_for(rgb_path: Path, explicit: Path | None) -> Path:
    if explicit is not None:
        return explicit
    for folder in (rgb_path.parent, rgb_path.parent.parent):
        if (folder / "intrinsics.json").is_file():
            return folder / "intrinsics.json"
    raise FileNotFoundError(f"no intrinsics.json next to {rgb_path}; pass --intrinsics FILE")


def run(args: argparse.Namespace) -> int:
    from cell.artifacts import ArtifactError, load_recognizer
    from cell.records import annotate
    from cell.report import write_report
    from cell.selection import judge
    from perception.benchmark.layout import LayoutError, read_depth, read_intrinsics, read_rgb
    from perception.frames import RGBDFrame

    import cv2

    try:
        recognizer = load_recognizer(args.inventory)
        images = _images(args.image_or_dir)
    except (ArtifactError, FileNotFoundError) as err:
        print(f"caliper-cell recognize: {err}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    profiles = dict(zip(recognizer.class_names, recognizer.profiles))
    results = []
    for path in images:
        try:
            frame = RGBDFrame(rgb=read_rgb(path), depth=read_depth(_depth_for(path)),
                              intrinsics=read_intrinsics(_intrinsics_for(path, args.intrinsics)))
        except (FileNotFoundError, LayoutError, ValueError) as err:
            print(f"caliper-cell recognize: {path}: {err}", file=sys.stderr)
            return 2
        judgements = judge(recognizer.recognize(frame), args.min_margin, args.min_posterior, profiles)
        cv2.imwrite(str(args.out / f"{path.stem}_annotated.png"), annotate(frame.rgb, judgements, None))
        record = {"image": str(path), "parts": [dict(j.recognition.to_dict(), sure=j.sure, why_not=j.why_not,
                                                      posterior=j.posterior) for j in judgements],
                  "timing_s": dict(recognizer.last_timing)}
        (args.out / f"{path.stem}.json").write_text(json.dumps(record, indent=2))
        results.append(record)
        print(f"{path.name}: " + (", ".join(f"{j.recognition.fine_class}{'' if j.sure else '?'}" for j in judgements)
                                  or "no parts"))
    write_report(args.report, {"images": len(results), "out_dir": str(args.out),
                               "parts": sum(len(r["parts"]) for r in results)})
    return 0
