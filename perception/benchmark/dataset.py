"""Reading a benchmark folder (LAYOUT.md): tiers of RGB-D images with COCO annotations,
turntable videos and reconstruction-view folders. Reads only files, never simulator state."""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Iterator

import numpy as np

from perception.benchmark import layout as L
from perception.frames import Intrinsics, RGBDFrame


@dataclass(frozen=True)
class Instance:
    """One annotated part: class name, coarse category, bool H x W mask, COCO id, attributes."""

    ann_id: int
    cls: str
    coarse: str
    mask: np.ndarray
    attributes: dict


@dataclass(frozen=True)
class ImageRecord:
    """One RGB-D image of a tier: paths relative to the tier folder, its intrinsics, extras."""

    image_id: int
    rgb_path: Path
    depth_path: Path | None
    intrinsics: Intrinsics
    info: dict


class ImageTier:
    """A tier folder `<root>/<name>/` with rgb/, depth/, intrinsics.json, annotations.json."""

    def __init__(self, root: Path, name: str) -> None:
        self.dir = Path(root) / name
        self.name = name
        if not self.dir.is_dir():
            raise L.LayoutError(f"tier {name!r} is missing: {self.dir} does not exist (generate it with "
                                "`caliper-cell tiers` or fill it as LAYOUT.md describes)")
        coco = L.read_json(self.dir / "annotations.json")
        self.categories = {c["id"]: c for c in coco["categories"]}
        default = L.read_intrinsics(self.dir / "intrinsics.json")
        self.records: list[ImageRecord] = []
        for im in coco["images"]:
            intr = Intrinsics.from_dict(im["intrinsics"]) if "intrinsics" in im else default
            depth = self.dir / im["depth_file"] if im.get("depth_file") else None
            self.records.append(ImageRecord(int(im["id"]), self.dir / im["file_name"], depth, intr, im))
        self._anns: dict[int, list[dict]] = {}
        for a in coco["annotations"]:
            self._anns.setdefault(int(a["image_id"]), []).append(a)

    def __len__(self) -> int:
        return len(self.records)

    def frame(self, rec: ImageRecord) -> RGBDFrame:
        rgb = L.read_rgb(rec.rgb_path)
        depth = L.read_depth(rec.depth_path) if rec.depth_path else np.zeros(rgb.shape[:2], np.float32)
        return RGBDFrame(rgb=rgb, depth=depth, intrinsics=rec.intrinsics, meta={"image_id": rec.image_id})

    def instances(self, rec: ImageRecord) -> list[Instance]:
        h, w = rec.intrinsics.height, rec.intrinsics.width
        out = []
        for a in self._anns.get(rec.image_id, []):
            cat = self.categories[a["category_id"]]
            out.append(Instance(int(a["id"]), cat["name"], cat["supercategory"],
                                L.decode_segmentation(a["segmentation"], h, w), a.get("attributes", {})))
        return out

    def __iter__(self) -> Iterator[tuple[ImageRecord, RGBDFrame, list[Instance]]]:
        for rec in self.records:
            yield rec, self.frame(rec), self.instances(rec)


class TurntableVideo:
    """`TV1/<class>/`: rgb/*.png, depth/*.png (same stems), intrinsics.json; frames in name order."""

    def __init__(self, root: Path, cls: str) -> None:
        self.dir = Path(root) / "TV1" / cls
        self.cls = cls
        if not self.dir.is_dir():
            raise L.LayoutError(f"no turntable video for {cls!r} at {self.dir}")
        self.intrinsics = L.read_intrinsics(self.dir / "intrinsics.json")
        self.rgb_paths = sorted((self.dir / "rgb").glob("*.png"))
        if not self.rgb_paths:
            raise L.LayoutError(f"{self.dir}/rgb holds no PNG frames")
        self.depth_paths = [self.dir / "depth" / p.name for p in self.rgb_paths]

    def __len__(self) -> int:
        return len(self.rgb_paths)

    def frame(self, k: int) -> RGBDFrame:
        return RGBDFrame(L.read_rgb(self.rgb_paths[k]), L.read_depth(self.depth_paths[k]), self.intrinsics)

    def gt_masks(self) -> dict[int, np.ndarray] | None:
        """Ground-truth masks by frame index when annotations.json has them (checking only)."""
        p = self.dir / "annotations.json"
        if not p.is_file():
            return None
        coco = L.read_json(p)
        h, w = self.intrinsics.height, self.intrinsics.width
        names = {int(im["id"]): Path(im["file_name"]).name for im in coco["images"]}
        index = {p.name: k for k, p in enumerate(self.rgb_paths)}
        return {index[names[int(a["image_id"])]]: L.decode_segmentation(a["segmentation"], h, w)
                for a in coco["annotations"] if names.get(int(a["image_id"])) in index}


def read_view_folder(folder: Path) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Rendered views of one class from an external reconstruction tool: `folder/rgb/*.png` and
    `folder/mask/*.png` with matching names (mask > 127 = part). Returns (rgbs, masks)."""
    folder = Path(folder)
    rgb_paths = sorted((folder / "rgb").glob("*.png")) + sorted((folder / "rgb").glob("*.jpg"))
    if not rgb_paths:
        raise L.LayoutError(f"{folder}/rgb holds no images; put the rendered views there and their masks in "
                            f"{folder}/mask with the same stems")
    rgbs, masks = [], []
    for p in rgb_paths:
        mp = folder / "mask" / (p.stem + ".png")
        if not mp.is_file():
            raise L.LayoutError(f"view {p} has no mask {mp}")
        rgbs.append(L.read_rgb(p))
        masks.append(L.read_mask(mp))
    return rgbs, masks


class BenchmarkDataset:
    """A benchmark root: manifest + tiers. `classes` (name, coarse, role) from the manifest."""

    def __init__(self, root: str | Path, verify: bool = False) -> None:
        self.root = Path(root)
        self.manifest = L.read_manifest(self.root)
        if verify:
            bad = L.verify_checksums(self.root, self.manifest)
            if bad:
                raise L.LayoutError(f"{len(bad)} files differ from {self.root}/manifest.json (first: {bad[0]}); "
                                    "regenerate the tiers or restore the files")

    @cached_property
    def classes(self) -> list[dict]:
        return list(self.manifest["classes"])

    @property
    def training(self) -> list[str]:
        return [c["name"] for c in self.classes if c["role"] == "training"]

    @property
    def probes(self) -> list[str]:
        return [c["name"] for c in self.classes if c["role"] == "probe"]

    def coarse(self, cls: str) -> str:
        return next(c["supercategory"] for c in self.classes if c["name"] == cls)

    def tier(self, name: str) -> ImageTier:
        return ImageTier(self.root, name)

    def video(self, cls: str) -> TurntableVideo:
        return TurntableVideo(self.root, cls)

    def render_folder(self, cls: str) -> Path:
        return self.root / "RENDER360" / cls

    @property
    def fingerprint(self) -> str:
        """Digest of the manifest's file checksums (cache key of derived features)."""
        import hashlib
        import json

        return hashlib.sha256(json.dumps(self.manifest.get("files", {}), sort_keys=True).encode()).hexdigest()[:16]
