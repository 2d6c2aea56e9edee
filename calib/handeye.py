"""Eye-in-hand hand-eye calibration: closed-form OpenCV solutions, data checks, refinement.

`solve_hand_eye(views, T_base_flange, intrinsics)` is the whole solve:
1. drops views the detector rejected (reason kept), refuses < 3 views, non-rigid poses and
   millimetre translations;
2. refuses rotation sets that span one axis (`rotation_spread_deg`);
3. runs every closed-form method of cv2.calibrateHandEye and keeps the one whose per-view
   T_base_target agree best; views that disagree with the rest are rejected; when no method
   gives consistent T_base_target, the common convention and unit mistakes are tried and the
   one that fits is named in the refusal;
4. refines T_flange_cam and T_base_target jointly over every corner (calib.refine).

T_base_flange[i]: flange pose in `base` at view i (gripper->base in OpenCV's words), metres.
T_cam_target: board pose in `cam` (target->cam, what solvePnP returns). Result: T_flange_cam.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from calib.consistency import (COMMON_MISTAKES, ConsistencySpread, DataLimits, as_pose_stack, board_in_base,
                               check_rotation_spread, check_views_and_units, consistency_spread, mean_pose)
from calib.errors import DegenerateData
from calib.refine import RefineOptions, RefineResult, refine_hand_eye
from calib.target import BoardView
from motion.transforms import make_T
from perception.frames import Intrinsics

CLOSED_FORM_METHODS: dict[str, int] = {
    "TSAI": cv2.CALIB_HAND_EYE_TSAI,
    "PARK": cv2.CALIB_HAND_EYE_PARK,
    "HORAUD": cv2.CALIB_HAND_EYE_HORAUD,
    "ANDREFF": cv2.CALIB_HAND_EYE_ANDREFF,
    "DANIILIDIS": cv2.CALIB_HAND_EYE_DANIILIDIS,
}

# Board points where the consistency spread is measured when no board is given: a 0.2 m square.
_DEFAULT_OUTLINE = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.2, 0.2, 0.0], [0.0, 0.2, 0.0]])


def closed_form_hand_eye(T_base_flange: Sequence[np.ndarray], T_cam_target: Sequence[np.ndarray], *,
                         method: str = "TSAI") -> np.ndarray:
    """T_flange_cam (4x4) by cv2.calibrateHandEye with `method` (a CLOSED_FORM_METHODS name).

    The method goes to OpenCV as a keyword: passed positionally it lands in an output slot and
    TSAI runs silently. Raises DegenerateData when OpenCV returns NaN or an improper rotation."""
    if method not in CLOSED_FORM_METHODS:
        raise ValueError(f"unknown hand-eye method {method!r}; choose one of {', '.join(CLOSED_FORM_METHODS)}")
    bf = np.asarray(T_base_flange, np.float64)
    ct = np.asarray(T_cam_target, np.float64)
    try:
        R, t = cv2.calibrateHandEye(R_gripper2base=list(bf[:, :3, :3]), t_gripper2base=list(bf[:, :3, 3:4]),
                                    R_target2cam=list(ct[:, :3, :3]), t_target2cam=list(ct[:, :3, 3:4]),
                                    method=CLOSED_FORM_METHODS[method])
    except cv2.error as err:
        raise DegenerateData("closed_form_failed", f"cv2.calibrateHandEye ({method}) failed: {err.msg}; "
                             "the poses are degenerate or their conventions are wrong") from err
    T = make_T(np.asarray(R), np.asarray(t).reshape(3))
    if not np.all(np.isfinite(T)) or abs(np.linalg.det(T[:3, :3]) - 1.0) > 1e-3:
        raise DegenerateData("closed_form_failed",
                             f"cv2.calibrateHandEye ({method}) returned NaN or an improper rotation; "
                             "the poses are degenerate or their conventions are wrong")
    return T


@dataclass
class ClosedFormResult:
    """One closed-form method's T_flange_cam and the consistency spread it leaves (mm, deg RMS)."""

    method: str
    T_flange_cam: np.ndarray
    spread_mm: float
    spread_deg: float


def all_closed_form(T_base_flange: np.ndarray, T_cam_target: np.ndarray,
                    outline_target: np.ndarray = _DEFAULT_OUTLINE) -> dict[str, ClosedFormResult]:
    """Every CLOSED_FORM_METHODS result that OpenCV returns valid, with its consistency spread."""
    out: dict[str, ClosedFormResult] = {}
    for name in CLOSED_FORM_METHODS:
        try:
            X = closed_form_hand_eye(T_base_flange, T_cam_target, method=name)
        except DegenerateData:
            continue
        s = consistency_spread(board_in_base(T_base_flange, T_cam_target, X), outline_target)
        out[name] = ClosedFormResult(name, X, s.rms_mm, s.rms_deg)
    return out


def _best(results: dict[str, ClosedFormResult]) -> ClosedFormResult | None:
    return min(results.values(), key=lambda r: r.spread_mm) if results else None


def _acceptable(r: ClosedFormResult | None, limits: DataLimits) -> bool:
    """Consistent views and a camera within max_mount_offset_m of the flange."""
    return (r is not None and r.spread_mm <= limits.max_spread_mm and r.spread_deg <= limits.max_spread_deg
            and float(np.linalg.norm(r.T_flange_cam[:3, 3])) <= limits.max_mount_offset_m)


def diagnose_conventions(T_base_flange: np.ndarray, T_cam_target: np.ndarray, limits: DataLimits,
                         outline_target: np.ndarray = _DEFAULT_OUTLINE) -> DegenerateData:
    """The refusal for data no closed-form method makes consistent: tries the common mistakes
    (inverted pose lists, millimetres) and names the one that makes the data consistent."""
    base = _best(all_closed_form(T_base_flange, T_cam_target, outline_target))
    if base is None:
        base_txt = "no closed-form method returned a valid rotation"
    elif base.spread_mm <= limits.max_spread_mm and base.spread_deg <= limits.max_spread_deg:
        base_txt = (f"the views agree ({base.spread_mm:.1f} mm spread) but put the camera "
                    f"{np.linalg.norm(base.T_flange_cam[:3, 3]):.2f} m from the flange (limit "
                    f"{limits.max_mount_offset_m:g} m), the signature of swapped inputs")
    else:
        base_txt = (f"the board pose in base differs between views by {base.spread_mm:.1f} mm / "
                    f"{base.spread_deg:.2f} deg RMS (limit {limits.max_spread_mm:g} mm / {limits.max_spread_deg:g} deg)")
    tried = []
    for code, (message, fix) in COMMON_MISTAKES.items():
        bf, ct = fix(T_base_flange, T_cam_target)
        best = _best({m: r for m, r in all_closed_form(bf, ct, outline_target).items() if _acceptable(r, limits)})
        if best is not None:
            tried.append((best.spread_mm, best.spread_deg, code, message))
    tried.sort()
    if tried:
        mm, deg, code, message = tried[0]
        far_mount = base is not None and np.linalg.norm(base.T_flange_cam[:3, 3]) > limits.max_mount_offset_m
        if base is None or far_mount or mm < 0.3 * base.spread_mm:
            return DegenerateData(code, f"inconsistent hand-eye data: {base_txt}. Likely cause: {message} "
                                        f"(that makes the spread {mm:.1f} mm / {deg:.2f} deg)")
    return DegenerateData(
        "inconsistent",
        f"inconsistent hand-eye data: {base_txt}, and neither inverted poses nor millimetres explain it. "
        "Check that the board did not move, that each flange pose was read when its image was taken, "
        "and that flange poses come from the controller (TCP offset zero), not from nominal FK")


@dataclass(frozen=True)
class SolveOptions:
    """limits: when data is refused; refine: run the joint refinement (else the best closed form
    is the result); consistency_outlier_factor / consistency_outlier_min_mm: a view whose board
    pose in base is off by more than max(factor x median, min_mm) is rejected before refining."""

    limits: DataLimits = DataLimits()
    refine: bool = True
    refine_options: RefineOptions = RefineOptions()
    consistency_outlier_factor: float = 4.0
    consistency_outlier_min_mm: float = 3.0


@dataclass
class ViewResidual:
    """Per-view residuals under the final result: reprojection RMS (px), board pose in base
    off the common T_base_target (mm at the board outline, deg), number of corners."""

    index: int
    rms_px: float
    consistency_mm: float
    consistency_deg: float
    n_corners: int
    used: bool


@dataclass
class HandEyeResult:
    """The calibration. T_flange_cam / T_base_target 4x4 (m). views_used: input indices;
    views_rejected: index -> reason; closed_form: every OpenCV method on the same views;
    rotation_spread_deg (3,); consistency: spread of the used views around T_base_target;
    covariance_flange_cam 6x6 over [rotation (rad, cam axes), translation (m)]."""

    T_flange_cam: np.ndarray
    T_base_target: np.ndarray
    method: str
    views_used: list[int]
    views_rejected: dict[int, str]
    per_view: list[ViewResidual]
    rms_px: float
    consistency: ConsistencySpread
    rotation_std_deg: float
    translation_std_mm: float
    covariance_flange_cam: np.ndarray
    closed_form: dict[str, ClosedFormResult]
    best_closed_form: str
    rotation_spread_deg: np.ndarray
    residuals_px: dict[int, np.ndarray] = field(default_factory=dict)


def _reject_consistency_outliers(bf: np.ndarray, ct: np.ndarray, X: np.ndarray, outline: np.ndarray,
                                 options: SolveOptions) -> tuple[np.ndarray, np.ndarray]:
    """Boolean keep mask over views and per-view deviation (mm) for the given X."""
    s = consistency_spread(board_in_base(bf, ct, X), outline)
    med = float(np.median(s.per_view_mm))
    limit = max(options.consistency_outlier_factor * med, options.consistency_outlier_min_mm)
    return s.per_view_mm <= limit, s.per_view_mm


def solve_hand_eye(views: Sequence[BoardView], T_base_flange: Sequence[np.ndarray], intrinsics: Intrinsics,
                   options: SolveOptions = SolveOptions(), outline_target: np.ndarray | None = None) -> HandEyeResult:
    """Calibrate T_flange_cam from board views and the flange pose of each (see module doc).

    views[i] is the detection of image i, T_base_flange[i] (4x4, m) the flange pose at that
    moment; outline_target (K, 3) board points where spreads are measured (BoardSpec.outline_target())."""
    limits = options.limits
    if len(views) != len(T_base_flange):
        raise DegenerateData("invalid_pose", f"{len(views)} views but {len(T_base_flange)} flange poses; pair them one to one")
    outline = _DEFAULT_OUTLINE if outline_target is None else np.asarray(outline_target, np.float64)
    rejected: dict[int, str] = {i: f"{v.reason}: {v.detail}" for i, v in enumerate(views) if not v.accepted}
    idx = [i for i, v in enumerate(views) if v.accepted and v.T_cam_target is not None]
    if len(idx) < limits.min_views:
        reasons = "; ".join(f"view {i}: {r}" for i, r in sorted(rejected.items())[:5])
        raise DegenerateData("too_few_views",
                             f"only {len(idx)} usable view(s) of {len(views)}; hand-eye calibration needs at least "
                             f"{limits.min_views} (15-25 recommended)" + (f". Rejected: {reasons}" if reasons else ""))
    bf_all = as_pose_stack([T_base_flange[i] for i in idx], "T_base_flange")
    ct_all = as_pose_stack([views[i].T_cam_target for i in idx], "T_cam_target")
    check_views_and_units(bf_all, ct_all, limits)
    spread = check_rotation_spread(bf_all, limits)

    closed = all_closed_form(bf_all, ct_all, outline)
    best = _best(closed)
    if best is None:
        raise diagnose_conventions(bf_all, ct_all, limits, outline)
    keep = np.ones(len(idx), bool)
    if np.linalg.norm(best.T_flange_cam[:3, 3]) > limits.max_mount_offset_m and \
            best.spread_mm <= limits.max_spread_mm and best.spread_deg <= limits.max_spread_deg:
        raise diagnose_conventions(bf_all, ct_all, limits, outline)
    if not _acceptable(best, limits):
        keep, dev = _reject_consistency_outliers(bf_all, ct_all, best.T_flange_cam, outline, options)
        if keep.sum() < max(limits.min_views, (len(idx) + 1) // 2):
            raise diagnose_conventions(bf_all, ct_all, limits, outline)
        closed = all_closed_form(bf_all[keep], ct_all[keep], outline)
        best = _best(closed)
        if not _acceptable(best, limits):
            raise diagnose_conventions(bf_all, ct_all, limits, outline)
        for k in np.nonzero(~keep)[0]:
            rejected[idx[k]] = (f"consistency_outlier: its board pose in base is {dev[k]:.1f} mm off the others "
                                "(did the board move, or was the pose read while the arm moved?)")
    used = [i for k, i in enumerate(idx) if keep[k]]
    bf, ct = bf_all[keep], ct_all[keep]
    spread = check_rotation_spread(bf, limits)
    X = best.T_flange_cam
    Y = mean_pose(board_in_base(bf, ct, X))
    bf_full = np.asarray(T_base_flange, np.float64)

    if options.refine:
        ref: RefineResult = refine_hand_eye(bf_full, list(views), intrinsics, X, Y, used, options.refine_options)
        X, Y = ref.T_flange_cam, ref.T_base_target
        rejected.update(ref.rejected)
        used = ref.used
        per_view_px, residuals, rms_px = ref.per_view_rms_px, ref.residuals_px, ref.rms_px
        cov = ref.covariance[:6, :6]
        rot_std, trans_std = ref.rotation_std_deg, ref.translation_std_mm
        method = "refined"
        if rms_px > limits.max_rms_px:
            raise DegenerateData(
                "reprojection", f"the refined calibration reprojects the corners with {rms_px:.2f} px RMS (limit "
                f"{limits.max_rms_px:g} px): the intrinsics or the board definition do not match the images, or "
                "the flange poses are not those of the images")
    else:
        per_view_px, residuals = {}, {}
        for i in idx:
            per_view_px[i] = views[i].rms_px
            residuals[i] = views[i].residuals_px
        rms_px = float(np.sqrt(np.mean([per_view_px[i] ** 2 for i in used])))
        cov = np.full((6, 6), np.nan)
        rot_std = trans_std = float("nan")
        method = best.method

    cons_all = consistency_spread(board_in_base(as_pose_stack([bf_full[i] for i in idx], "T_base_flange"),
                                                ct_all, X), outline, reference=Y)
    per_view = [ViewResidual(i, float(per_view_px.get(i, np.nan)), float(cons_all.per_view_mm[k]),
                             float(cons_all.per_view_deg[k]), views[i].n_corners, i in used)
                for k, i in enumerate(idx)]
    used_mask = np.array([i in used for i in idx])
    cons = ConsistencySpread(cons_all.per_view_mm[used_mask], cons_all.per_view_deg[used_mask])
    return HandEyeResult(X, Y, method, sorted(used), dict(sorted(rejected.items())), per_view, rms_px, cons,
                         rot_std, trans_std, cov, closed, best.method, spread, residuals)
