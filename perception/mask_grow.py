"""Grow a depth mask by colour into the part's rim that depth alone misses.

A height threshold over the table finds a part's body but not what stands too little above
the table, or has no depth at all: the 3 mm washer flange of a flange nut (at the threshold,
with 1 mm depth steps) and the edges of dark parts (the D455 returns no depth on black PLA).
Those pixels still differ from the surface the part lies on in *chromaticity*
(r, g, b) / (r + g + b), which a shadow or a brighter lamp does not change. So each mask is
grown, in a band of `band_m` around it, into the connected pixels whose chromaticity is far
from the surface's, measured on a ring just outside the band.

Units: band and ring widths in metres on the surface, converted to pixels with the mask's
median depth and the focal length.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.frames import Intrinsics


@dataclass(frozen=True)
class ColourGrowParams:
    """band_m: how far (m) a mask may grow; ring_m: width (m) of the surface ring sampled
    outside the band for the reference; k_mad: a pixel is part-coloured when its chromaticity
    distance from the surface's median exceeds max(k_mad * robust sigma, min_distance);
    min_ring_pixels: fewer surface pixels than this -> the mask is left as it is;
    dark_ratio: a pixel without depth that is darker (max channel) than this fraction of the
    surface's median counts as part too (dark PLA: no depth, and chromaticity is noise there;
    a shadow on the table keeps its depth, so it never qualifies)."""

    band_m: float = 0.010
    ring_m: float = 0.008
    k_mad: float = 6.0
    min_distance: float = 0.10
    min_ring_pixels: int = 40
    dark_ratio: float = 0.35


def chromaticity(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) float32 r, g, b over their sum (intensity-free colour); black -> 1/3 each."""
    x = rgb.astype(np.float32) + 1.0
    return x / x.sum(axis=-1, keepdims=True)


def _disc(radius_px: int) -> np.ndarray:
    r = max(int(radius_px), 1)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def grow_mask(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray, others: np.ndarray,
              intrinsics: Intrinsics, params: ColourGrowParams = ColourGrowParams()) -> np.ndarray:
    """bool H x W: `mask` grown into the connected, part-coloured pixels of a band around it.

    rgb: uint8 H x W x 3; depth: metres (0 invalid), for the mask's distance and the dark rule;
    others: bool H x W pixels that belong to other parts (never grown into, never reference).
    Returns `mask` unchanged when the surface around it cannot be sampled."""
    m = np.asarray(mask, bool)
    ys, xs = np.nonzero(m)
    if ys.size == 0:
        return m
    z = depth[ys, xs]
    z = z[z > 0]
    if z.size == 0:
        return m
    px_per_m = float(np.sqrt(intrinsics.fx * intrinsics.fy)) / float(np.median(z))
    band_px = max(int(round(params.band_m * px_per_m)), 1)
    ring_px = max(int(round(params.ring_m * px_per_m)), 1)
    pad = band_px + ring_px + 1
    H, W = m.shape
    y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, H)
    x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, W)
    sub = m[y0:y1, x0:x1].astype(np.uint8)
    other = np.asarray(others, bool)[y0:y1, x0:x1]
    band = cv2.dilate(sub, _disc(band_px)).astype(bool)
    outer = cv2.dilate(sub, _disc(band_px + ring_px)).astype(bool)
    ring = outer & ~band & ~other
    if ring.sum() < params.min_ring_pixels:
        return m
    patch = rgb[y0:y1, x0:x1]
    chrom = chromaticity(patch)
    ref = np.median(chrom[ring], axis=0)
    dist = np.linalg.norm(chrom - ref, axis=-1)
    sigma = 1.4826 * float(np.median(np.abs(dist[ring] - np.median(dist[ring]))))
    part_coloured = dist > max(params.k_mad * sigma, params.min_distance)
    surface_level = float(np.median(patch[ring].max(axis=1)))
    part_coloured |= (depth[y0:y1, x0:x1] <= 0) & (patch.max(axis=2) < params.dark_ratio * surface_level)
    allowed = (band & part_coloured & ~other) | sub.astype(bool)
    n_lab, lab = cv2.connectedComponents(allowed.astype(np.uint8), connectivity=8)
    keep = np.unique(lab[sub.astype(bool)])
    grown = np.isin(lab, keep[keep > 0])
    out = m.copy()
    out[y0:y1, x0:x1] |= grown
    return out
