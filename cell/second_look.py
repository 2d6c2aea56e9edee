"""The second look: a view centred over a part the cell is not sure of, and one decision over both views.

Partly out of view (`out_of_view`). A mask that reaches the image border shows part of a part:
its measured size is too small and its centroid (where the arm would point) is pulled inwards,
while the recognizer may still call it sure. The cell judges such a recognition not sure,
whatever its scores, so it gets a second look instead of a pointing.

The view (`view_pose`). The camera's optical axis points straight down (-z of base) through
the part's back-projected point p_base (base frame, m), the camera origin `distance_m` above
it; the image x axis is the reference camera's (home's) x axis projected on the table, so the
wrist turns as little as possible. The D455 gives no depth nearer than its Min-Z (0.52 m,
sim/d455.py), so the distance must stay above it with the part's height to spare (the
config's default, 0.58 m, is 7 cm nearer than home: axial noise, which grows with z^2, drops by
a fifth). The pose is not compensated for the robot's own kinematics (the hover is): the
view need not be exact, the second frame is back-projected through the flange pose the robot
reports at capture.

Matching (`match_part`). The part in the second view is the recognition whose back-projected
mask points come nearest, on the table plane, to the home view's point, within `tol_m`. Not the
nearest mask *centroid*, as one might first write: when the home mask was cut by the image
border its centroid lies up to half a part away from the whole part's, but it still lies on
the part (on its visible piece), so its distance to the part's own mask points is ~0, to a
neighbour's at least the scene's part gap; the centroid of a nut (in its hole) is within the
hole's radius of its own mask (18 mm for nut_g, the largest: the default tolerance is 25 mm).

Fusion (`fuse_views`). The decision over both views is the recognizer's own decision
(perception.fusion.decide: margin-conditioned size fusion and the decisive-size rule) on
pooled evidence:
- appearance: the mean of the per-class appearance scores s_c of the views that show the whole
  part (a crop cut by the image border looks like no support view, so a home view that touched
  the border is left out and the second view decides alone); two noisy views of the same part
  averaged are a better estimate of its s_c than either;
- size: one measurement, the second view's when it is reliable (nearer, centred: more pixels,
  less noise), else the home view's when that is reliable and whole, else the second view's
  unreliable one (no size evidence, which the cell's floors then refuse where it was needed).
  Sizes are not averaged: one biased view (a cut mask, a depth hole) would drag the mean.
The fused recognition carries the second view's mask and box (that is where the arm points
from) and is judged with the same floors as any other (cell.selection.judge).
"""
from __future__ import annotations

from dataclasses import replace
from typing import Sequence

import numpy as np

from cell.selection import Judgement
from motion.transforms import inv_T, make_T, transform_points
from perception.frames import RGBDFrame
from perception.fusion import decide
from perception.geometry import Measurement, backproject_mask
from perception.recognizer import Recognition, Recognizer

BORDER_PX = 2     # a mask pixel this close to the image edge (px) means the part may go on beyond it
# Two captures from home see a part that was not moved through the same mask, so its point
# (base, m) agrees to the depth noise (~1 mm); a part within this of one that had its second
# look is that part (and gets no other).
SAME_PART_M = 0.01


def touches_border(mask: np.ndarray, border_px: int = BORDER_PX) -> bool:
    """Whether the bool H x W mask has a pixel within `border_px` of the image edge."""
    m = np.asarray(mask, dtype=bool)
    b = max(int(border_px), 1)
    return bool(m[:b].any() or m[-b:].any() or m[:, :b].any() or m[:, -b:].any())


def out_of_view(judgements: Sequence[Judgement], border_px: int = BORDER_PX) -> list[Judgement]:
    """The judgements with every one whose mask touches the image border made not sure."""
    out = []
    for j in judgements:
        if touches_border(j.recognition.mask, border_px):
            why = "partly out of view: the mask touches the image border, so its size and centre are unknown"
            j = replace(j, sure=False, why_not=why + (f" (and {j.why_not})" if j.why_not else ""))
        out.append(j)
    return out


def view_pose(p_base: np.ndarray, distance_m: float, T_base_cam_ref: np.ndarray, T_flange_cam: np.ndarray,
              T_flange_tcp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_base_tcp, T_base_cam) of the second view over p_base (see the module docstring).

    p_base: (3,) base frame, m; T_base_cam_ref: the camera pose whose image x axis the view
    keeps (home's); T_flange_cam: the calibrated mount; T_flange_tcp: the planning model's TCP."""
    p = np.asarray(p_base, dtype=float).reshape(3)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"part point {p} is not finite")
    z = np.array([0.0, 0.0, -1.0])
    x = np.asarray(T_base_cam_ref, dtype=float)[:3, 0].copy()
    x[2] = 0.0
    if np.linalg.norm(x) < 1e-6:                    # reference camera looking sideways: any yaw
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    T_base_cam = make_T(np.column_stack([x, np.cross(z, x), z]), p - distance_m * z)
    return T_base_cam @ inv_T(T_flange_cam) @ T_flange_tcp, T_base_cam


def match_part(p_base: np.ndarray, frame: RGBDFrame, recognitions: Sequence[Recognition],
               T_base_cam: np.ndarray, tol_m: float) -> tuple[int | None, float | None]:
    """(index, distance m) of the recognition in `frame` that is the part at p_base, or
    (None, nearest distance or None) when none comes within tol_m (see the module docstring).

    T_base_cam: the camera pose of `frame` at capture; distances are horizontal (base x, y)."""
    p = np.asarray(p_base, dtype=float).reshape(3)
    best, best_d = None, None
    for k, rec in enumerate(recognitions):
        pts_cam = backproject_mask(frame.depth, rec.mask, frame.intrinsics)
        if len(pts_cam) == 0:
            continue
        d = float(np.min(np.linalg.norm(transform_points(T_base_cam, pts_cam)[:, :2] - p[:2], axis=1)))
        if best_d is None or d < best_d:
            best, best_d = k, d
    if best_d is None or best_d > tol_m:
        return None, best_d
    return best, best_d


def fuse_views(home: Recognition, second: Recognition, recognizer: Recognizer, home_whole: bool) -> Recognition:
    """One recognition of a part from its home and second views (see the module docstring).

    home_whole: whether the home view showed the whole part (its mask did not touch the border)."""
    names = recognizer.class_names
    views = [home, second] if home_whole else [second]
    appearance = np.mean([[v.appearance[n] for n in names] for v in views], axis=0)
    meas = _size_measurement(home, second, home_whole)
    d = decide(appearance, recognizer.profiles, meas, recognizer.fusion)
    name = names[d.index]
    return replace(second, fine_class=name, coarse_label=recognizer.inventory.coarse_of(name),
                   scores={n: float(v) for n, v in zip(names, d.fused_scores)},
                   appearance={n: float(v) for n, v in zip(names, appearance)},
                   margin=float(d.margin), fused=bool(d.fused), measurement=meas,
                   ruled_out=tuple(n for n, out in zip(names, d.ruled_out) if out))


def _size_measurement(home: Recognition, second: Recognition, home_whole: bool) -> Measurement:
    if second.measurement.reliable or not (home_whole and home.measurement.reliable):
        return second.measurement
    # the home camera's axes and centroid are not this frame's: keep only the extents
    return replace(home.measurement, axes_cam=None, centroid_cam=None)


def view_summary(j: Judgement | None) -> dict | None:
    """What one view decided, for the cycle record."""
    if j is None:
        return None
    r = j.recognition
    return {"class": r.fine_class, "sure": j.sure, "why_not": j.why_not, "posterior": j.posterior,
            "margin": j.fused_margin, "size_fused": r.fused,
            "extents_m": None if r.extents_m is None else list(r.extents_m),
            "unreliable_reason": r.unreliable_reason}
