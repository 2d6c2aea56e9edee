"""The throughput cycle's re-check before each pointing: is the target still where its capture saw it?

The throughput cycle (`[cycle] mode = "throughput"`, cell/cycle.py) points at every sure part of
one capture in turn, so a part may be pointed at seconds after the frame it was recognised in;
the operator may have moved it meanwhile. Before each approach the arm rests above the target
and the wrist camera takes a fresh frame. Depth is no use there (the camera is ~0.2 m above the
table, under the D455's Min-Z of 0.52 m), so the check compares colours: the target's pixels and
a ring of table around it in the capture (`sample`) become 3-D points (a target pixel at its own
depth, the ring's pixels, and a target pixel without depth, where its ray meets the horizontal
plane at the median height of their depth), are projected into the fresh frame, and the colours
the two views see at the same points are correlated (zero-mean normalised cross-correlation
over the three channels). A part in place keeps its contrast with the table around it (score
near 1); a part taken away or moved by a centimetre or more leaves table where it was.

Chosen on the throughput cycle's own re-checks in tune scenes 1000-1009 (66 re-checks; each
part then moved in the simulated world and the fresh frame rendered again, bench/reports/
throughput.md): unchanged 0.49-0.98 (5th percentile 0.53), moved 10 mm at most 0.43, 20 mm at
most 0.38, 40 mm at most 0.23, taken away at most 0.12. MIN_SCORE = 0.45 caught every move of 10 mm
or more there; a smaller nudge can pass. A false alarm costs a re-capture (cell/cycle.py: a part
whose check fails again on a fresh capture, as that capture's first part, is pointed at on it).
Frames: base (m).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from motion.transforms import inv_T
from perception.frames import RGBDFrame
from perception.geometry import pixel_rays

MIN_SCORE = 0.45         # the correlation a target in place reaches (module docstring)
MIN_IN_VIEW = 0.6        # the share of the sampled points the fresh frame must see
RING_PX = 12             # the table ring's width around the target in the capture (px, ~12 mm at 0.65 m)
OTHERS_MARGIN_PX = 3     # other parts' masks, grown by this, are left out of the ring (they may be taken away)


@dataclass(frozen=True)
class RecheckSample:
    """The target and its ring as the capture saw them: points (N, 3) in base (m) on their planes,
    their capture colours (N, 3) RGB, and how many of the first rows are the target's."""

    points_base: np.ndarray
    rgb: np.ndarray
    n_target: int


@dataclass(frozen=True)
class RecheckResult:
    """score: the correlation (-1..1, module docstring); in_view: the share of the sampled points
    inside the fresh frame; unchanged: the target may be pointed at; why: '' or the reason not."""

    score: float
    in_view: float
    unchanged: bool
    why: str

    def record(self) -> dict:
        return {"score": self.score, "in_view": self.in_view, "unchanged": self.unchanged, "why": self.why}


def _disc(radius_px: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))


def _on_plane(frame: RGBDFrame, pixels: np.ndarray, T_base_cam: np.ndarray, own_depth: bool = False
              ) -> np.ndarray | None:
    """The base points (N, 3) where the rays of `pixels` (H x W bool) meet the horizontal plane at
    the median base height of their valid depth (`own_depth`: a pixel with valid depth at that
    depth instead); None without valid depth or with a ray that does not reach the plane."""
    v, u = np.nonzero(pixels)
    valid = frame.depth[v, u] > 0
    if not valid.any():
        return None
    x, y = pixel_rays(u, v, frame.intrinsics)
    rays_cam = np.stack([x, y, np.ones_like(x)], axis=1)
    p_cam = rays_cam[valid] * frame.depth[v, u][valid, None]
    z_plane = float(np.median(p_cam @ T_base_cam[2, :3] + T_base_cam[2, 3]))
    d = rays_cam @ T_base_cam[:3, :3].T
    o = T_base_cam[:3, 3]
    if np.any(np.abs(d[:, 2]) < 1e-9):
        return None
    lam = (z_plane - o[2]) / d[:, 2]
    if np.any(lam <= 0):
        return None
    points = o + lam[:, None] * d
    if own_depth:
        points[valid] = p_cam @ T_base_cam[:3, :3].T + o
    return points


def sample(frame: RGBDFrame, mask: np.ndarray, others: np.ndarray, T_base_cam: np.ndarray) -> RecheckSample | None:
    """The target (`mask`, H x W bool) and a RING_PX ring of table around it, less the other parts
    (`others`, H x W bool, grown by OTHERS_MARGIN_PX), of `frame` taken at T_base_cam; None when
    either has no valid depth (nothing to check against: the caller re-captures)."""
    mask = np.asarray(mask, bool)
    ring = cv2.dilate(mask.astype(np.uint8), _disc(RING_PX)).astype(bool) & ~mask
    ring &= ~cv2.dilate(np.asarray(others, np.uint8), _disc(OTHERS_MARGIN_PX)).astype(bool)
    target_pts, ring_pts = _on_plane(frame, mask, T_base_cam, own_depth=True), _on_plane(frame, ring, T_base_cam)
    if target_pts is None or ring_pts is None:
        return None
    rgb = np.concatenate([frame.rgb[mask], frame.rgb[ring]]).astype(np.float64)
    return RecheckSample(np.concatenate([target_pts, ring_pts]), rgb, len(target_pts))


def recheck(s: RecheckSample | None, frame: RGBDFrame, T_base_cam: np.ndarray) -> RecheckResult:
    """Compare the capture's `s` with the fresh `frame` taken at T_base_cam (module docstring)."""
    if s is None:
        return RecheckResult(0.0, 0.0, False, "the capture has no valid depth on the target or around it")
    K = frame.intrinsics
    p_cam = s.points_base @ inv_T(T_base_cam)[:3, :3].T + inv_T(T_base_cam)[:3, 3]
    front = p_cam[:, 2] > 1e-3
    uv = np.full((len(p_cam), 2), -1.0)
    if front.any():
        uv[front] = cv2.projectPoints(p_cam[front], np.zeros(3), np.zeros(3), K.K,
                                      np.asarray(K.dist, np.float64))[0].reshape(-1, 2)
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    seen = front & (u >= 0) & (v >= 0) & (u < K.width) & (v < K.height)
    in_view = float(seen.mean())
    target_seen = seen[:s.n_target].mean()
    if in_view < MIN_IN_VIEW or target_seen < MIN_IN_VIEW:
        return RecheckResult(0.0, in_view, False, f"the fresh frame sees {in_view:.0%} of the target's region "
                             f"(needs {MIN_IN_VIEW:.0%})")
    a = s.rgb[seen] - s.rgb[seen].mean(axis=0)
    b = frame.rgb[v[seen], u[seen]].astype(np.float64)
    b -= b.mean(axis=0)
    score = float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum() + 1e-9))
    if score < MIN_SCORE:
        return RecheckResult(score, in_view, False, f"the target's region changed since its capture "
                             f"(correlation {score:.2f} < {MIN_SCORE}): moved or taken away")
    return RecheckResult(score, in_view, True, "")
