"""Hand-eye back-projection: a part's mask -> a point in the base frame -> the hover pose.

p_base = T_base_flange(q at capture, from the robot's own kinematics) @ T_flange_cam @ p_cam,
with p_cam the robust centroid of the masked depth (perception.mask_centroid). The hover pose
puts the TCP `hover_height_m` above that point with the tool z axis pointing straight down.
The planner solves IK with the nominal arm model; `compensate_goal` corrects a goal for the
robot's own (factory-calibrated) kinematics, which put the TCP ~0.5 mm off the nominal answer.
"""
from __future__ import annotations

import numpy as np

from motion.arm import Arm
from motion.kinematics import ArmModel
from motion.transforms import inv_T, make_T, transform_points
from perception.frames import RGBDFrame
from perception.geometry import mask_centroid


def part_point_in_base(frame: RGBDFrame, mask: np.ndarray, T_base_flange: np.ndarray,
                       T_flange_cam: np.ndarray) -> np.ndarray:
    """(3,) base-frame point (m) of the visible surface centroid under `mask`."""
    p_cam = mask_centroid(frame.depth, mask, frame.intrinsics)
    return transform_points(T_base_flange @ T_flange_cam, p_cam)[0]


def major_axis_yaw_in_base(axes_cam: np.ndarray | None, T_base_cam: np.ndarray) -> float | None:
    """Yaw (rad, about base z) of the part's major axis, or None when it is not known."""
    if axes_cam is None:
        return None
    a = T_base_cam[:3, :3] @ np.asarray(axes_cam[0], dtype=float)
    if np.hypot(a[0], a[1]) < 1e-6:
        return None
    return float(np.arctan2(a[1], a[0]))


def tool_yaw(T_base_tcp: np.ndarray) -> float:
    """Yaw (rad, about base z) of the tool's x axis projected onto the table plane."""
    return float(np.arctan2(T_base_tcp[1, 0], T_base_tcp[0, 0]))


def fold_yaw(yaw_rad: float, ref_yaw_rad: float) -> float:
    """The tool yaw (rad) within +-90 deg of `ref_yaw_rad` that lines the tool up with an axis of
    yaw `yaw_rad` (an axis has no sign: yaw and yaw + pi are the same axis)."""
    return float(ref_yaw_rad + (np.mod(yaw_rad - ref_yaw_rad + np.pi / 2, np.pi) - np.pi / 2))


def hover_pose(p_base: np.ndarray, hover_height_m: float, reference_tcp: np.ndarray,
               yaw_rad: float | None = None) -> np.ndarray:
    """T_base_tcp hovering `hover_height_m` above p_base, tool z pointing down (-z of base).

    The tool's x axis follows `yaw_rad` when given (the part's major axis, folded into +-90 deg
    of the reference so the wrist turns the short way), otherwise the reference pose's x axis
    projected onto the table plane.
    """
    if not np.all(np.isfinite(p_base)):
        raise ValueError(f"part point {p_base} is not finite")
    ref_yaw = tool_yaw(reference_tcp)
    yaw = ref_yaw if yaw_rad is None else fold_yaw(yaw_rad, ref_yaw)
    x = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    return make_T(np.column_stack([x, y, z]), np.asarray(p_base, dtype=float) + np.array([0.0, 0.0, hover_height_m]))


def compensate_goal(T_base_tcp_goal: np.ndarray, model: ArmModel, arm: Arm, q_near: np.ndarray) -> np.ndarray:
    """The T_base_tcp to plan for (nominal model) so that the robot really reaches the goal.

    The nominal IK solution q is sent through the controller's calibrated forward kinematics
    (`arm.forward_kinematics`); the goal is moved by the residual E = T_goal @ inv(T_reached),
    one fixed-point step (the calibration delta varies slowly with q, so the remaining error is
    microns). Raises motion.Unreachable when the nominal IK has no solution.
    """
    q = model.ik_tcp(T_base_tcp_goal, q_near)
    T_reached = arm.forward_kinematics(q)
    return T_base_tcp_goal @ inv_T(T_reached) @ T_base_tcp_goal
