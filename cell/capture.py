"""Recording the live camera into the benchmark layout, with proposed masks, for labelling.

`LayoutFolder` writes one image folder of perception/benchmark/LAYOUT.md as the images come in
(rgb/ 8-bit PNG, depth/ 16-bit PNG millimetres, intrinsics.json, annotations.json rewritten
atomically after each image), and appends to a folder that already holds some. `teach` writes
its views through it, and `CaptureRoutine` (`caliper-cell capture`) its frames: each frame's
segmenter masks become COCO annotations of the category "unlabelled_<coarse>", which a person
renames to the fine class (or corrects) in any COCO tool, so a folder of real captures becomes a
Test / RLI12 tier for `caliper-cell eval`. Every image carries the flange pose T_base_flange
(base frame, m) and joints it was taken at.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from cell.config import CellConfig
from cell.cycle import CellDevices, CellRunner
from perception.benchmark import layout as L
from perception.frames import COARSE_LABELS, RGBDFrame

UNLABELLED = "unlabelled_{}"      # the proposed masks' category names, by coarse label


class LayoutFolder:
    """An image folder of the benchmark layout, written image by image (see the module docstring).

    categories: COCO categories ({"id", "name", "supercategory", "role"}) of a new folder; an
    existing annotations.json keeps its own and gets the missing ones added."""

    def __init__(self, folder: Path, categories: list[dict]) -> None:
        self.dir = Path(folder)
        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.dir / "annotations.json"
        coco = L.read_json(path) if path.is_file() else {"images": [], "annotations": [], "categories": []}
        self.images: list[dict] = coco["images"]
        self.annotations: list[dict] = coco["annotations"]
        self.categories: list[dict] = coco["categories"]
        names = {c["name"] for c in self.categories}
        for c in categories:
            if c["name"] not in names:
                self.categories.append(dict(c, id=1 + max((k["id"] for k in self.categories), default=0)))

    def category_id(self, name: str) -> int:
        return next(c["id"] for c in self.categories if c["name"] == name)

    def add_image(self, stem: str, frame: RGBDFrame, T_base_flange: np.ndarray | None, **extras) -> int:
        """Write the frame's rgb/<stem>.png and depth/<stem>.png; returns the new image id."""
        L.write_rgb(self.dir / "rgb" / f"{stem}.png", frame.rgb)
        L.write_depth(self.dir / "depth" / f"{stem}.png", frame.depth)
        if not (self.dir / "intrinsics.json").is_file():
            L.write_intrinsics(self.dir / "intrinsics.json", frame.intrinsics)
        image_id = 1 + max((im["id"] for im in self.images), default=-1)
        self.images.append({
            "id": image_id, "file_name": f"rgb/{stem}.png", "depth_file": f"depth/{stem}.png",
            "width": frame.intrinsics.width, "height": frame.intrinsics.height,
            "intrinsics": frame.intrinsics.to_dict(),
            "T_base_flange": None if T_base_flange is None else np.asarray(T_base_flange).tolist(),
            "q_rad": None if frame.q is None else np.asarray(frame.q).tolist(), **extras})
        return image_id

    def annotate(self, image_id: int, category: str, mask: np.ndarray, **attributes) -> None:
        ann_id = 1 + max((a["id"] for a in self.annotations), default=-1)
        self.annotations.append(L.coco_annotation(ann_id, image_id, self.category_id(category), mask, **attributes))

    def drop_annotations(self, image_id: int) -> None:
        self.annotations = [a for a in self.annotations if a["image_id"] != image_id]

    def image(self, image_id: int) -> dict:
        return next(im for im in self.images if im["id"] == image_id)

    def next_stem(self, prefix: str) -> str:
        """The first `prefix`NNNN not yet used in this folder."""
        used = {Path(im["file_name"]).stem for im in self.images}
        k = 0
        while f"{prefix}{k:04d}" in used:
            k += 1
        return f"{prefix}{k:04d}"

    def flush(self) -> None:
        L.write_json(self.dir / "annotations.json", {"images": self.images, "annotations": self.annotations,
                                                    "categories": self.categories})


def unlabelled_categories() -> list[dict]:
    return [{"id": k + 1, "name": UNLABELLED.format(c), "supercategory": c, "role": "probe"}
            for k, c in enumerate(COARSE_LABELS)]


class CaptureRoutine(CellRunner):
    """`count` frames from home (or where the arm stands: `at_home` False), each written with the
    segmenter's masks as proposed annotations. Between frames `next_frame(k)` is asked (the
    operator rearranges the parts; False stops). Inherits the cycle's frame grabbing (a frame
    exposed after the arm came to rest, with retries) and stopping."""

    def __init__(self, devices: CellDevices, config: CellConfig, out: Path, count: int = 1, at_home: bool = True,
                 next_frame: Callable[[int], bool] | None = None, log: Callable[[str], None] = print) -> None:
        self.folder = LayoutFolder(out, unlabelled_categories())
        # no recorder: this routine writes no cycle records, only the folder
        super().__init__(devices, config, None, max_cycles=1, log=log)  # type: ignore[arg-type]
        self.count, self.at_home = count, at_home
        self.next_frame = next_frame or (lambda _k: True)
        self.written: list[dict] = []

    def run(self) -> list[dict]:  # type: ignore[override]  # the cycle's run() returns a summary dict
        """Capture and write; returns the image records written (also on a stop or fault, which
        propagate after the devices are closed)."""
        try:
            self._init()
            if self.at_home:
                self._home()
            for k in range(self.count):
                if k and not self.next_frame(k):
                    break
                frame = self._grab()
                T_base_flange = self.dev.arm.flange_pose()
                dets = self.dev.recognizer.segmenter.segment(frame) if self.dev.recognizer.segmenter else []
                stem = self.folder.next_stem("cap")
                image_id = self.folder.add_image(stem, frame, T_base_flange, proposed_masks=len(dets),
                                                 at_home=self.at_home)
                for d in dets:
                    self.folder.annotate(image_id, UNLABELLED.format(d.coarse_label), d.mask,
                                         proposed=True, score=float(d.score))
                self.folder.flush()
                self.written.append(self.folder.image(image_id))
                self.log(f"{stem}: {len(dets)} proposed masks -> {self.folder.dir}")
        except KeyboardInterrupt:
            self._safe_stop()
            raise
        finally:
            close_devices(self.dev, self.log)
        return self.written


def close_devices(devices: CellDevices, log: Callable[[str], None]) -> None:
    """Stop the camera and close the arm, each tried even if the other fails (logged)."""
    for close in (devices.camera.stop, devices.arm.close):
        try:
            close()
        except Exception as err:   # noqa: BLE001 - shutdown must reach every device
            log(f"shutdown: {close.__qualname__} failed: {err}")
