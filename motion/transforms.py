"""Rigid transforms as 4x4 float64 homogeneous matrices named T_a_b (p_a = T_a_b @ p_b).

UR `[x, y, z, rx, ry, rz]` axis-angle pose vectors are converted here and used only at the
ur-rtde edge.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_T(R: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
    """4x4 transform from a 3x3 rotation R and a translation p (m)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = np.asarray(p, dtype=float).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform: T_b_a from T_a_b."""
    R, p = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ p)


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam of an optical camera (+z forward, +y down) at eye (3,) looking at target (3,),
    its image-up (-y) leaning towards `up`."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    y = -np.asarray(up, float)
    y = y - z * (y @ z)
    if np.linalg.norm(y) < 1e-9:
        raise ValueError("`up` is parallel to the viewing direction; pass another up vector")
    y /= np.linalg.norm(y)
    return make_T(np.column_stack([np.cross(y, z), y, z]), eye)


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Apply T_a_b to an (N, 3) array of points in frame b; returns points in frame a."""
    pts = np.asarray(points_b, dtype=float).reshape(-1, 3)
    return pts @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def pose_vector_from_T(T: np.ndarray) -> np.ndarray:
    """UR pose vector [x, y, z, rx, ry, rz] (m, axis-angle rad) from a 4x4 transform."""
    return np.concatenate([T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_rotvec()])


def T_from_pose_vector(pose: np.ndarray) -> np.ndarray:
    """4x4 transform from a UR pose vector [x, y, z, rx, ry, rz] (m, axis-angle rad)."""
    pose = np.asarray(pose, dtype=float).reshape(6)
    return make_T(Rotation.from_rotvec(pose[3:]).as_matrix(), pose[:3])


def rotation_angle_between(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle (rad) between two rotation matrices."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))
