"""Camera placement for the tiers: aiming the wrist camera by IK, and the clean "reconstruction"
views (studio light, plain background, no depth noise) standing in for 3D Gaussian Splatting.

Frames: `world` (sim), `cam` OpenCV optical; metres, radians inside.
"""
from __future__ import annotations

from typing import Iterator

import mujoco
import numpy as np

from motion.transforms import inv_T, make_T
from perception.frames import Intrinsics
from sim.d455 import TRUE_T_FLANGE_CAM
from sim.layout import HOME_Q
from sim.world import PartPlacement, SimWorld, WorldSpec, build_world, camera_xml
from sim.workcell import Workcell, studio_lighting

RENDER_CAMERA = "render_cam"
PLAIN_GREY = (0.5, 0.5, 0.5)


def aim(eye_world: np.ndarray, target_world: np.ndarray, roll_rad: float) -> np.ndarray:
    """T_world_cam looking from `eye` at `target`, image x axis turned by `roll_rad` about the
    view direction (well defined also when looking straight down)."""
    z = np.asarray(target_world, float) - np.asarray(eye_world, float)
    z /= np.linalg.norm(z)
    ref = np.array([np.cos(roll_rad), np.sin(roll_rad), 0.0])
    if abs(ref @ z) > 0.95:
        ref = np.array([0.0, 0.0, 1.0])
    x = ref - (ref @ z) * z
    x /= np.linalg.norm(x)
    return make_T(np.column_stack([x, np.cross(z, x), z]), eye_world)


def wrist_q_for_camera(world: SimWorld, T_world_cam: np.ndarray, q_near: np.ndarray = HOME_Q) -> np.ndarray:
    """Joint vector putting the wrist camera at T_world_cam (raises motion.Unreachable)."""
    from motion import ArmModel

    model = _arm_model()
    T_base_flange = inv_T(world.T_world_base()) @ T_world_cam @ inv_T(TRUE_T_FLANGE_CAM)
    return model.ik(T_base_flange, q_near)


_ARM = {}


def _arm_model():
    from motion import ArmModel

    if "ur5e" not in _ARM:
        _ARM["ur5e"] = ArmModel.from_name("ur5e")
    return _ARM["ur5e"]


def random_wrist_view(world: SimWorld, target_world: np.ndarray, rng: np.random.Generator,
                      distance_m: tuple[float, float], tilt_deg: tuple[float, float],
                      tries: int = 40) -> tuple[np.ndarray, dict]:
    """Arm joint vector for a random reachable wrist view of `target_world`: distance and tilt off
    vertical drawn uniformly from the ranges, random azimuth and roll. Returns (q, view info)."""
    from motion import Unreachable

    for _ in range(tries):
        d = rng.uniform(*distance_m)
        tilt = np.deg2rad(rng.uniform(*tilt_deg))
        az = rng.uniform(-np.pi, np.pi)
        roll = rng.uniform(-np.pi, np.pi)
        offset = rng.uniform(-0.03, 0.03, 2)
        tgt = np.asarray(target_world, float) + np.array([offset[0], offset[1], 0.0])
        eye = tgt + d * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
        T_world_cam = aim(eye, tgt, roll)
        try:
            q = wrist_q_for_camera(world, T_world_cam)
        except Unreachable:
            continue
        return q, {"distance_m": float(d), "tilt_deg": float(np.rad2deg(tilt)), "azimuth_deg": float(np.rad2deg(az)),
                   "roll_deg": float(np.rad2deg(roll))}
    raise RuntimeError(f"no reachable wrist view of {target_world} in {tries} tries; widen the distance/tilt ranges")


def render_intrinsics(size_px: int, hfov_deg: float = 30.0) -> Intrinsics:
    """Square virtual camera of the reconstruction views (pixels)."""
    f = (size_px / 2) / np.tan(np.deg2rad(hfov_deg) / 2)
    c = (size_px - 1) / 2
    return Intrinsics(fx=f, fy=f, cx=c, cy=c, width=size_px, height=size_px)


def reconstruction_views(cls: str, elevations_deg: tuple[float, ...], n_azimuth: int, size_px: int
                         ) -> Iterator[tuple[dict, np.ndarray, np.ndarray]]:
    """Clean views of one part at rest at the world origin on a plain grey table, studio light:
    yields ({"stable_pose", "stable_pose_label", "elevation_deg", "azimuth_deg", "distance_m"},
    rgb uint8 (S, S, 3), mask bool (S, S)) for each stable pose of the part (sim.parts.stable_poses,
    in order) x elevation bands x azimuths."""
    from sim.parts import get_part, part_mesh, rest_height, stable_poses

    spec = get_part(cls)
    poses = stable_poses(spec)
    radius = float(np.max(np.linalg.norm(part_mesh(spec).vertices, axis=1)))
    intr = render_intrinsics(size_px)
    distance = radius * intr.fx / (0.42 * size_px)          # the part spans ~85 % of the image
    T_world_part = make_T(p=(0.0, 0.0, rest_height(spec)))
    cam = camera_xml(RENDER_CAMERA, np.eye(4), intr, body_name="render_cam_body")
    world = build_world(WorldSpec(with_arm=False, resolution=(640, 360), parts=(PartPlacement(cls, T_world_part),),
                                  lighting=studio_lighting(), workcell=Workcell(PLAIN_GREY, PLAIN_GREY, with_walls=False),
                                  extra_cameras=cam, extra_camera_intrinsics={RENDER_CAMERA: intr}))
    body = world.model.body("render_cam_body").id
    try:
        for pose in poses:
            if pose.index:
                T_world_part = pose.T_table_part()
                world.set_part_pose(0, T_world_part)
            centre = T_world_part[:3, 3]
            yield from _views_around(world, body, centre, distance, elevations_deg, n_azimuth,
                                     {"stable_pose": pose.index, "stable_pose_label": pose.label})
    finally:
        world.close()


def _views_around(world: SimWorld, body: int, centre: np.ndarray, distance: float, elevations_deg: tuple[float, ...],
                  n_azimuth: int, info: dict) -> Iterator[tuple[dict, np.ndarray, np.ndarray]]:
    """Render RENDER_CAMERA (carried by `body`) from `distance` m around `centre` (world) over the
    elevation bands x azimuths; yields (info + view angles, rgb, part-0 mask)."""
    from sim.mjcf import quat_from_R

    for el in elevations_deg:
        for k in range(n_azimuth):
            az = 2 * np.pi * k / n_azimuth
            e = np.deg2rad(el)
            eye = centre + distance * np.array([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)])
            T = aim(eye, centre, az + np.pi / 2)
            world.model.body_pos[body] = T[:3, 3]
            world.model.body_quat[body] = quat_from_R(T[:3, :3])
            mujoco.mj_forward(world.model, world.data)
            rgb, _, ids = world.render(RENDER_CAMERA, depth=False, segmentation=True)
            yield ({**info, "elevation_deg": float(el), "azimuth_deg": float(np.rad2deg(az)),
                    "distance_m": float(distance)}, rgb, ids == 0)
