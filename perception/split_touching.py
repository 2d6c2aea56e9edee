"""Split a depth component that holds several touching parts.

Parts poured on a table touch; a height threshold then gives one connected component for
two parts, and the mask matches neither. Two convex parts touch along a neck much narrower
than either part, so the component is eroded by a disc of radius `neck_m` (its holes filled
first, so a nut's ring stays whole): every piece that survives with at least
`min_core_fraction` of the component's area is one part's core. With two or more cores, each
pixel of the component goes to a core by a marker watershed on the colour image (the
boundary follows the colour edge between two parts, or the neck between same-coloured ones).
A single part has one core (gear teeth, thread and corners vanish under the erosion, the
body survives), so it is left whole. Every pixel of the component ends in some part: what the
watershed leaves to the background goes to the nearest part.

A black part loses depth along its edges (the D455 returns none on black PLA), which narrows a
lying black screw where its head meets the shaft until the erosion cuts it there, and half a
screw measures as a smaller class: a wrong pick. So a dark component's depthless rim pixels
that are as dark as it count when finding cores (`_dark_dropout`; the parts returned keep
the component's own pixels). A coloured component gets no such fill: the depthless pixels
beside it are the projector's shadows between parts, and filling them would bridge two
touching parts (measured: it lowered localisation recall on the tune tiers by 2.8 pp).

The one exception is a part's stereo shadow on itself (`_shadow_cracks`): a lying screw's head
hides a 1-2 px strip of its own shaft from the right imager, a crack right across the component
that the erosion widens into a cut (a lone screw_i measured as a screw_c and a screw_f). Only
runs of at most 2 depthless pixels along an image row, with the part's pixels of one colour at
both ends and the nearer one on the right, are filled. Two touching parts of one colour whose only
gap is such a shadow stay merged (measured on the tune tiers: one pair, two grey screws head to
head; a 3 x 3 closing of every gap instead lost 14 parts, up to 1.7 pp of localisation recall).

Parts that touch face to face leave no neck. Each part is printed in one colour, so a piece
that is two colours, each in regions the size of a part, is split again with those regions as
cores (`_colour_cores`), one colour off per pass. Black is left out of that test (no stable
chromaticity), so a black part touching another face to face stays merged with it.

Units: `neck_m` on the surface (metres), converted with the component's median depth.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.frames import Intrinsics
from perception.geometry import fill_holes
from perception.mask_grow import chromaticity


@dataclass(frozen=True)
class SplitParams:
    """neck_m: half-width (m) of the widest neck that still separates two parts;
    min_core_fraction: a core smaller than this share of the component is noise;
    dark_ratio: a pixel (or a component) darker (max channel) than this share of the table
    is black PLA; colour_split: split pieces that are two colours (see `_colour_cores`, which
    the colour_* thresholds belong to; min_colour_area_m2 is a little under the visible area of
    the smallest part, a lying screw_f)."""

    neck_m: float = 0.003
    min_core_fraction: float = 0.06
    dark_ratio: float = 0.35
    colour_split: bool = True
    colour_distance: float = 0.12
    min_colour_area_m2: float = 1.0e-4
    colour_coherence: float = 0.8


def split_component(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics,
                    params: SplitParams = SplitParams()) -> list[np.ndarray]:
    """The bool H x W masks of the parts in one component `mask` (one mask if it is one part)."""
    m = np.asarray(mask, bool)
    ys, xs = np.nonzero(m)
    z = depth[ys, xs]
    z = z[z > 0]
    if ys.size == 0 or z.size == 0:
        return [m]
    px_per_m = float(np.sqrt(intrinsics.fx * intrinsics.fy)) / float(np.median(z))
    r = int(round(params.neck_m * px_per_m))
    if r < 1:
        return [m]
    pad = r + 4
    y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, m.shape[0])
    x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, m.shape[1])
    sub = m[y0:y1, x0:x1]
    patch, patch_depth = rgb[y0:y1, x0:x1], depth[y0:y1, x0:x1]
    near = cv2.dilate(sub.astype(np.uint8), _disc(r)).astype(bool)        # within the neck radius
    table = _table_brightness(patch, patch_depth, near)
    pieces = _watershed(patch, sub, _neck_cores(patch, patch_depth, sub, near, r, table, params))
    if params.colour_split:
        pieces = [q for piece in pieces for q in _split_by_colour(patch, piece, table, params, px_per_m)]
    if len(pieces) < 2:
        return [m]
    out = []
    for piece in pieces:
        part = np.zeros(m.shape, bool)
        part[y0:y1, x0:x1] = piece
        out.append(part)
    return out


def _disc(radius_px: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))


def _table_brightness(rgb: np.ndarray, depth: np.ndarray, near: np.ndarray) -> float | None:
    """Median brightness (max channel, 0-255) of the table in a thin ring just outside `near`
    (the component dilated by the neck radius; pixels with depth), or None when there is no ring."""
    ring = ~near & (depth > 0) & cv2.dilate(near.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    return float(np.median(rgb[ring].max(axis=1))) if ring.any() else None


def _neck_cores(rgb: np.ndarray, depth: np.ndarray, comp: np.ndarray, near: np.ndarray, radius_px: int,
                table: float | None, params: SplitParams) -> list[np.ndarray]:
    """The cores left by eroding the component (holes filled, a dark part's rim within `near`
    restored) by a disc of `radius_px`: one per part when parts touch at a neck (see the module
    docstring)."""
    body = comp | _dark_dropout(rgb, depth, comp, near, table, params.dark_ratio) | _shadow_cracks(rgb, depth, comp)
    core = cv2.erode(fill_holes(body).astype(np.uint8), _disc(radius_px))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
    return [(lab == i) & comp for i in range(1, n)
            if stats[i, cv2.CC_STAT_AREA] >= params.min_core_fraction * comp.sum()]


def _watershed(rgb: np.ndarray, comp: np.ndarray, cores: list[np.ndarray]) -> list[np.ndarray]:
    """The component's pixels shared out among `cores` by a marker watershed on the colour
    image (every pixel ends in some piece); [comp] when there are fewer than two cores."""
    if len(cores) < 2:
        return [comp]
    markers = np.zeros(comp.shape, np.int32)
    markers[~comp] = 1                                  # background: everything outside the component
    for k, core in enumerate(cores):
        markers[core] = k + 2
    cv2.watershed(np.ascontiguousarray(rgb), markers)
    return _claim_leftovers([(markers == k + 2) & comp for k in range(len(cores))], comp)


def _shadow_cracks(rgb: np.ndarray, depth: np.ndarray, comp: np.ndarray, max_px: int = 2,
                   colour_tol: float = 0.03) -> np.ndarray:
    """The depthless pixels of a part's own stereo occlusion shadow across it: a lying screw's
    taller head hides the strip of shaft just left of it from the right imager (a band on the
    left of a nearer edge, sim/d455.py; about 1 px at 0.6 m), which cracks the component across,
    and eroding a crack cuts the part in two however wide the part is there.

    A pixel counts when it lies in a run of at most `max_px` depthless pixels along an image row
    (the stereo baseline is horizontal) with the component at both ends, the right end nearer than
    the left (the occluder is on the right), and both ends of one colour (chromaticity within
    `colour_tol`): one part is printed in one colour, so the shadow of one part across another of
    a different colour stays a cut."""
    out = np.zeros_like(comp)
    chroma = chromaticity(rgb)
    w = comp.shape[1]
    for run in range(1, max_px + 1):
        if w < run + 2:
            break
        gap = np.ones((comp.shape[0], w - run - 1), bool)
        for k in range(run):
            gap &= (depth[:, 1 + k:w - run + k] <= 0) & ~comp[:, 1 + k:w - run + k]
        left, right = slice(0, w - run - 1), slice(run + 1, w)
        crack = (gap & comp[:, left] & comp[:, right] & (depth[:, right] < depth[:, left])
                 & (np.abs(chroma[:, left] - chroma[:, right]).max(axis=2) <= colour_tol))
        for k in range(run):
            out[:, 1 + k:w - run + k] |= crack
    return out


def _dark_dropout(rgb: np.ndarray, depth: np.ndarray, comp: np.ndarray, near: np.ndarray, table: float | None,
                  dark_ratio: float, like: float = 1.6) -> np.ndarray:
    """The pixels without depth in `near` (the neck radius around a dark component) that are as
    dark as it: the D455 returns no depth along the edges of black PLA, which thins a lying black screw so
    that the erosion cuts its head from its shaft. A component counts as dark when its median
    brightness (max channel) is under `dark_ratio` of the table's; a pixel joins when it is no
    brighter than `like` times the component."""
    bright = rgb.max(axis=2).astype(np.float32)
    level = float(np.median(bright[comp]))
    if table is None or level >= dark_ratio * table:
        return np.zeros_like(comp)
    return near & ~comp & (depth <= 0) & (bright <= like * max(level, 1.0))


def _colour_cores(rgb: np.ndarray, comp: np.ndarray, table: float | None, params: SplitParams,
                  px_per_m: float) -> list[np.ndarray]:
    """One core per part-sized region when the component holds two clearly different colours
    (two parts touching flat to flat leave no neck, but each part is printed in one colour),
    else [].

    Pixels are clustered in two by chromaticity (r, g, b)/(r + g + b), which shading does
    not change; pixels darker than `dark_ratio` of the table are left out (chromaticity is
    noise there, and a grey part's shaded side is that dark), so a black part touching
    another stays merged with it. The split needs the two cluster centres at least
    `colour_distance` apart and each cluster mostly (`colour_coherence`) made of connected
    regions of at least `min_colour_area_m2` (converted with `px_per_m`): each such region is
    a core (two red nuts apart from each other on either side of a green one are three cores)."""
    inner = cv2.erode(comp.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)  # edges mix colours
    if table is not None:
        inner &= rgb.max(axis=2) >= params.dark_ratio * table           # chromaticity is noise on black
    min_region = params.min_colour_area_m2 * px_per_m ** 2
    if inner.sum() < 2 * min_region:
        return []
    x = rgb[inner].astype(np.float32) + 1.0
    feat = x / x.sum(axis=1, keepdims=True)
    labels, distance = _two_means(feat)
    if distance < params.colour_distance:
        return []
    cores = []
    for k in (0, 1):
        cluster = np.zeros(comp.shape, np.uint8)
        cluster[inner] = labels == k
        size = int(cluster.sum())
        cluster = cv2.morphologyEx(cluster, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        m, lab, stats, _ = cv2.connectedComponentsWithStats(cluster, connectivity=8)
        regions = [i for i in range(1, m) if stats[i, cv2.CC_STAT_AREA] >= min_region]
        if not regions or sum(stats[i, cv2.CC_STAT_AREA] for i in regions) < params.colour_coherence * size:
            return []                                    # too small, or speckle rather than a part
        cores += [lab == i for i in regions]
    return cores


def _split_by_colour(rgb: np.ndarray, piece: np.ndarray, table: float | None, params: SplitParams,
                     px_per_m: float, passes: int = 3) -> list[np.ndarray]:
    """`piece` split by colour (`_colour_cores` + watershed), each result split again, up to
    `passes` passes in all: a component of three colours splits one colour off per pass."""
    pieces = _watershed(rgb, piece, _colour_cores(rgb, piece, table, params, px_per_m))
    if len(pieces) < 2 or passes <= 1:
        return pieces
    return [q for p in pieces for q in _split_by_colour(rgb, p, table, params, px_per_m, passes - 1)]


def _two_means(feat: np.ndarray, iterations: int = 10) -> tuple[np.ndarray, float]:
    """(labels 0/1, distance of the two centres) of a deterministic 2-means of the rows of
    `feat`: first centre the median row, second the row farthest from it."""
    c0 = np.median(feat, axis=0)
    c1 = feat[int(np.argmax(np.linalg.norm(feat - c0, axis=1)))]
    labels = np.zeros(len(feat), np.int64)
    for _ in range(iterations):
        new = (np.linalg.norm(feat - c1, axis=1) < np.linalg.norm(feat - c0, axis=1)).astype(np.int64)
        if new.min() == new.max():
            return new, 0.0
        c0, c1 = feat[new == 0].mean(axis=0), feat[new == 1].mean(axis=0)
        if np.array_equal(new, labels):
            break
        labels = new
    return labels, float(np.linalg.norm(c0 - c1))


def _claim_leftovers(pieces: list[np.ndarray], component: np.ndarray) -> list[np.ndarray]:
    """Give the component's pixels that the watershed left to the background or to a ridge to
    the nearest piece, growing every piece one pixel a round inside the component: every
    pixel above the table belongs to some part."""
    pieces = [p.copy() for p in pieces]
    k = np.ones((3, 3), np.uint8)
    left = component & ~np.logical_or.reduce(pieces)
    while left.any():
        grown = False
        for p in pieces:
            new = cv2.dilate(p.astype(np.uint8), k).astype(bool) & left
            if new.any():
                p |= new
                left &= ~new
                grown = True
        if not grown:
            break                                      # pixels not connected to any piece
    return pieces

