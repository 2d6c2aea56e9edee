"""The hand-eye calibration routine on a cell's devices, simulated or real: find the board from
the current pose with the mount's design values, generate a checked pose set around it (or let
the operator freedrive), capture with averaged flange poses, and solve.

`calibrate_with_devices` is what `caliper-cell calibrate --config cell.toml` runs once the UR and
the RealSense are open; `cell.calibrate_sim` runs the same steps in MuJoCo.
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np

from calib.poses import PoseSet, generate_calibration_poses
from calib.routine import FlangeSampling, RoutineResult, run_calibration
from calib.target import BoardDetector, BoardSpec
from cell.calibration_arm import HARDWARE_SPEED, CheckedCalibrationArm
from cell.safety import planning_model
from motion.kinematics import ArmModel


def calibration_pose_set(arm: CheckedCalibrationArm, camera, board: BoardSpec, model: ArmModel,
                         T_flange_cam_design: np.ndarray, rng: np.random.Generator, n_poses: int = 20,
                         log: Callable[[str], None] = print) -> PoseSet:
    """A reachable, collision-checked pose set around the board as the camera sees it now.
    The board's pose in base comes from one capture through the design (CAD) mount
    T_flange_cam_design (4x4, m; a few mm / deg off is fine for aiming the views). Raises
    RuntimeError naming the fix when the board is not in view."""
    intr = camera.intrinsics
    view = BoardDetector(board).detect(camera.capture().rgb, intr)
    if view.T_cam_target is None:
        raise RuntimeError(f"the board is not visible from the current pose: {view.reason} ({view.detail}); move "
                           "the arm so the camera sees the whole board, or use --manual")
    T_base_target = arm.read_flange_pose() @ T_flange_cam_design @ view.T_cam_target
    poses = generate_calibration_poses(board, intr, T_base_target, T_flange_cam_design, ik=model.ik,
                                       is_collision_free=lambda q: not arm.checker.collisions(q),
                                       q_start=arm.read_q(), rng=rng, n_poses=n_poses)
    log(f"{len(poses.q)} calibration poses, rotation spread {np.round(poses.rotation_spread_deg, 1).tolist()} deg")
    return poses


def calibrate_with_devices(config, arm, camera, *, model: ArmModel | None = None, n_poses: int = 20, seed: int = 0,
                           manual: bool = False, capture_dir=None, robot_serial: str = "",
                           speed_fraction: float = HARDWARE_SPEED, settle_s: float = 0.5,
                           sleep: Callable[[float], None] = time.sleep, input_fn: Callable[[str], str] = input,
                           log: Callable[[str], None] = print) -> RoutineResult:
    """The routine on a connected `arm` (motion.arm.Arm) and a started `camera`: every move is
    planned and checked against the cell's geometry with the configured design camera mount
    (config.camera_mount_design); flange poses are averaged over reads one controller period
    apart. Saving the file is the caller's."""
    model = model or planning_model(config)
    board = BoardSpec.from_dict(config.board)
    checked = CheckedCalibrationArm.on_cell(arm, config, model, config.camera_mount_design, speed_fraction)
    poses = None if manual else calibration_pose_set(checked, camera, board, model, config.camera_mount_design,
                                                     np.random.default_rng(seed), n_poses, log=log)
    return run_calibration(checked, camera, board, poses, capture_dir=capture_dir, robot_model=config.robot_model,
                           robot_serial=robot_serial, settle_s=settle_s,
                           sampling=FlangeSampling(period_s=1.0 / config.control_frequency_hz), sleep=sleep,
                           input_fn=input_fn, log=log)
