"""Seeded workcell scenes: N chosen parts dropped at random, stable, non-overlapping poses.

`generate_scene(classes, rng)` samples poses on the parts area of the table (sim/layout.py),
drops each part a few millimetres above its resting pose with a random yaw, lets physics
settle them with the arm holding its home pose, and returns the world with ground truth
(class, settled pose T_world_part, visible fraction in the wrist camera).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import mujoco
import numpy as np
from tqdm import tqdm

from motion.transforms import make_T, rot_z
from sim.layout import HOME_Q, PARTS_AREA_CENTRE_XY, PARTS_AREA_SIZE_XY
from sim.world import WRIST_CAMERA, PartPlacement, SceneError, SimWorld, WorldSpec, build_world
from sim.workcell import Lighting, random_workcell_lighting, workcell_lighting

# The paper's deployment test (Sec. 5): three scenes of 7, 6 and 5 parts, each of the 18
# classes exactly once.
PAPER_SCENES: tuple[tuple[str, ...], ...] = (
    ("gear_a", "nut_a", "nut_b", "nut_e", "screw_a", "screw_b", "screw_h"),
    ("gear_b", "nut_c", "nut_d", "screw_c", "screw_d", "screw_i"),
    ("nut_f", "nut_g", "screw_e", "screw_f", "screw_g"),
)
PAPER_SCENE_SEEDS = (101, 202, 303)

DROP_CLEARANCE_M = 0.004      # parts start this far above their resting height
PART_GAP_M = 0.012            # minimum gap between footprints
SETTLE_SPEED_M_S = 2e-3       # a part is at rest below this speed
MAX_SETTLE_S = 2.5


@dataclass
class PartTruth:
    """Ground truth of one part instance (sim only). Poses in the world frame, metres."""

    index: int
    cls: str
    coarse: str
    T_world_part: np.ndarray
    visible_fraction: float | None = None


@dataclass
class Scene:
    """A settled scene: the world (arm at home) and its ground truth."""

    world: SimWorld
    seed: int | None
    truths: list[PartTruth] = field(default_factory=list)

    def present(self) -> list[PartTruth]:
        """Truths of the parts still on the table."""
        return [t for t in self.truths if self.world.part_present(t.index)]


def footprint_radius(cls: str) -> float:
    """Radius (m) of the circle around the part-frame z axis that holds its resting footprint."""
    from sim.parts import get_part, part_mesh

    v = part_mesh(get_part(cls)).vertices
    return float(np.max(np.linalg.norm(v[:, :2], axis=1)))


def sample_placements(classes: Sequence[str], rng: np.random.Generator,
                      area_centre_xy: tuple[float, float] = PARTS_AREA_CENTRE_XY,
                      area_size_xy: tuple[float, float] = PARTS_AREA_SIZE_XY,
                      tries_per_part: int = 400) -> list[PartPlacement]:
    """Random non-overlapping resting poses (random yaw) for `classes` inside the area."""
    from sim.parts import get_part, rest_height

    specs = []
    for cls in classes:
        try:
            specs.append(get_part(cls))
        except KeyError as err:
            raise SceneError(str(err.args[0]) if err.args else str(err)) from err
    radii = [footprint_radius(s.name) for s in specs]
    need = sum(np.pi * (r + PART_GAP_M / 2) ** 2 for r in radii)
    area = area_size_xy[0] * area_size_xy[1]
    if need > 0.6 * area:
        raise SceneError(f"{len(classes)} parts need about {need * 1e4:.0f} cm^2 but the parts area is "
                         f"{area * 1e4:.0f} cm^2 ({area_size_xy[0]:.2f} x {area_size_xy[1]:.2f} m); "
                         f"use fewer parts or a larger area")
    order = np.argsort(radii)[::-1]       # big parts first
    placed: list[tuple[np.ndarray, float]] = []
    out: dict[int, PartPlacement] = {}
    cx, cy = area_centre_xy
    for i in order:
        r = radii[i]
        half = np.array(area_size_xy) / 2 - r
        if np.any(half <= 0):
            raise SceneError(f"part {classes[i]} ({2 * r * 1000:.0f} mm across) does not fit the parts area")
        for _ in range(tries_per_part):
            xy = np.array([cx, cy]) + rng.uniform(-half, half)
            if all(np.linalg.norm(xy - p) >= r + rp + PART_GAP_M for p, rp in placed):
                break
        else:
            raise SceneError(f"could not place {len(classes)} parts without overlap in the "
                             f"{area_size_xy[0]:.2f} x {area_size_xy[1]:.2f} m parts area; use fewer parts")
        placed.append((xy, r))
        z = rest_height(specs[i]) + DROP_CLEARANCE_M
        out[i] = PartPlacement(classes[i], make_T(rot_z(rng.uniform(-np.pi, np.pi)), (xy[0], xy[1], z)))
    return [out[i] for i in range(len(classes))]


def settle(world: SimWorld, max_s: float = MAX_SETTLE_S) -> float:
    """Step physics (arm holding still) until every part is at rest; returns the simulated time."""
    if world.spec.with_arm:
        world.command_arm(world.arm_q(), np.zeros(6))
    t0 = world.data.time
    while world.data.time - t0 < max_s:
        world.step(25)
        speeds = [np.linalg.norm(world.data.cvel[b][3:]) for b in world.part_body_ids]
        if not speeds or max(speeds) < SETTLE_SPEED_M_S:
            break
    return float(world.data.time - t0)


def visible_fractions(world: SimWorld, camera: str = WRIST_CAMERA) -> list[float]:
    """Per part: visible pixels in `camera` / pixels it covers with every other part removed."""
    _, _, ids = world.render(camera, depth=False, segmentation=True)
    saved_qpos = world.data.qpos.copy()
    fractions = []
    for k in range(len(world.part_body_ids)):
        visible = int((ids == k).sum())
        for j in range(len(world.part_body_ids)):
            if j != k:
                world.set_part_pose(j, make_T(p=(5.0 + j, 5.0, -3.0)))
        mujoco.mj_forward(world.model, world.data)
        _, _, alone = world.render(camera, depth=False, segmentation=True)
        world.data.qpos[:] = saved_qpos
        mujoco.mj_forward(world.model, world.data)
        full = int((alone == k).sum())
        fractions.append(visible / full if full else 0.0)
    return fractions


def generate_scene(classes: Sequence[str], rng: np.random.Generator, seed: int | None = None,
                   resolution: tuple[int, int] = (640, 360), lighting: Lighting | None = None,
                   randomise_lighting: bool = False, with_visibility: bool = True,
                   home_q: np.ndarray = HOME_Q, **world_kwargs) -> Scene:
    """A settled scene of `classes` (repeats allowed) sampled with `rng`; arm at `home_q`."""
    if not classes:
        raise SceneError("a scene needs at least one part; for an empty table build WorldSpec() directly")
    placements = sample_placements(classes, rng)
    if lighting is None:
        lighting = random_workcell_lighting(rng) if randomise_lighting else workcell_lighting()
    world = build_world(WorldSpec(resolution=resolution, parts=tuple(placements), lighting=lighting,
                                  **world_kwargs))
    world.set_arm_q(home_q)
    settle(world)
    from sim.parts import get_part

    scene = Scene(world=world, seed=seed)
    fractions = visible_fractions(world) if with_visibility else [None] * len(classes)
    for k, cls in enumerate(classes):
        T = world.part_pose(k)
        if T[2, 3] < -0.01:
            raise SceneError(f"part {k} ({cls}) fell off the table while settling; use a smaller parts area")
        scene.truths.append(PartTruth(k, cls, get_part(cls).coarse, T, fractions[k]))
    return scene


def paper_scenes(resolution: tuple[int, int] = (640, 360), progress: bool = True) -> list[Scene]:
    """The three deployment scenes of the paper (7, 6, 5 parts; all 18 classes once)."""
    scenes = []
    for classes, seed in tqdm(list(zip(PAPER_SCENES, PAPER_SCENE_SEEDS)), desc="building paper scenes",
                              disable=not progress):
        scenes.append(generate_scene(classes, np.random.default_rng(seed), seed=seed, resolution=resolution))
    return scenes
