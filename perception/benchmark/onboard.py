"""Model-free onboarding of a training class from its TV1 turntable video (Sec. 4.1).

Masks (SAM2 is not available): a temporal-variance prior over the video marks the turntable
region (pixels whose colour changes while the platform turns: the part, its shadow and the
platform's mark); inside it, the platform top is fitted as a plane (RANSAC) on each frame's
depth and the part is the largest connected set of pixels standing more than `min_height_m`
above it, with the depth segmenter's own height threshold and opening, then grown by colour
as the segmenter grows its masks (perception.segment_depth, perception.mask_grow), so profile
and inference masks follow one convention (Sec. 4.4: a mask or depth bias must not read as a
size difference; the 3 mm flange of a flange nut, at the height threshold, is recovered by the
colour growth in both). The size profile is the log-space mean/std (sigma floor 0.06) of the extents that
`perception.geometry.measure` gives on those masks, the same measurement as inference.
Rendered views of an external reconstruction tool are ingested from a folder of images + masks.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from perception.benchmark import layout as L
from perception.benchmark.dataset import TurntableVideo
from perception.frames import RGBDFrame
from perception.geometry import MeasureParams, Measurement, fill_holes, measure, pixel_rays
from perception.mask_grow import ColourGrowParams, grow_mask
from perception.segment_depth import DepthSegmenterParams, fit_plane_ransac
from perception.size_profile import SIGMA_FLOOR, SizeProfile

ONBOARD_VERSION = 3   # 2: the depth segmenter's height threshold and opening; 3: + its colour growth


@dataclass(frozen=True)
class TurntableMaskParams:
    """variance_frames: frames used for the variance prior; variance_quantile/-_floor: a pixel
    is "moving" when its grey-level std over them exceeds max(floor, quantile of all stds);
    roi_dilate_px: growth of the moving region; min_height_m / open_px: part pixels stand this far
    above the platform plane, then a morphological opening (both the inference segmenter's);
    plane_tol_m: RANSAC inlier band; colour_grow: the segmenter's colour growth (None: off);
    seed: RANSAC sampling."""

    variance_frames: int = 60
    variance_quantile: float = 0.98
    variance_floor: float = 6.0
    roi_dilate_px: int = 6
    min_height_m: float = DepthSegmenterParams.min_height_m
    plane_tol_m: float = 0.003
    ransac_iters: int = 150
    open_px: int = DepthSegmenterParams.open_px
    colour_grow: ColourGrowParams | None = DepthSegmenterParams.colour_grow
    seed: int = 0


def variance_prior(video: TurntableVideo, params: TurntableMaskParams = TurntableMaskParams()) -> np.ndarray:
    """bool H x W turntable region: the largest blob of temporally varying pixels, filled and dilated."""
    n = len(video)
    idx = np.unique(np.linspace(0, n - 1, min(params.variance_frames, n)).round().astype(int))
    grey = np.stack([cv2.cvtColor(L.read_rgb(video.rgb_paths[k]), cv2.COLOR_RGB2GRAY) for k in idx]).astype(np.float32)
    sd = grey.std(axis=0)
    thr = max(params.variance_floor, float(np.quantile(sd, params.variance_quantile)))
    moving = (sd > thr).astype(np.uint8)
    moving = cv2.morphologyEx(moving, cv2.MORPH_CLOSE, np.ones((7, 7), np.uint8))
    n_lab, lab, stats, _ = cv2.connectedComponentsWithStats(moving, connectivity=8)
    if n_lab <= 1:
        raise L.LayoutError(f"turntable video {video.dir} shows no motion: the variance prior is empty (is the "
                            "platform turning? are the frames identical?)")
    big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    region = (lab == big).astype(np.uint8)
    cnts, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    hull = np.zeros_like(region)
    cv2.drawContours(hull, [cv2.convexHull(np.concatenate(cnts))], -1, 1, thickness=-1)
    k = 2 * params.roi_dilate_px + 1
    return cv2.dilate(hull, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0


def part_mask(frame: RGBDFrame, roi: np.ndarray, params: TurntableMaskParams = TurntableMaskParams()) -> np.ndarray:
    """bool H x W mask of the part in one turntable frame (see module docstring); empty if none."""
    d, K = frame.depth, frame.intrinsics
    v, u = np.nonzero(roi & (d > 0))
    if len(v) < 30:
        return np.zeros(d.shape, bool)
    x, y = pixel_rays(u, v, K)
    pts = np.stack([x * d[v, u], y * d[v, u], d[v, u]], axis=1)
    rng = np.random.default_rng(params.seed)
    sub = pts if len(pts) <= 4000 else pts[rng.choice(len(pts), 4000, replace=False)]
    plane = fit_plane_ransac(sub, params.plane_tol_m, params.ransac_iters, rng)
    if plane is None:
        return np.zeros(d.shape, bool)
    n, off, _ = plane
    height = pts @ n + off          # + towards the camera
    up = np.zeros(d.shape, np.uint8)
    sel = height > params.min_height_m
    up[v[sel], u[sel]] = 1
    if params.open_px > 0:
        kk = 2 * params.open_px + 1
        up = cv2.morphologyEx(up, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kk, kk)))
    up &= roi.astype(np.uint8)
    n_lab, lab, stats, _ = cv2.connectedComponentsWithStats(up, connectivity=8)
    if n_lab <= 1:
        return np.zeros(d.shape, bool)
    big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    # holes (a nut's bore) stay open: the depth segmenter's masks at inference have them too
    mask = lab == big
    if params.colour_grow is None:
        return mask
    return grow_mask(frame.rgb, d, mask, np.zeros_like(mask), K, params.colour_grow)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = np.count_nonzero(a & b)
    union = np.count_nonzero(a | b)
    return inter / union if union else 0.0


@dataclass
class ClassOnboarding:
    """Onboarding result of one class: per-frame masks (RLE), measurements, the size profile and,
    when the video carries ground truth, the mean IoU of the masks against it."""

    cls: str
    masks_rle: list[dict]
    measurements: list[dict]
    profile: SizeProfile
    mask_iou: float | None
    n_frames: int

    def masks(self) -> list[np.ndarray]:
        return [L.rle_decode(r) for r in self.masks_rle]

    def to_dict(self) -> dict:
        return {"version": ONBOARD_VERSION, "class": self.cls, "masks": self.masks_rle,
                "measurements": self.measurements, "profile": self.profile.to_dict(), "mask_iou": self.mask_iou,
                "n_frames": self.n_frames}

    @classmethod
    def from_dict(cls, d: dict) -> "ClassOnboarding":
        return cls(d["class"], d["masks"], d["measurements"], SizeProfile.from_dict(d["profile"]), d["mask_iou"],
                   d["n_frames"])


def onboard_video(video: TurntableVideo, params: TurntableMaskParams = TurntableMaskParams(),
                  measure_params: MeasureParams = MeasureParams(), sigma_floor: float = SIGMA_FLOOR,
                  progress: bool = False) -> ClassOnboarding:
    """Masks, measurements and size profile of one turntable video."""
    roi = variance_prior(video, params)
    gt = video.gt_masks()
    rles, meas, ious = [], [], []
    for k in tqdm(range(len(video)), desc=f"onboard {video.cls}", leave=False, disable=not progress):
        fr = video.frame(k)
        m = part_mask(fr, roi, params)
        rles.append(L.rle_encode(m))
        mm: Measurement = measure(fr.depth, m, fr.intrinsics, measure_params) if m.any() else \
            Measurement(None, None, False, "empty mask")
        filled = False
        if not mm.reliable and m.any():
            # a thin ring (small nut far away) vanishes under the measurement's erosion: measure the
            # mask with its bore filled instead, as the outline of the part
            mm2 = measure(fr.depth, fill_holes(m), fr.intrinsics, measure_params)
            if mm2.reliable:
                mm, filled = mm2, True
        meas.append({"major_m": mm.major_m, "minor_m": mm.minor_m, "reliable": mm.reliable, "reason": mm.reason,
                     "filled": filled})
        if gt is not None and k in gt:
            ious.append(iou(m, gt[k]))
    reliable = [(m["major_m"], m["minor_m"]) for m in meas if m["reliable"]]
    if not reliable:
        raise L.LayoutError(f"no frame of {video.dir} gave a reliable size measurement; check the depth images")
    profile = SizeProfile.from_extents(np.array(reliable), sigma_floor)
    return ClassOnboarding(video.cls, rles, meas, profile, float(np.mean(ious)) if ious else None, len(video))


def load_or_onboard(video: TurntableVideo, cache_dir: Path, progress: bool = False,
                    params: TurntableMaskParams = TurntableMaskParams()) -> ClassOnboarding:
    """onboard_video, cached as `cache_dir/<class>.json` (keyed by the frames' names and params)."""
    from perception.checksums import sha256_file

    key = {"version": ONBOARD_VERSION, "params": repr(params), "n": len(video),
           "first": sha256_file(video.rgb_paths[0]), "last": sha256_file(video.rgb_paths[-1])}
    p = Path(cache_dir) / f"{video.cls}.json"
    if p.is_file():
        d = L.read_json(p)
        if d.get("key") == key:
            return ClassOnboarding.from_dict(d)
    ob = onboard_video(video, params, progress=progress)
    L.write_json(p, dict(ob.to_dict(), key=key))
    return ob
