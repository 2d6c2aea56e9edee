"""Checks that hand-eye data can determine T_flange_cam, and the consistency measure.

For eye-in-hand data the board is fixed, so `T_base_target = T_base_flange @ T_flange_cam @
T_cam_target` must be the same for every view. Its spread (mm at the board's outline
corners, deg) is the one number that exposes inverted conventions, unit mix-ups, a moved
board or a bad view. The rotation spread of the flange poses tells whether the rotation
excitation spans at least two axes (with one axis the hand-eye problem is undetermined).
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np
from scipy.spatial.transform import Rotation

from calib.errors import DegenerateData
from motion.transforms import inv_T, make_T

RIGID_TOL = 1e-4


def as_pose_stack(Ts, name: str) -> np.ndarray:
    """(N, 4, 4) float64 from a sequence of 4x4 transforms, refusing non-rigid or non-finite ones."""
    arr = np.asarray(Ts, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise DegenerateData("invalid_pose", f"{name} must be a sequence of 4x4 transforms, got shape {arr.shape}")
    for i, T in enumerate(arr):
        R = T[:3, :3]
        if not np.all(np.isfinite(T)):
            raise DegenerateData("invalid_pose", f"{name}[{i}] is not finite (NaN/inf); drop that view")
        if (np.abs(R.T @ R - np.eye(3)).max() > RIGID_TOL or abs(np.linalg.det(R) - 1.0) > RIGID_TOL
                or np.abs(T[3] - [0, 0, 0, 1]).max() > RIGID_TOL):
            raise DegenerateData(
                "invalid_pose",
                f"{name}[{i}] is not a rigid transform (det R = {np.linalg.det(R):.4f}); build poses with "
                "motion.transforms.make_T / T_from_pose_vector (UR [x,y,z,rx,ry,rz] is axis-angle, not RPY)")
    return arr


def rotation_spread_deg(T_base_flange: np.ndarray) -> np.ndarray:
    """(3,) principal RMS rotation (deg) of all pairwise relative flange rotations, descending.

    Each pair (i, j) gives the axis-angle vector of R_i^T R_j (in flange frame i); the square
    roots of the eigenvalues of their mean outer product measure rotation about three principal
    axes. Rotations about a single axis leave the second and third near zero."""
    R = np.asarray(T_base_flange)[:, :3, :3]
    pairs = list(combinations(range(len(R)), 2))
    if not pairs:
        return np.zeros(3)
    rv = Rotation.from_matrix(np.array([R[i].T @ R[j] for i, j in pairs])).as_rotvec()
    eig = np.linalg.eigvalsh(rv.T @ rv / len(pairs))[::-1]
    return np.rad2deg(np.sqrt(np.clip(eig, 0.0, None)))


def board_in_base(T_base_flange: np.ndarray, T_cam_target: np.ndarray, T_flange_cam: np.ndarray) -> np.ndarray:
    """(N, 4, 4) T_base_target seen by every view: T_base_flange[i] @ T_flange_cam @ T_cam_target[i]."""
    return np.einsum("nij,jk,nkl->nil", T_base_flange, T_flange_cam, T_cam_target)


def mean_pose(Ts: np.ndarray) -> np.ndarray:
    """Chordal mean of (N, 4, 4) rigid transforms (SVD-projected mean rotation, mean translation)."""
    U, _, Vt = np.linalg.svd(np.mean(Ts[:, :3, :3], axis=0))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return make_T(R, np.mean(Ts[:, :3, 3], axis=0))


@dataclass
class ConsistencySpread:
    """How much the per-view T_base_target disagree with a reference pose.

    per_view_mm (N,): RMS distance (mm) of the board's outline corners from the reference;
    per_view_deg (N,): rotation angle (deg) from the reference; rms_* / max_* over views."""

    per_view_mm: np.ndarray
    per_view_deg: np.ndarray

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(self.per_view_mm**2)))

    @property
    def max_mm(self) -> float:
        return float(np.max(self.per_view_mm))

    @property
    def rms_deg(self) -> float:
        return float(np.sqrt(np.mean(self.per_view_deg**2)))

    @property
    def max_deg(self) -> float:
        return float(np.max(self.per_view_deg))


def consistency_spread(T_base_targets: np.ndarray, outline_target: np.ndarray,
                       reference: np.ndarray | None = None) -> ConsistencySpread:
    """Spread of (N, 4, 4) T_base_target around `reference` (their chordal mean when None),
    measured at outline_target (K, 3) board points (m)."""
    ref = mean_pose(T_base_targets) if reference is None else reference
    p_ref = outline_target @ ref[:3, :3].T + ref[:3, 3]
    p = np.einsum("nij,kj->nki", T_base_targets[:, :3, :3], outline_target) + T_base_targets[:, None, :3, 3]
    per_mm = 1000.0 * np.sqrt(np.mean(np.sum((p - p_ref) ** 2, axis=2), axis=1))
    rel = np.einsum("ji,njk->nik", ref[:3, :3], T_base_targets[:, :3, :3])
    per_deg = np.rad2deg(np.linalg.norm(Rotation.from_matrix(rel).as_rotvec(), axis=1))
    return ConsistencySpread(per_mm, per_deg)


@dataclass(frozen=True)
class DataLimits:
    """When hand-eye data is refused.

    min_views: fewest usable views; min_rotation_spread_deg: smallest second principal
    rotation spread (deg); max_spread_mm / max_spread_deg: largest RMS consistency spread of the
    best closed-form solution; max_mount_offset_m: the largest plausible distance of the camera
    from the flange (a consistent result beyond it means swapped inputs); max_rms_px: the
    refined reprojection RMS above which the result is refused; max_flange_distance_m /
    max_board_distance_m: translations beyond these are taken as millimetres given for metres."""

    min_views: int = 3
    min_rotation_spread_deg: float = 5.0
    max_spread_mm: float = 10.0
    max_spread_deg: float = 2.0
    max_mount_offset_m: float = 0.3
    max_rms_px: float = 2.0
    max_flange_distance_m: float = 3.0
    max_board_distance_m: float = 5.0


def check_views_and_units(T_base_flange: np.ndarray, T_cam_target: np.ndarray, limits: DataLimits) -> None:
    """Refuse too few views and translations that can only be millimetres (DegenerateData)."""
    n = len(T_base_flange)
    if len(T_cam_target) != n:
        raise DegenerateData("invalid_pose", f"{n} flange poses but {len(T_cam_target)} board poses; pair them one to one")
    if n < limits.min_views:
        raise DegenerateData(
            "too_few_views",
            f"only {n} usable view(s); hand-eye calibration needs at least {limits.min_views} "
            "(15-25 recommended) with the board detected")
    flange_max = float(np.max(np.linalg.norm(T_base_flange[:, :3, 3], axis=1)))
    board_max = float(np.max(np.linalg.norm(T_cam_target[:, :3, 3], axis=1)))
    if flange_max > limits.max_flange_distance_m:
        raise DegenerateData(
            "millimetres",
            f"T_base_flange translations reach {flange_max:.1f} 'm' from the base, beyond any UR's reach; "
            "they look like millimetres: pass metres (divide by 1000)")
    if board_max > limits.max_board_distance_m:
        raise DegenerateData(
            "millimetres",
            f"T_cam_target translations reach {board_max:.1f} 'm'; they look like millimetres "
            "(board square size in mm?): pass metres (divide by 1000)")


def check_rotation_spread(T_base_flange: np.ndarray, limits: DataLimits) -> np.ndarray:
    """The (3,) rotation spread (deg); refuses single-axis or rotation-free pose sets."""
    spread = rotation_spread_deg(T_base_flange)
    if spread[1] < limits.min_rotation_spread_deg:
        raise DegenerateData(
            "rotation_spread",
            f"too little rotation spread: the flange rotations span mostly one axis "
            f"(principal spreads {spread[0]:.1f}, {spread[1]:.1f}, {spread[2]:.1f} deg; the second must be "
            f">= {limits.min_rotation_spread_deg:.0f} deg). Rotate the camera about two non-parallel axes "
            "between views (tilt +-25-35 deg in pitch and roll, and turn about the optical axis)")
    return spread


def _scaled(Ts: np.ndarray, factor: float) -> np.ndarray:
    out = Ts.copy()
    out[:, :3, 3] *= factor
    return out


def _inverted(Ts: np.ndarray) -> np.ndarray:
    return np.array([inv_T(T) for T in Ts])


COMMON_MISTAKES: dict[str, tuple[str, object]] = {
    "inverted_flange_poses": (
        "the flange poses look inverted (flange->base given; T_base_flange, gripper->base for "
        "cv2.calibrateHandEye, is expected): pass inv_T of each", lambda bf, ct: (_inverted(bf), ct)),
    "inverted_target_poses": (
        "the board poses look inverted (cam->target given; T_cam_target, target->cam, the pose "
        "solvePnP returns, is expected): pass inv_T of each", lambda bf, ct: (bf, _inverted(ct))),
    "inverted_both": (
        "both pose lists look inverted (flange->base and cam->target given): pass inv_T of each",
        lambda bf, ct: (_inverted(bf), _inverted(ct))),
    "flange_millimetres": (
        "the flange translations look like millimetres: pass metres (divide by 1000)",
        lambda bf, ct: (_scaled(bf, 1e-3), ct)),
    "target_millimetres": (
        "the board translations look like millimetres (board sizes in mm?): pass metres",
        lambda bf, ct: (bf, _scaled(ct, 1e-3))),
}
