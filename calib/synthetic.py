"""Synthetic board views with known ground truth, for tests and benchmarks.

Two levels: `synthesize_view` projects the board corners through the intrinsics with pixel
noise (no image; the pose comes from the same PnP as real detections), and
`render_board_image` warps a rendered board into a camera image (supersampled, blurred,
noisy) for the detector. `synthesize_dataset` builds a whole hand-eye data set from camera
poses, a true T_flange_cam and T_base_target, with robot pose noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from calib.target import BoardSpec, BoardView, board_pose
from motion.transforms import inv_T, make_T, rot_x, rot_y, rot_z
from perception.frames import Intrinsics


def project_points(points_cam: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(N, 2) pixels of (N, 3) points in `cam` (m) through the intrinsics (with distortion)."""
    pts = np.asarray(points_cam, np.float64).reshape(-1, 1, 3)
    px, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), intrinsics.K, np.asarray(intrinsics.dist, np.float64))
    return px.reshape(-1, 2)


def synthesize_view(spec: BoardSpec, intrinsics: Intrinsics, T_cam_target: np.ndarray,
                    rng: np.random.Generator, noise_px: float = 0.25, margin_px: float = 2.0) -> BoardView:
    """A BoardView as detection would give it: the corners inside the image (margin_px) with
    Gaussian noise of noise_px (px, per axis), the pose from IPPE + LM on the noisy corners."""
    pts_t = spec.corners_target()
    pts_c = pts_t @ T_cam_target[:3, :3].T + T_cam_target[:3, 3]
    px = project_points(pts_c, intrinsics)
    inside = ((pts_c[:, 2] > 0) & (px[:, 0] >= margin_px) & (px[:, 1] >= margin_px)
              & (px[:, 0] <= intrinsics.width - 1 - margin_px) & (px[:, 1] <= intrinsics.height - 1 - margin_px))
    ids = np.nonzero(inside)[0]
    corners = px[ids] + rng.normal(0.0, noise_px, size=(len(ids), 2))
    if len(ids) < 4:
        return BoardView(ids, corners, pts_t[ids], None, float("nan"), float("nan"), False,
                         "too_few_corners", f"{len(ids)} corners in view")
    T, residuals = board_pose(pts_t[ids], corners, intrinsics)
    rms = float(np.sqrt(np.mean(np.sum(residuals**2, axis=1))))
    return BoardView(ids, corners, pts_t[ids], T, rms, float("nan"), True, residuals_px=residuals)


def perturb_pose(T: np.ndarray, rng: np.random.Generator, rot_deg: float, trans_m: float) -> np.ndarray:
    """T composed with a random rotation (per-axis sigma rot_deg) and translation (sigma trans_m)."""
    dR = Rotation.from_rotvec(rng.normal(0.0, np.deg2rad(rot_deg), 3)).as_matrix()
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ dR
    out[:3, 3] = T[:3, 3] + rng.normal(0.0, trans_m, 3)
    return out


@dataclass
class SyntheticDataset:
    """Hand-eye data with ground truth. T_base_flange: (N, 4, 4) as the robot reports them
    (with noise); views: one BoardView per pose; true_*: the transforms that generated them."""

    T_base_flange: np.ndarray
    views: list[BoardView]
    true_T_flange_cam: np.ndarray
    true_T_base_target: np.ndarray
    true_T_base_flange: np.ndarray


def synthesize_dataset(spec: BoardSpec, intrinsics: Intrinsics, T_base_cams: np.ndarray,
                       T_flange_cam: np.ndarray, T_base_target: np.ndarray, rng: np.random.Generator, *,
                       noise_px: float = 0.25, robot_rot_deg: float = 0.01, robot_trans_m: float = 5e-5) -> SyntheticDataset:
    """Views of a fixed board from camera poses T_base_cams (N, 4, 4); the flange poses follow
    from T_flange_cam and get robot noise (robot_rot_deg per axis, robot_trans_m)."""
    true_bf = np.array([T_bc @ inv_T(T_flange_cam) for T_bc in T_base_cams])
    views = [synthesize_view(spec, intrinsics, inv_T(T_bc) @ T_base_target, rng, noise_px) for T_bc in T_base_cams]
    measured = np.array([perturb_pose(T, rng, robot_rot_deg, robot_trans_m) for T in true_bf])
    return SyntheticDataset(measured, views, T_flange_cam.copy(), T_base_target.copy(), true_bf)


def render_board_image(spec: BoardSpec, intrinsics: Intrinsics, T_cam_target: np.ndarray,
                       rng: np.random.Generator, *, px_per_square: int = 120, supersample: int = 3,
                       blur_sigma_px: float = 0.7, noise_sigma: float = 2.0, background: int = 110) -> np.ndarray:
    """uint8 RGB (H, W, 3) camera image of the board at T_cam_target (pinhole, no distortion).

    The board (generateImage, one square of white border) is mapped into the image by the plane
    homography K [r1 r2 t], rendered supersample x larger and area-averaged down, then blurred
    (Gaussian, blur_sigma_px) and given Gaussian grey noise (noise_sigma grey levels)."""
    board = spec.cv_board()
    margin = px_per_square
    size = (spec.squares_x * px_per_square + 2 * margin, spec.squares_y * px_per_square + 2 * margin)
    board_img = board.generateImage(size, marginSize=margin, borderBits=1)
    m_per_px = spec.square_m / px_per_square
    # source pixel (i, j) centre -> board metres
    S = np.array([[m_per_px, 0.0, 0.5 * m_per_px - margin * m_per_px],
                  [0.0, m_per_px, 0.5 * m_per_px - margin * m_per_px],
                  [0.0, 0.0, 1.0]])
    s = int(supersample)
    K = intrinsics.K.copy()
    K[0, 0] *= s
    K[1, 1] *= s
    K[0, 2] = s * K[0, 2] + (s - 1) / 2.0
    K[1, 2] = s * K[1, 2] + (s - 1) / 2.0
    Rt = np.column_stack([T_cam_target[:3, 0], T_cam_target[:3, 1], T_cam_target[:3, 3]])
    H = K @ Rt @ S
    W_big, H_big = intrinsics.width * s, intrinsics.height * s
    canvas = np.full((H_big, W_big), float(background), np.float32)
    warped = cv2.warpPerspective(board_img.astype(np.float32), H, (W_big, H_big), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    mask = cv2.warpPerspective(np.ones_like(board_img, np.float32), H, (W_big, H_big), flags=cv2.INTER_LINEAR)
    canvas = canvas * (1.0 - mask) + np.where(warped < 0, 0.0, warped) * mask
    small = cv2.resize(canvas, (intrinsics.width, intrinsics.height), interpolation=cv2.INTER_AREA)
    if blur_sigma_px > 0:
        small = cv2.GaussianBlur(small, (0, 0), blur_sigma_px)
    small = small + rng.normal(0.0, noise_sigma, small.shape)
    gray = np.clip(np.round(small), 0, 255).astype(np.uint8)
    return np.repeat(gray[:, :, None], 3, axis=2)


def motion_blur(image: np.ndarray, length_px: int, angle_deg: float = 0.0) -> np.ndarray:
    """The image smeared by a linear motion of length_px pixels at angle_deg (uint8 in, uint8 out)."""
    k = np.zeros((length_px, length_px), np.float32)
    k[length_px // 2, :] = 1.0
    rot = cv2.getRotationMatrix2D(((length_px - 1) / 2.0, (length_px - 1) / 2.0), angle_deg, 1.0)
    k = cv2.warpAffine(k, rot, (length_px, length_px))
    k /= k.sum()
    return cv2.filter2D(image, -1, k)


@dataclass(frozen=True)
class ReferenceScene:
    """A typical eye-in-hand cell for tests and benchmarks (no simulator needed): a D455-like
    colour camera (1280 x 720, fx = fy = 640 px), a mount 82 mm off the tool axis rolled 90 deg
    and tilted 12 deg, and the default board lying face up on the table in front of a UR5e."""

    board: BoardSpec
    intrinsics: Intrinsics
    T_flange_cam: np.ndarray
    T_base_target: np.ndarray


def reference_scene(board: BoardSpec | None = None) -> ReferenceScene:
    board = board or BoardSpec()
    intrinsics = Intrinsics(640.0, 640.0, 642.9, 356.9, 1280, 720)
    T_flange_cam = make_T(rot_z(np.deg2rad(90.0)) @ rot_x(np.deg2rad(12.0)) @ rot_y(np.deg2rad(1.3)),
                          [0.0115, -0.082, 0.037])
    # face up: target z (into the board) points down; the board's centre at (-0.45, -0.15, 0.005) m
    R = rot_x(np.pi) @ rot_z(0.3)
    T_base_target = make_T(R, np.array([-0.45, -0.15, 0.005]) - R @ board.centre_target)
    return ReferenceScene(board, intrinsics, T_flange_cam, T_base_target)
