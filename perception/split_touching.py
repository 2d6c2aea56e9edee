"""Split a depth component that holds several touching parts.

Parts poured on a table touch; a height threshold then gives one connected component for
two parts, and the mask matches neither. Two convex parts touch along a neck much narrower
than either part, so the component is eroded by a disc of radius `neck_m` (its holes filled
first, so a nut's ring stays whole): every piece that survives with at least
`min_core_fraction` of the component's area is one part's core. With two or more cores, each
pixel of the component goes to a core by a marker watershed on the colour image (the
boundary follows the colour edge between two parts, or the neck between same-coloured ones).
A single part has one core (gear teeth, thread and corners vanish under the erosion, the
body survives), so it is left whole.

Units: `neck_m` on the surface (metres), converted with the component's median depth.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.frames import Intrinsics
from perception.geometry import fill_holes


@dataclass(frozen=True)
class SplitParams:
    """neck_m: half-width (m) of the widest neck that still separates two parts;
    min_core_fraction: a core smaller than this share of the component is noise."""

    neck_m: float = 0.003
    min_core_fraction: float = 0.06


def split_component(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics,
                    params: SplitParams = SplitParams()) -> list[np.ndarray]:
    """The bool H x W masks of the parts in one component `mask` (one mask if it is one part)."""
    m = np.asarray(mask, bool)
    ys, xs = np.nonzero(m)
    z = depth[ys, xs]
    z = z[z > 0]
    if ys.size == 0 or z.size == 0:
        return [m]
    r = int(round(params.neck_m * np.sqrt(intrinsics.fx * intrinsics.fy) / float(np.median(z))))
    if r < 1:
        return [m]
    pad = r + 2
    y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, m.shape[0])
    x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, m.shape[1])
    sub = m[y0:y1, x0:x1]
    core = cv2.erode(fill_holes(sub).astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
    big = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= params.min_core_fraction * sub.sum()]
    if len(big) < 2:
        return [m]
    markers = np.zeros(sub.shape, np.int32)
    markers[~sub] = 1                                  # background: everything outside the component
    for k, i in enumerate(big):
        markers[(lab == i) & sub] = k + 2
    cv2.watershed(np.ascontiguousarray(rgb[y0:y1, x0:x1]), markers)
    out = []
    for k in range(len(big)):
        part = np.zeros(m.shape, bool)
        part[y0:y1, x0:x1] = (markers == k + 2) & sub
        out.append(part)
    return out
