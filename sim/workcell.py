"""The workcell around the arm: table, floor and walls, and lights that can be randomised.

World frame `world`: origin on the table top at the centre of the robot's base, +z up. The
table top is the plane z = 0. Geometry in metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.mjcf import num, vec

TABLE_SIZE_M = (1.4, 1.2)            # x, y extent of the table top
TABLE_CENTRE_XY = (0.0, -0.30)       # the robot sits near the table's +y edge
TABLE_THICKNESS_M = 0.04
TABLE_HEIGHT_M = 0.78                # floor is at z = -TABLE_HEIGHT_M
WORLD_COLLISION = 'contype="1" conaffinity="3"'


@dataclass(frozen=True)
class Light:
    """A spot/directional light: position (m, world), direction, diffuse RGB in 0..1."""

    pos: tuple[float, float, float]
    direction: tuple[float, float, float]
    diffuse: tuple[float, float, float]
    castshadow: bool = True


@dataclass(frozen=True)
class Lighting:
    """The scene's lights plus ambient level (0..1)."""

    lights: tuple[Light, ...]
    ambient: float = 0.25

    def xml(self) -> str:
        out = []
        for k, lt in enumerate(self.lights):
            out.append(f'<light name="light{k}" pos="{vec(lt.pos)}" dir="{vec(lt.direction)}" '
                       f'diffuse="{vec(lt.diffuse)}" specular="0.15 0.15 0.15" castshadow="{str(lt.castshadow).lower()}" '
                       f'cutoff="70" exponent="2"/>')
        return "\n".join(out)


def workcell_lighting() -> Lighting:
    """The nominal workcell: a warm ceiling key light and a cooler fill from the side."""
    return Lighting(lights=(
        Light((0.25, -1.3, 2.0), (-0.1, 0.45, -1.0), (0.75, 0.72, 0.66)),
        Light((-1.0, -1.2, 1.2), (0.6, 0.6, -0.6), (0.30, 0.32, 0.36), castshadow=False),
    ), ambient=0.22)


def random_workcell_lighting(rng: np.random.Generator) -> Lighting:
    """Workcell lighting varied by seed: intensity x0.6..1.3, positions +-0.4 m, colour temperature."""
    nominal = workcell_lighting()
    lights = []
    for lt in nominal.lights:
        gain = rng.uniform(0.6, 1.3)
        tint = np.array([1.0, 1.0, 1.0]) + rng.uniform(-0.08, 0.08) * np.array([1.0, 0.0, -1.0])
        pos = np.asarray(lt.pos) + np.append(rng.uniform(-0.4, 0.4, 2), rng.uniform(-0.2, 0.2))
        lights.append(Light(tuple(pos), lt.direction, tuple(np.clip(np.asarray(lt.diffuse) * gain * tint, 0, 1)),
                            lt.castshadow))
    return Lighting(tuple(lights), ambient=float(np.clip(nominal.ambient * rng.uniform(0.7, 1.3), 0.05, 0.5)))


def studio_lighting() -> Lighting:
    """Even, shadowless light for rendered support views (the 'reconstruction' domain)."""
    return Lighting(lights=(
        Light((0.0, 0.0, 2.0), (0.0, 0.0, -1.0), (0.55, 0.55, 0.55), castshadow=False),
        Light((1.5, 1.5, 1.0), (-1.0, -1.0, -0.6), (0.3, 0.3, 0.3), castshadow=False),
        Light((-1.5, -1.5, 1.0), (1.0, 1.0, -0.6), (0.3, 0.3, 0.3), castshadow=False),
    ), ambient=0.4)


@dataclass(frozen=True)
class Workcell:
    """Table and surroundings; table_rgb1 / table_rgb2 are the procedural wood-like texture's colours."""

    table_rgb1: tuple[float, float, float] = (0.80, 0.70, 0.55)
    table_rgb2: tuple[float, float, float] = (0.70, 0.58, 0.43)
    with_walls: bool = True

    def assets_xml(self) -> str:
        return (
            f'<texture name="table_tex" type="2d" builtin="flat" rgb1="{vec(self.table_rgb1)}" '
            f'rgb2="{vec(self.table_rgb2)}" mark="random" markrgb="{vec(self.table_rgb2)}" random="0.25" '
            f'width="512" height="512"/>\n'
            '<material name="table_mat" texture="table_tex" texrepeat="4 4" specular="0.1" shininess="0.1"/>\n'
            '<texture name="floor_tex" type="2d" builtin="checker" rgb1="0.35 0.36 0.38" rgb2="0.30 0.31 0.33" '
            'width="256" height="256"/>\n'
            '<material name="floor_mat" texture="floor_tex" texrepeat="8 8" specular="0.05"/>\n'
            '<texture name="wall_tex" type="2d" builtin="gradient" rgb1="0.85 0.86 0.88" rgb2="0.55 0.57 0.60" '
            'width="256" height="256"/>\n'
            '<material name="wall_mat" texture="wall_tex" specular="0.0"/>\n'
        )

    def body_xml(self) -> str:
        cx, cy = TABLE_CENTRE_XY
        sx, sy = TABLE_SIZE_M[0] / 2, TABLE_SIZE_M[1] / 2
        out = [
            f'<geom name="table" type="box" pos="{num(cx)} {num(cy)} {num(-TABLE_THICKNESS_M / 2)}" '
            f'size="{num(sx)} {num(sy)} {num(TABLE_THICKNESS_M / 2)}" material="table_mat" friction="0.6 0.005 0.0001" '
            f'{WORLD_COLLISION}/>',
            f'<geom name="floor" type="plane" pos="0 0 {num(-TABLE_HEIGHT_M)}" size="4 4 0.1" material="floor_mat" '
            f'{WORLD_COLLISION}/>',
        ]
        if self.with_walls:
            out.append(f'<geom name="wall_back" type="box" pos="0 {num(cy - 2.0)} 0.5" size="3 0.02 1.5" '
                       'material="wall_mat" contype="0" conaffinity="0"/>')
            out.append(f'<geom name="wall_side" type="box" pos="-2.2 {num(cy)} 0.5" size="0.02 3 1.5" '
                       'material="wall_mat" contype="0" conaffinity="0"/>')
        return "\n".join(out)


def table_contains_xy(x: float, y: float, margin: float = 0.0) -> bool:
    """True when (x, y) (world, m) lies on the table top at least `margin` from its edge."""
    cx, cy = TABLE_CENTRE_XY
    return abs(x - cx) <= TABLE_SIZE_M[0] / 2 - margin and abs(y - cy) <= TABLE_SIZE_M[1] / 2 - margin
