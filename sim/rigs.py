"""Capture rigs beside the arm: the onboarding turntable and the calibration board on the table.

Turntable: a static D455 on a tripod looks at a rotating platform (no arm in that world), as
the paper's TV1 captures do. The platform turns kinematically (exact angles, no slip); the part
rides on it in each of its stable poses in turn (sim.parts.stable_poses: a gear hub up, then hub
down; a flange nut flange down, then up), as an operator turns it over halfway through.
Board: a flat textured target lying face up on the table (for hand-eye calibration).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import mujoco
import numpy as np

from motion.transforms import make_T, rot_z
from perception.frames import RGBDFrame
from sim import d455
from sim.d455 import DepthNoiseModel
from sim.mjcf import num
from sim.sim_camera import SimCamera
from sim.world import BoardPlacement, PartPlacement, SimWorld, WorldSpec, build_world, camera_xml, look_at
from sim.workcell import Lighting, workcell_lighting

TURNTABLE_CAMERA = "turntable_cam"
PLATFORM_CENTRE = np.array([0.0, -0.45, 0.0])     # world, m (platform base on the table)
PLATFORM_RADIUS_M = 0.11
PLATFORM_HEIGHT_M = 0.03


def board_on_table(image: np.ndarray, width_m: float, height_m: float,
                   centre_xy: tuple[float, float] = (0.0, -0.45), yaw_rad: float = 0.0,
                   thickness_m: float = 0.004) -> BoardPlacement:
    """A board lying face up on the table, its centre at `centre_xy` (world, m), turned by yaw.

    The target frame (OpenCV board convention: x along image columns, y along rows, z into the
    board) then has z pointing down into the table.
    """
    if width_m <= 0 or height_m <= 0:
        raise ValueError(f"board size must be positive, got {width_m} x {height_m} m")
    R = rot_z(yaw_rad) @ np.diag([1.0, -1.0, -1.0])
    centre = np.array([centre_xy[0], centre_xy[1], thickness_m])
    origin = centre - R @ np.array([width_m / 2, height_m / 2, 0.0])
    return BoardPlacement(image=image, width_m=width_m, height_m=height_m, T_world_target=make_T(R, origin),
                          thickness_m=thickness_m)


def pose_frame_ranges(n_poses: int, n_frames: int) -> list[tuple[int, int]]:
    """[first, last + 1) frame of each stable pose when n_frames are split evenly over n_poses in
    order: frame k shows pose k * n_poses // n_frames."""
    starts = [-(-p * n_frames // n_poses) for p in range(n_poses + 1)]    # ceil(p n / P)
    return list(zip(starts[:-1], starts[1:]))


@dataclass
class Turntable:
    """A turntable world holding one part, with its static camera. `T_platform_parts[p]` is the
    part resting on the platform (frame on the platform top, z up) at angle 0 in stable pose p;
    `T_platform_part0` is pose 0's."""

    world: SimWorld
    camera: SimCamera
    T_platform_part0: np.ndarray     # the part on the platform at angle 0 (most stable pose)
    T_platform_parts: tuple[np.ndarray, ...] = ()
    pose_labels: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.T_platform_parts:
            self.T_platform_parts = (self.T_platform_part0,)

    def set_angle(self, angle_rad: float, pose: int = 0) -> None:
        """Turn the platform (and the part on it, lying in stable pose `pose`) to `angle_rad`
        about the vertical axis."""
        if not 0 <= pose < len(self.T_platform_parts):
            raise ValueError(f"pose must be in [0, {len(self.T_platform_parts)}), got {pose}")
        w = self.world
        w.data.qpos[w.model.jnt_qposadr[w.model.joint("turntable").id]] = angle_rad
        T_world_platform = make_T(rot_z(angle_rad), PLATFORM_CENTRE + np.array([0, 0, PLATFORM_HEIGHT_M]))
        w.set_part_pose(0, T_world_platform @ self.T_platform_parts[pose])
        mujoco.mj_forward(w.model, w.data)

    def pose_of_frame(self, k: int, n_frames: int) -> int:
        """The stable pose frame k of n shows: the frames are split evenly over the poses, in order."""
        return k * len(self.T_platform_parts) // n_frames

    def frames(self, n_frames: int = 300, revolutions: float = 2.0, fps: float = 5.0) -> Iterator[RGBDFrame]:
        """`n_frames` captures over `revolutions` turns (TV1: 300 frames, two revolutions), split
        evenly over the part's stable poses (a gear: one revolution hub up, one hub down). The
        platform angle runs on through the split. meta: turntable_angle_rad, stable_pose (index),
        stable_pose_label, T_world_part."""
        if n_frames <= 0:
            raise ValueError("n_frames must be positive")
        for k in range(n_frames):
            angle = 2 * np.pi * revolutions * k / n_frames
            pose = self.pose_of_frame(k, n_frames)
            self.set_angle(angle, pose)
            self.world.data.time = k / fps
            frame = self.camera.capture()
            frame.meta["turntable_angle_rad"] = angle
            frame.meta["stable_pose"] = pose
            if self.pose_labels:
                frame.meta["stable_pose_label"] = self.pose_labels[pose]
            frame.meta["T_world_part"] = self.world.part_pose(0)
            yield frame


def build_turntable(cls: str, rng: np.random.Generator, resolution: tuple[int, int] = (1280, 720),
                    distance_m: float = 0.62, elevation_deg: float = 35.0,
                    noise: DepthNoiseModel | None = DepthNoiseModel(),
                    lighting: Lighting | None = None) -> Turntable:
    """The onboarding rig for one part of class `cls`: camera `distance_m` from the platform
    centre at `elevation_deg` above the table, looking at the part, which lies on the platform in
    each of its stable poses in turn (sim.parts.stable_poses)."""
    from sim.parts import get_part, rest_height, stable_poses

    intr = d455.d455_intrinsics(*resolution)
    top = PLATFORM_CENTRE + np.array([0, 0, PLATFORM_HEIGHT_M])
    el = np.deg2rad(elevation_deg)
    eye = top + distance_m * np.array([0.0, np.cos(el), np.sin(el)])
    cam = camera_xml(TURNTABLE_CAMERA, look_at(eye, top + np.array([0, 0, 0.01])), intr, body_name="tripod_head")
    platform = (f'<body name="turntable_platform" pos="{num(PLATFORM_CENTRE[0])} {num(PLATFORM_CENTRE[1])} 0">'
                f'<joint name="turntable" type="hinge" axis="0 0 1"/>'
                f'<geom name="platform" type="cylinder" size="{num(PLATFORM_RADIUS_M)} {num(PLATFORM_HEIGHT_M / 2)}" '
                f'pos="0 0 {num(PLATFORM_HEIGHT_M / 2)}" rgba="0.25 0.26 0.28 1" contype="0" conaffinity="0"/>'
                f'<geom name="platform_mark" type="box" size="0.008 0.03 0.0005" '
                f'pos="0 {num(PLATFORM_RADIUS_M - 0.035)} {num(PLATFORM_HEIGHT_M + 0.0005)}" rgba="0.9 0.9 0.9 1" '
                f'contype="0" conaffinity="0"/></body>')
    T_platform_part0 = make_T(p=(0.0, 0.0, rest_height(get_part(cls))))
    poses = stable_poses(get_part(cls))
    T_platform_parts = (T_platform_part0,) + tuple(p.T_table_part() for p in poses[1:])
    spec = WorldSpec(with_arm=False, resolution=resolution,
                     parts=(PartPlacement(cls, make_T(p=top) @ T_platform_part0),),
                     lighting=lighting or workcell_lighting(), extra_bodies=platform, extra_cameras=cam,
                     extra_camera_intrinsics={TURNTABLE_CAMERA: intr})
    world = build_world(spec)
    camera = SimCamera(world, rng, camera=TURNTABLE_CAMERA, noise=noise)
    camera.start()
    table = Turntable(world=world, camera=camera, T_platform_part0=T_platform_part0,
                      T_platform_parts=T_platform_parts, pose_labels=tuple(p.label for p in poses))
    table.set_angle(0.0)
    return table
