"""Back-projection of masked depth and the paper's metric measurement (Sec. 4.4).

One function, `measure`, serves onboarding, enrollment and inference, so a mask or depth bias
is the same in a class's size profile and in the query it is compared to.

Frames and units: points are in `cam` (OpenCV optical frame, +z forward), metres.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from perception.errors import PerceptionError
from perception.frames import Intrinsics, sanitize_depth


_SQRT12 = float(np.sqrt(12.0))


class MeasurementError(PerceptionError, ValueError):
    """Not enough valid depth inside a mask to compute what was asked."""


@dataclass(frozen=True)
class MeasureParams:
    """Robustness settings of `measure` (pixels, metres).

    erode_px: disc erosion of the mask before reading depth (removes depth-edge "flying pixels");
    the extents add the eroded width back, so a clean rectangle measures its true size.
    min_points: fewer valid points than this after rejection -> unreliable.
    k_mad: outlier gate in robust standard deviations (1.4826 * MAD), applied to depth and to
    the residual off the best-fit plane; floor_*_m are absolute floors of those gates.
    """

    erode_px: int = 2
    min_points: int = 30
    k_mad: float = 5.0
    floor_z_m: float = 0.010
    floor_plane_m: float = 0.006
    min_depth_m: float = 0.05
    max_depth_m: float = 10.0


@dataclass(frozen=True)
class Measurement:
    """Metric extents of one masked part.

    major_m >= minor_m: extents (metres) along the first two principal axes of the back-projected
    point set (see `measure` for the estimator), or None when `reliable` is False, in which case `reason` says why.
    centroid_cam: (3,) mean of the inlier points in `cam`, metres (None with fewer than 3 points).
    axes_cam: (2, 3) unit principal directions in `cam` (None when unreliable).
    """

    major_m: float | None
    minor_m: float | None
    reliable: bool
    reason: str = ""
    n_points: int = 0
    centroid_cam: np.ndarray | None = field(default=None, repr=False)
    axes_cam: np.ndarray | None = field(default=None, repr=False)

    @property
    def extents_m(self) -> tuple[float, float] | None:
        return (self.major_m, self.minor_m) if self.reliable else None

    def to_dict(self) -> dict:
        return {
            "major_m": self.major_m, "minor_m": self.minor_m, "reliable": self.reliable,
            "reason": self.reason, "n_points": self.n_points,
            "centroid_cam": None if self.centroid_cam is None else [float(x) for x in self.centroid_cam],
        }


def _check_image(depth: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    d = sanitize_depth(depth)
    if d.shape != intrinsics.shape:
        raise ValueError(f"depth is {d.shape[1]} x {d.shape[0]} px but the intrinsics are for "
                         f"{intrinsics.width} x {intrinsics.height}; use the intrinsics of this stream")
    m = np.asarray(mask)
    if m.shape != d.shape:
        raise ValueError(f"mask shape {m.shape} differs from depth shape {d.shape}; pass an H x W mask")
    return d, m.astype(bool, copy=False)


def pixel_rays(u: np.ndarray, v: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates (x/z, y/z) of pixels (u=column, v=row), undistorted."""
    u = np.asarray(u, dtype=np.float64).reshape(-1)
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if any(abs(c) > 0.0 for c in intrinsics.dist) and u.size:
        uv = np.stack([u, v], axis=1).reshape(-1, 1, 2)
        xy = cv2.undistortPoints(uv, intrinsics.K, np.asarray(intrinsics.dist, dtype=np.float64)).reshape(-1, 2)
        return xy[:, 0], xy[:, 1]
    return (u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy


def backproject_pixels(u: np.ndarray, v: np.ndarray, z_m: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(N, 3) points in `cam` (metres) of pixels (u, v) with depth z_m along +z."""
    x, y = pixel_rays(u, v, intrinsics)
    z = np.asarray(z_m, dtype=np.float64).reshape(-1)
    return np.stack([x * z, y * z, z], axis=1)


def backproject_mask(depth: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(N, 3) points in `cam` (metres) of the mask pixels with valid (> 0) depth; N may be 0."""
    d, m = _check_image(depth, mask, intrinsics)
    v, u = np.nonzero(m & (d > 0))
    return backproject_pixels(u, v, d[v, u], intrinsics)


def erode_mask(mask: np.ndarray, erode_px: int) -> np.ndarray:
    """Mask eroded by a disc of radius erode_px (bool H x W)."""
    m = np.asarray(mask, dtype=bool)
    if erode_px <= 0:
        return m
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * erode_px + 1, 2 * erode_px + 1))
    return cv2.erode(m.astype(np.uint8), k, borderValue=0).astype(bool)


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """bool mask with every enclosed hole filled (a nut's bore: the part's outline)."""
    m = np.asarray(mask, dtype=bool).astype(np.uint8)
    cnts, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(m, cnts, -1, 1, thickness=-1)
    return m > 0


def _robust_keep(values: np.ndarray, k: float, floor: float) -> np.ndarray:
    med = np.median(values)
    sigma = 1.4826 * np.median(np.abs(values - med))
    return np.abs(values - med) <= max(k * sigma, floor)


def _unreliable(reason: str, n: int, centroid: np.ndarray | None = None) -> Measurement:
    return Measurement(None, None, False, reason, n, centroid, None)


def measure(depth: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics,
            params: MeasureParams = MeasureParams()) -> Measurement:
    """Major/minor metric extents (metres) of the part under `mask` (Sec. 4.4 of the paper).

    depth: H x W metres (0/NaN/inf = invalid); mask: bool H x W. The mask is eroded, its valid
    depth back-projected, depth outliers and points off the best-fit plane rejected (robust
    MAD gates), and PCA gives the principal axes. The extent along an axis is sqrt(12) times the
    inliers' standard deviation along it, points weighted by their footprint on the surface
    (z^3, perspective), (the side of the uniform rectangle with that spread)
    plus the eroded width: exact for rectangles and lying cylinders, sub-pixel and insensitive
    to single stray points; a disc of diameter D reads 0.87 D (the same bias in profiles and
    queries, so it cancels in the likelihood). Never raises for bad data: returns
    `reliable=False` with a reason instead.
    """
    d, m = _check_image(depth, mask, intrinsics)
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    if rows.size == 0:
        return _unreliable("empty mask", 0)
    # work inside the mask's box (+1 px so erosion sees the border): same result, far less work
    y0, y1 = max(rows[0] - 1, 0), rows[-1] + 2
    x0, x1 = max(cols[0] - 1, 0), cols[-1] + 2
    m_eroded = erode_mask(m[y0:y1, x0:x1], params.erode_px)
    if not m_eroded.any():
        return _unreliable(f"mask vanishes under {params.erode_px}-px erosion (part too small in the image)", 0)
    d_box = d[y0:y1, x0:x1]
    valid = m_eroded & (d_box >= params.min_depth_m) & (d_box <= params.max_depth_m)
    if not valid.any():
        return _unreliable("no valid depth inside the mask (all zero, NaN or out of range)", 0)
    v, u = np.nonzero(valid)
    z = d_box[v, u].astype(np.float64)
    v, u = v + y0, u + x0
    keep = _robust_keep(z, params.k_mad, params.floor_z_m)
    pts = backproject_pixels(u[keep], v[keep], z[keep], intrinsics)
    z_kept = z[keep]
    if len(pts) >= 3:
        centre = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - centre, full_matrices=False)
        keep2 = _robust_keep((pts - centre) @ vt[2], params.k_mad, params.floor_plane_m)
        pts, z_kept = pts[keep2], z_kept[keep2]
    n = len(pts)
    centroid = pts.mean(axis=0) if n >= 3 else None
    if n < params.min_points:
        return _unreliable(f"only {n} valid depth points after erosion and outlier rejection "
                           f"(need {params.min_points}); depth has holes or the part is too small", n, centroid)
    # Perspective: a pixel's footprint on a plane at distance c from the camera has area
    # z^3 / (c f^2), so weight by z^3 to get the on-surface spread rather than the image spread.
    _, _, vt = np.linalg.svd(pts - centroid, full_matrices=False)
    c = abs(float(centroid @ vt[2]))
    w = z_kept ** 3
    w = w / w.sum()
    centroid_w = w @ pts
    centred = pts - centroid_w
    cov = (centred * w[:, None]).T @ centred
    evals, evecs = np.linalg.eigh(cov)
    axes = evecs[:, ::-1][:, :2].T
    spans = _SQRT12 * np.sqrt(np.maximum(evals[::-1][:2], 0.0))  # side of the uniform rectangle
    f2 = intrinsics.fx * intrinsics.fy
    if c > 1e-6:
        pixel_m = float(np.sqrt(w @ (z_kept ** 3) / (c * f2)))
    else:  # plane seen edge-on
        pixel_m = float(np.median(z_kept)) / float(np.sqrt(f2))
    spans = spans + pixel_m * 2 * params.erode_px
    order = np.argsort(-spans)
    major, minor = float(spans[order[0]]), float(spans[order[1]])
    if not (np.isfinite(major) and np.isfinite(minor) and minor > 0):
        return _unreliable("degenerate point set (non-finite or zero extent)", n, centroid)
    return Measurement(major, minor, True, "", n, centroid, axes[order])


def mask_centroid(depth: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics,
                  params: MeasureParams = MeasureParams()) -> np.ndarray:
    """Robust (3,) centroid in `cam` (metres) of the visible surface under `mask`, to point at.

    Every mask pixel counts, not only the eroded, plane-fitting ones `measure` keeps: the
    centroid is the mean of the points through all mask pixels, each at its own depth, or, where
    the sensor gave none (dark surface, stereo shadow) or an outlier (outside the MAD depth
    gate), at the depth of the nearest good pixel. Dropout on one side of a dark part then no
    longer drags the centroid sideways, and the head of a lying screw (off the shaft's plane)
    is not dropped. Raises MeasurementError when fewer than 3 good depth pixels are in the mask.
    """
    d, m = _check_image(depth, mask, intrinsics)
    v, u = np.nonzero(m)
    z = d[v, u].astype(np.float64)
    good = np.isfinite(z) & (z >= params.min_depth_m) & (z <= params.max_depth_m)
    if good.sum() >= 3:
        good[good] = _robust_keep(z[good], params.k_mad, params.floor_z_m)
    if good.sum() < 3:
        raise MeasurementError(f"no 3-D centroid for this mask: {int(good.sum())} of {len(z)} mask pixels have "
                               "valid depth; re-capture with the part in view of the depth sensor or fix the mask")
    if not good.all():
        _, nearest = cKDTree(np.column_stack([u[good], v[good]])).query(np.column_stack([u[~good], v[~good]]))
        z[~good] = z[good][nearest]
    return backproject_pixels(u, v, z, intrinsics).mean(axis=0)
