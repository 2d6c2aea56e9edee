"""Wiring the cell to the MuJoCo stand-in: scene, simulated arm and camera, and the ground truth.

The simulated robot carries its own factory calibration (sim/factory_calibration.py) and
the camera its true mount (sim/d455.py); the cell only knows the nominal arm model and the
`T_flange_cam` of its calibration file, exactly as on hardware. Ground truth is used for
scoring (identified / wrong, pointing error) and to take pointed parts away, never to steer.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from cell.config import CellConfig
from cell.cycle import CellDevices
from cell.safety import plan_checker, planning_model
from motion.arm_spec import load_arm_spec
from motion.transforms import inv_T, make_T, rot_z, transform_points
from perception.frames import RGBDFrame
from perception.geometry import backproject_mask
from perception.recognizer import Recognizer
from sim.d455 import DepthNoiseModel
from sim.factory_calibration import default_true_arm
from sim.parts import get_part, rest_height
from sim.scenes import DROP_CLEARANCE_M, PartTruth, Scene, generate_scene, settle
from sim.sim_arm import SimArm
from sim.sim_camera import SimCamera
from sim.world import PartPlacement, SceneError, WorldSpec, build_world


@dataclass
class GroundTruth:
    """SimTruth over a Scene (see cell.cycle.SimTruth)."""

    scene: Scene

    def _T_base_world(self) -> np.ndarray:
        return inv_T(self.scene.world.T_world_base())

    def parts_total(self) -> int:
        return len(self.scene.truths)

    def identify(self, frame: RGBDFrame, mask: np.ndarray):
        """(instance, true class, true visible-surface centroid in base, m) of the part under mask:
        the clean depth of its ground-truth pixels back-projected with the true camera pose."""
        ids = frame.meta["instance_ids"][mask]
        ids = ids[ids >= 0]
        if ids.size == 0:
            return None
        k = int(np.bincount(ids).argmax())
        if (ids == k).sum() < 0.5 * mask.sum():
            return None                              # the mask is mostly not this part
        pts_cam = backproject_mask(frame.meta["depth_clean"], frame.meta["instance_ids"] == k, frame.intrinsics)
        centroid_world = transform_points(frame.meta["T_world_cam"], pts_cam).mean(axis=0)
        centroid_base = transform_points(self._T_base_world(), centroid_world)[0]
        return k, self.scene.truths[k].cls, centroid_base

    def true_tcp(self) -> np.ndarray:
        return self._T_base_world() @ self.scene.world.site_pose("tcp")

    def take_away(self, instance: int) -> None:
        self.scene.world.remove_part(instance)


def _world_kwargs(config: CellConfig, resolution: tuple[int, int] | None) -> dict:
    """WorldSpec fields of the cell: the configured arm with its factory calibration and TCP."""
    nominal = load_arm_spec(config.robot_model)
    return dict(resolution=resolution or config.camera_resolution, arm=config.robot_model,
                true_arm=default_true_arm(nominal), T_flange_tcp=make_T(p=config.tcp_offset_m))


def build_sim_scene(classes: Sequence[str], seed: int, config: CellConfig,
                    resolution: tuple[int, int] | None = None) -> Scene:
    """A settled scene for a dry run: the robot with its factory calibration, at home.

    No classes gives the empty table."""
    world_kwargs = _world_kwargs(config, resolution)
    if not classes:
        world = build_world(WorldSpec(**world_kwargs))
        world.set_arm_q(config.home_q)
        return Scene(world=world, seed=seed)
    return generate_scene(classes, np.random.default_rng(seed), seed=seed, home_q=config.home_q,
                          with_visibility=False, **world_kwargs)


def build_placed_scene(placements: Sequence[tuple[str, float, float, float]], config: CellConfig,
                       resolution: tuple[int, int] | None = None) -> Scene:
    """A settled scene with parts where a person puts them: (class, x, y, yaw) per part, the
    world-frame table position (m) and the yaw about the table normal (rad), each part in its
    resting pose; no overlap check (the caller places them apart). For tests and for
    reproducing a layout seen on a real table (a part at the edge of the home view...)."""
    if not placements:
        raise SceneError("build_placed_scene needs at least one (class, x, y, yaw); use build_sim_scene([]) "
                         "for the empty table")
    parts = []
    for cls, x, y, yaw in placements:
        try:
            spec = get_part(cls)
        except KeyError as err:
            raise SceneError(str(err)) from err
        z = rest_height(spec) + DROP_CLEARANCE_M
        parts.append(PartPlacement(cls, make_T(rot_z(yaw), (x, y, z))))
    world = build_world(WorldSpec(parts=tuple(parts), **_world_kwargs(config, resolution)))
    world.set_arm_q(config.home_q)
    settle(world)
    scene = Scene(world=world, seed=None)
    for k, (cls, *_rest) in enumerate(placements):
        T = world.part_pose(k)
        if T[2, 3] < -0.01:
            raise SceneError(f"part {k} ({cls}) at {placements[k][1:3]} fell off the table; place it on the table")
        scene.truths.append(PartTruth(k, cls, get_part(cls).coarse, T))
    return scene


def sim_devices(scene: Scene, config: CellConfig, recognizer: Recognizer, T_flange_cam: np.ndarray,
                seed: int = 0, camera_noise: bool = True, camera_stall_after: int | None = None,
                observer: Callable[[float], None] | None = None) -> tuple[CellDevices, SimArm, SimCamera]:
    """The cell's devices on `scene`: SimArm (nominal model for planning), SimCamera, checks."""
    model = planning_model(config)
    arm = SimArm(scene.world, model, control_period_s=1.0 / config.control_frequency_hz,
                 encoder_noise_rad=1e-5, rng=np.random.default_rng(seed + 7), observer=observer)
    camera = SimCamera(scene.world, np.random.default_rng(seed + 11),
                       noise=DepthNoiseModel() if camera_noise else None, stall_after=camera_stall_after)
    devices = CellDevices(arm=arm, camera=camera, recognizer=recognizer, T_flange_cam=T_flange_cam, model=model,
                          checker=plan_checker(config, model, T_flange_cam), confirm=lambda _msg: True,
                          truth=GroundTruth(scene), simulated=True)
    return devices, arm, camera
