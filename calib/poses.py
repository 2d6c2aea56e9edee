"""Automatic calibration pose sets around a board.

Camera viewpoints are sampled on a spherical cap in front of the board, each looking at
(near) the board centre, tilted 15-40 deg off the board normal at azimuths spread by the
golden angle and turned about the optical axis, so the relative rotations span three axes.
A viewpoint is kept only when the whole board projects inside the image with a margin. Each
is converted to a flange pose with the nominal (CAD) mount, T_base_flange = T_base_cam @
inv(T_flange_cam), and kept only when the injected IK reaches it and the injected collision
check passes. The most rotation-diverse subset is chosen (farthest-point sampling on the
rotation angle) and ordered to shorten joint travel (nearest neighbour, then 2-opt).

Kinematics come in as callables so this module works with `motion.ArmModel`, a test model
or a real controller's IK:
    ik(T_base_flange (4x4, m), q_near (6,) rad) -> q (6,) rad, raising on unreachable poses
    is_collision_free(q (6,) rad) -> bool
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from calib.consistency import rotation_spread_deg
from calib.errors import PoseGenerationError
from calib.target import BoardSpec
from motion.transforms import inv_T, make_T, rotation_angle_between
from perception.frames import Intrinsics

GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))


class IKFunction(Protocol):
    def __call__(self, T_base_flange: np.ndarray, q_near: np.ndarray) -> np.ndarray: ...


CollisionCheck = Callable[[np.ndarray], bool]


def default_unreachable_errors() -> tuple[type[BaseException], ...]:
    """The exceptions an IK raises for an unreachable pose: motion.Unreachable when motion has it."""
    import motion

    unreachable = getattr(motion, "Unreachable", None)
    return (unreachable,) if isinstance(unreachable, type) else (ValueError, RuntimeError)


@dataclass(frozen=True)
class ViewpointOptions:
    """tilt_min/max_deg: angle between the viewing direction and the board normal; roll_spread_deg:
    rotation about the optical axis, uniform in +-. Distance and aim point vary (+-40 %,
    +-70 mm) on purpose: with every view at one distance looking at one point, turning the camera
    about that point is nearly invisible in the images and the refinement's rotation suffers
    (measured, 20 synthetic views: median rotation error 0.046 -> 0.029 deg at +-25 %, +-40 mm;
    widening to +-40 %, +-70 mm took the simulated cell's refined error over seeds 0-7 from a
    median 0.0022 to 0.0015 deg and 0.0089 to 0.0062 mm; views too close to hold the whole board
    are dropped by the in-view test and resampled). board_fill: fraction
    of the image the board spans head-on at the nominal distance; distance_jitter: relative spread of distance;
    distance_range_m: allowed camera-board distances; aim_jitter_m: aim point offset on the
    board; margin_px: the board must stay this far inside the image."""

    tilt_min_deg: float = 15.0
    tilt_max_deg: float = 40.0
    roll_spread_deg: float = 70.0
    board_fill: float = 0.5
    distance_jitter: float = 0.4
    distance_range_m: tuple[float, float] = (0.2, 1.2)
    aim_jitter_m: float = 0.07
    margin_px: float = 25.0


def nominal_distance(spec: BoardSpec, intrinsics: Intrinsics, board_fill: float,
                     distance_range_m: tuple[float, float] = (0.2, 1.2)) -> float:
    """Distance (m) at which the board, seen head-on, spans board_fill of the image in its tighter axis."""
    w, h = spec.size_m
    d = max(intrinsics.fx * w / (board_fill * intrinsics.width), intrinsics.fy * h / (board_fill * intrinsics.height))
    return float(np.clip(d, *distance_range_m))


def board_in_view(spec: BoardSpec, intrinsics: Intrinsics, T_cam_target: np.ndarray, margin_px: float) -> bool:
    """True when the whole board (outline and corners) is in front of the camera and projects
    at least margin_px inside the image (pinhole, distortion ignored)."""
    pts = np.vstack([spec.outline_target(), spec.corners_target()])
    p = pts @ T_cam_target[:3, :3].T + T_cam_target[:3, 3]
    if np.any(p[:, 2] <= 0.05):
        return False
    u = intrinsics.fx * p[:, 0] / p[:, 2] + intrinsics.cx
    v = intrinsics.fy * p[:, 1] / p[:, 2] + intrinsics.cy
    return bool(np.all((u >= margin_px) & (u <= intrinsics.width - 1 - margin_px)
                       & (v >= margin_px) & (v <= intrinsics.height - 1 - margin_px)))


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def sample_viewpoints(spec: BoardSpec, intrinsics: Intrinsics, T_base_target: np.ndarray, n: int,
                      rng: np.random.Generator, options: ViewpointOptions = ViewpointOptions(),
                      max_attempts: int | None = None) -> np.ndarray:
    """(k <= n, 4, 4) camera poses T_base_cam looking at the board with the whole board in view."""
    d0 = nominal_distance(spec, intrinsics, options.board_fill, options.distance_range_m)
    R_bt, centre = T_base_target[:3, :3], T_base_target[:3, :3] @ spec.centre_target + T_base_target[:3, 3]
    c_lo, c_hi = np.cos(np.deg2rad(options.tilt_max_deg)), np.cos(np.deg2rad(options.tilt_min_deg))
    poses = []
    attempts = max_attempts if max_attempts is not None else 30 * n
    for k in range(attempts):
        if len(poses) == n:
            break
        theta = np.arccos(rng.uniform(c_lo, c_hi))     # uniform in area on the cap
        phi = k * GOLDEN_ANGLE + rng.uniform(-0.2, 0.2)
        view_dir = R_bt @ np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
        d = float(np.clip(d0 * (1.0 + rng.uniform(-options.distance_jitter, options.distance_jitter)),
                          *options.distance_range_m))
        aim = centre + R_bt @ np.array([*rng.uniform(-options.aim_jitter_m, options.aim_jitter_m, 2), 0.0])
        eye = aim - d * view_dir
        z = (aim - eye) / np.linalg.norm(aim - eye)
        x = R_bt[:, 0] - z * (R_bt[:, 0] @ z)
        x = _axis_angle(z, np.deg2rad(rng.uniform(-options.roll_spread_deg, options.roll_spread_deg))) @ (x / np.linalg.norm(x))
        T_base_cam = make_T(np.column_stack([x, np.cross(z, x), z]), eye)
        if board_in_view(spec, intrinsics, inv_T(T_base_cam) @ T_base_target, options.margin_px):
            poses.append(T_base_cam)
    return np.array(poses).reshape(-1, 4, 4)


def joint_distance(q_a: np.ndarray, q_b: np.ndarray) -> float:
    """Largest joint change (rad): the duration of a synchronised joint move scales with it."""
    return float(np.max(np.abs(np.asarray(q_a) - np.asarray(q_b))))


def path_length(qs: np.ndarray, q_start: np.ndarray) -> float:
    """Total joint travel (rad, sum of largest joint changes) from q_start through qs in order."""
    seq = np.vstack([q_start, qs])
    return float(sum(joint_distance(seq[i], seq[i + 1]) for i in range(len(seq) - 1)))


def order_by_travel(qs: np.ndarray, q_start: np.ndarray) -> list[int]:
    """Visiting order of qs (n, 6) from q_start: greedy nearest neighbour, then 2-opt on the open path."""
    qs = np.asarray(qs, float)
    n = len(qs)
    if n <= 1:
        return list(range(n))
    pts = np.vstack([q_start, qs])              # node 0 is the fixed start
    D = np.max(np.abs(pts[:, None] - pts[None]), axis=2)
    route, left = [0], set(range(1, n + 1))
    while left:
        nxt = min(left, key=lambda j: D[route[-1], j])
        route.append(nxt)
        left.remove(nxt)
    improved = True
    while improved:
        improved = False
        for i in range(1, n):
            for j in range(i + 1, n + 1):
                a, b = route[i - 1], route[i]
                c = route[j]
                d_after = D[a, c] + (D[b, route[j + 1]] if j + 1 <= n else 0.0)
                d_before = D[a, b] + (D[c, route[j + 1]] if j + 1 <= n else 0.0)
                if d_after < d_before - 1e-12:
                    route[i:j + 1] = route[i:j + 1][::-1]
                    improved = True
    return [r - 1 for r in route[1:]]


def _farthest_rotations(Rs: np.ndarray, k: int) -> list[int]:
    """Indices of k rotations (n, 3, 3) chosen greedily to maximise the smallest pairwise angle."""
    chosen = [0]
    d = np.array([rotation_angle_between(Rs[0], R) for R in Rs])
    while len(chosen) < min(k, len(Rs)):
        nxt = int(np.argmax(d))
        chosen.append(nxt)
        d = np.minimum(d, [rotation_angle_between(Rs[nxt], R) for R in Rs])
    return chosen


@dataclass
class PoseSet:
    """An ordered calibration pose set: q (n, 6) rad, T_base_flange / T_base_cam (n, 4, 4) m, the
    rotation spread (3,) deg, joint travel (rad) and how many candidates failed each check."""

    q: np.ndarray
    T_base_flange: np.ndarray
    T_base_cam: np.ndarray
    rotation_spread_deg: np.ndarray
    travel_rad: float
    n_candidates: int
    n_unreachable: int
    n_in_collision: int


def generate_calibration_poses(spec: BoardSpec, intrinsics: Intrinsics, T_base_target: np.ndarray,
                               T_flange_cam: np.ndarray, *, ik: IKFunction, is_collision_free: CollisionCheck,
                               q_start: np.ndarray, rng: np.random.Generator, n_poses: int = 20,
                               min_poses: int = 15, n_candidates: int | None = None,
                               options: ViewpointOptions = ViewpointOptions(),
                               unreachable: tuple[type[BaseException], ...] | None = None,
                               min_rotation_spread_deg: float = 10.0) -> PoseSet:
    """A PoseSet of n_poses (>= min_poses) reachable, collision-free poses that see the board.

    T_base_target: the board's (nominal) pose in base; T_flange_cam: the nominal camera mount;
    q_start: the joint vector the set starts from (also IK's seed). Raises PoseGenerationError
    naming what failed when too few poses survive or their rotation spread is too small."""
    if not 3 <= min_poses <= n_poses:
        raise ValueError(f"need 3 <= min_poses <= n_poses, got min_poses={min_poses}, n_poses={n_poses}")
    errors = default_unreachable_errors() if unreachable is None else tuple(unreachable)
    q_start = np.asarray(q_start, float).reshape(-1)
    n_cand = n_candidates if n_candidates is not None else 4 * n_poses
    cams = sample_viewpoints(spec, intrinsics, T_base_target, n_cand, rng, options)
    qs, flanges, cam_ok = [], [], []
    n_unreach = n_coll = 0
    for T_base_cam in cams:
        T_base_flange = T_base_cam @ inv_T(T_flange_cam)
        try:
            q = np.asarray(ik(T_base_flange, q_start), float).reshape(-1)
        except errors:
            n_unreach += 1
            continue
        if not is_collision_free(q):
            n_coll += 1
            continue
        qs.append(q)
        flanges.append(T_base_flange)
        cam_ok.append(T_base_cam)
    if len(qs) < min_poses:
        raise PoseGenerationError(
            f"only {len(qs)} of {len(cams)} candidate views are usable ({n_unreach} unreachable, {n_coll} in "
            f"collision; {n_cand - len(cams)} more never had the board fully in view), need {min_poses}. "
            "Move the board closer to the robot's workspace centre, lower the tilt range, or use a smaller board")
    cam_ok_arr = np.array(cam_ok)
    pick = _farthest_rotations(cam_ok_arr[:, :3, :3], n_poses)
    qs_arr, flange_arr = np.array(qs)[pick], np.array(flanges)[pick]
    order = order_by_travel(qs_arr, q_start)
    qs_arr, flange_arr, cam_arr = qs_arr[order], flange_arr[order], cam_ok_arr[pick][order]
    spread = rotation_spread_deg(flange_arr)
    if spread[1] < min_rotation_spread_deg:
        raise PoseGenerationError(
            f"the reachable poses rotate mostly about one axis (principal spreads "
            f"{', '.join(f'{s:.1f}' for s in spread)} deg; the second must be >= {min_rotation_spread_deg:g}); "
            "widen tilt_max_deg / roll_spread_deg or place the board where the wrist can turn more")
    return PoseSet(qs_arr, flange_arr, cam_arr, spread, path_length(qs_arr, q_start), len(cams), n_unreach, n_coll)
