"""The benchmark's on-disk layout: reading and writing its files (see LAYOUT.md).

Everything here is plain files: colour PNG (RGB stored as PNG's usual BGR-on-disk via OpenCV),
depth 16-bit PNG in millimetres (0 = invalid), intrinsics JSON, COCO-style annotations with
uncompressed RLE masks, a manifest with format version, seeds and sha256 checksums. Sim code
writes through these functions and the evaluation reads through them, so a folder of real
D455 captures in the same layout runs through the same pipeline.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

from perception.checksums import sha256_file
from perception.frames import Intrinsics

FORMAT = "caliper-benchmark"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
DEPTH_UNIT_M = 0.001           # depth PNG: uint16 millimetres
TIER_NAMES = ("TV1", "RENDER360", "RLI12", "BV2", "SI10", "Test")


class LayoutError(ValueError):
    """A benchmark folder does not follow LAYOUT.md (missing file, bad checksum, wrong version)."""


# ---------------------------------------------------------------- images
def write_rgb(path: Path, rgb: np.ndarray) -> None:
    """uint8 H x W x 3 RGB -> PNG."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
        raise LayoutError(f"could not write {path}")


def read_rgb(path: Path) -> np.ndarray:
    """PNG/JPEG -> uint8 H x W x 3 RGB."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise LayoutError(f"cannot read colour image {path}; the file is missing or not an image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_depth(path: Path, depth_m: np.ndarray) -> None:
    """float32 metres (0 = invalid) -> uint16 PNG millimetres (values above 65.535 m clipped)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    d = np.nan_to_num(np.asarray(depth_m, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    mm = np.clip(np.round(d / DEPTH_UNIT_M), 0, 65535).astype(np.uint16)
    if not cv2.imwrite(str(path), mm):
        raise LayoutError(f"could not write {path}")


def read_depth(path: Path) -> np.ndarray:
    """uint16 PNG millimetres -> float32 metres H x W (0 = invalid)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise LayoutError(f"cannot read depth image {path}; the file is missing or not a PNG")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise LayoutError(f"depth image {path} is {img.dtype} with shape {img.shape}; LAYOUT.md needs a single-"
                          "channel 16-bit PNG in millimetres (librealsense z16 at depth scale 0.001)")
    return img.astype(np.float32) * np.float32(DEPTH_UNIT_M)


def write_mask(path: Path, mask: np.ndarray) -> None:
    """bool H x W -> 8-bit PNG (255 = part)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.asarray(mask, bool).astype(np.uint8) * 255):
        raise LayoutError(f"could not write {path}")


def read_mask(path: Path) -> np.ndarray:
    """8-bit PNG -> bool H x W (> 127 = part)."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise LayoutError(f"cannot read mask {path}")
    return img > 127


# ---------------------------------------------------------------- JSON
def write_json(path: Path, obj) -> None:
    """Atomic JSON write (tmp file + rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)


def read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError as err:
        raise LayoutError(f"{path} is missing; see perception/benchmark/LAYOUT.md for what a tier holds") from err
    except json.JSONDecodeError as err:
        raise LayoutError(f"{path} is not valid JSON ({err}); regenerate or fix it") from err


def write_intrinsics(path: Path, intr: Intrinsics) -> None:
    write_json(path, intr.to_dict())


def read_intrinsics(path: Path) -> Intrinsics:
    d = read_json(path)
    try:
        return Intrinsics.from_dict(d)
    except (KeyError, TypeError, ValueError) as err:
        raise LayoutError(f"{path}: intrinsics need fx, fy, cx, cy, width, height (pixels) ({err})") from err


# ---------------------------------------------------------------- masks as COCO RLE
def rle_encode(mask: np.ndarray) -> dict:
    """COCO uncompressed RLE of a bool H x W mask: {"size": [H, W], "counts": [...]}, runs in
    column-major (Fortran) order starting with a run of zeros (pycocotools' convention)."""
    m = np.asarray(mask, bool)
    flat = m.ravel(order="F")
    counts: list[int] = []
    if flat.size:
        change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
        counts = np.diff(np.concatenate([[0], change, [flat.size]])).tolist()
        if flat[0]:
            counts = [0] + counts
    return {"size": [int(m.shape[0]), int(m.shape[1])], "counts": [int(c) for c in counts]}


def rle_decode(rle: dict) -> np.ndarray:
    """bool H x W mask of a COCO uncompressed RLE (see rle_encode)."""
    try:
        h, w = (int(v) for v in rle["size"])
        counts = np.asarray(rle["counts"], dtype=np.int64)
    except (KeyError, TypeError, ValueError) as err:
        raise LayoutError(f"segmentation must be an uncompressed RLE {{'size': [H, W], 'counts': [...]}} ({err})") from err
    if counts.sum() != h * w or np.any(counts < 0):
        raise LayoutError(f"RLE counts sum to {int(counts.sum())} but the mask has {h * w} pixels")
    vals = np.zeros(len(counts), bool)
    vals[1::2] = True
    return np.repeat(vals, counts).reshape((w, h)).T.copy()


def polygons_to_mask(polygons: list, height: int, width: int) -> np.ndarray:
    """COCO polygon list [[x0, y0, x1, y1, ...], ...] (pixels) -> bool H x W (for hand labels)."""
    m = np.zeros((height, width), np.uint8)
    for poly in polygons:
        pts = np.round(np.asarray(poly, np.float64).reshape(-1, 2)).astype(np.int32)
        cv2.fillPoly(m, [pts], 1)
    return m.astype(bool)


def decode_segmentation(seg, height: int, width: int) -> np.ndarray:
    """A COCO `segmentation` (uncompressed RLE dict or polygon list) -> bool H x W."""
    if isinstance(seg, dict):
        m = rle_decode(seg)
        if m.shape != (height, width):
            raise LayoutError(f"RLE size {m.shape} differs from the image's {height} x {width}")
        return m
    if isinstance(seg, list):
        return polygons_to_mask(seg, height, width)
    raise LayoutError("segmentation must be an RLE dict or a list of polygons")


def mask_bbox(mask: np.ndarray) -> list[float]:
    """COCO bbox [x, y, w, h] (pixels) of a bool mask; zeros when empty."""
    ys, xs = np.nonzero(mask)
    if ys.size == 0:
        return [0.0, 0.0, 0.0, 0.0]
    return [float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1)]


def coco_annotation(ann_id: int, image_id: int, category_id: int, mask: np.ndarray, **attributes) -> dict:
    return {"id": int(ann_id), "image_id": int(image_id), "category_id": int(category_id),
            "segmentation": rle_encode(mask), "bbox": mask_bbox(mask), "area": int(np.count_nonzero(mask)),
            "iscrowd": 0, "attributes": attributes}


# ---------------------------------------------------------------- checksums / manifest
def tree_checksums(root: Path, rel_dirs: Iterable[str]) -> dict[str, str]:
    """{relative path: sha256} of every file under root/<rel_dir> (sorted, POSIX separators)."""
    out = {}
    for rel in rel_dirs:
        base = root / rel
        if not base.exists():
            continue
        for p in sorted(base.rglob("*")):
            if p.is_file() and not p.name.endswith(".tmp"):
                out[p.relative_to(root).as_posix()] = sha256_file(p)
    return out


def read_manifest(root: Path) -> dict:
    m = read_json(Path(root) / MANIFEST)
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise LayoutError(f"{root}/{MANIFEST} is not a {FORMAT} manifest (field 'format')")
    if m.get("format_version") != FORMAT_VERSION:
        raise LayoutError(f"{root}/{MANIFEST}: format_version {m.get('format_version')!r}; this code reads "
                          f"{FORMAT_VERSION} (regenerate the tiers with this version)")
    for key in ("classes", "tiers"):
        if key not in m:
            raise LayoutError(f"{root}/{MANIFEST} lacks {key!r}")
    return m


def verify_checksums(root: Path, manifest: dict, tiers: Iterable[str] | None = None) -> list[str]:
    """Relative paths whose sha256 differs from the manifest's (missing files included)."""
    bad = []
    for rel, sha in manifest.get("files", {}).items():
        if tiers is not None and rel.split("/", 1)[0] not in tiers:
            continue
        p = Path(root) / rel
        if not p.is_file() or sha256_file(p) != sha:
            bad.append(rel)
    return bad
