"""Small helpers for writing MJCF (MuJoCo XML) text: number formatting and orientations."""
from __future__ import annotations

import mujoco
import numpy as np


def num(value: float) -> str:
    """One number for an MJCF attribute (full float precision)."""
    return repr(float(value))


def vec(values) -> str:
    """Space-separated numbers for an MJCF attribute (full float precision)."""
    return " ".join(repr(float(v)) for v in np.asarray(values, dtype=float).reshape(-1))


def quat_from_R(R: np.ndarray) -> np.ndarray:
    """MuJoCo quaternion (w, x, y, z) of a 3x3 rotation matrix."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=float).reshape(9))
    return q


def pose_attrs(T: np.ndarray) -> str:
    """`pos="..." quat="..."` attributes placing a child frame at T_parent_child."""
    return f'pos="{vec(T[:3, 3])}" quat="{vec(quat_from_R(T[:3, :3]))}"'
