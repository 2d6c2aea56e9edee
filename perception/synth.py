"""Analytic RGB-D renderer of a table with boxes and lying cylinders, for tests and benches.

Not a simulator (that is sim/): it ray-casts exact primitives of known metric size through
`Intrinsics`, so geometry and segmentation code can be checked against ground truth without
sim/ or MuJoCo. Table frame `table`: z up, table surface at z = 0, metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.frames import Intrinsics, RGBDFrame


@dataclass(frozen=True)
class SynthPart:
    """A primitive resting on the table.

    kind "box": size = (length_x, width_y, height_z); kind "cylinder": a cylinder lying on the
    table with its axis along local x, size = (length, radius). xy: centre on the table (m),
    yaw: rotation about table z (rad), rgb: uint8 colour.
    """

    kind: str
    size: tuple[float, ...]
    xy: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0
    rgb: tuple[int, int, int] = (200, 60, 40)


def look_down_pose(distance_m: float, tilt_rad: float = 0.0, target_xy: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """T_table_cam of a camera whose optical axis passes through table point target_xy at
    `distance_m`, pitched by tilt_rad from straight down (the camera moves towards table -y)."""
    R_down = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    c, s = np.cos(tilt_rad), np.sin(tilt_rad)
    R_tilt = np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    T = np.eye(4)
    T[:3, :3] = R_down @ R_tilt
    target = np.array([target_xy[0], target_xy[1], 0.0])
    T[:3, 3] = target - distance_m * T[:3, 2]
    return T


def _local(origin: np.ndarray, dirs: np.ndarray, part: SynthPart, z_centre: float):
    c, s = np.cos(part.yaw), np.sin(part.yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    centre = np.array([part.xy[0], part.xy[1], z_centre])
    return (origin - centre) @ R, dirs @ R  # R^T applied to row vectors


def _hit_box(o: np.ndarray, d: np.ndarray, half: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((tmax >= tmin) & (tmin > 0), tmin, np.inf)


def _hit_cylinder_x(o: np.ndarray, d: np.ndarray, length: float, radius: float) -> np.ndarray:
    a = d[:, 1] ** 2 + d[:, 2] ** 2
    b = 2 * (o[1] * d[:, 1] + o[2] * d[:, 2])
    cc = o[1] ** 2 + o[2] ** 2 - radius ** 2
    disc = b * b - 4 * a * cc
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / (2 * a)
    x_side = o[0] + t_side * d[:, 0]
    t_side = np.where((disc >= 0) & (t_side > 0) & (np.abs(x_side) <= length / 2), t_side, np.inf)
    best = t_side
    for cap in (-length / 2, length / 2):
        with np.errstate(divide="ignore", invalid="ignore"):
            t_cap = (cap - o[0]) / d[:, 0]
        y = o[1] + t_cap * d[:, 1]
        z = o[2] + t_cap * d[:, 2]
        ok = np.isfinite(t_cap) & (t_cap > 0) & (y * y + z * z <= radius ** 2)
        best = np.minimum(best, np.where(ok, t_cap, np.inf))
    return best


def render_scene(intrinsics: Intrinsics, T_table_cam: np.ndarray, parts: list[SynthPart],
                 table_rgb: tuple[int, int, int] = (110, 110, 115), depth_noise_m: float = 0.0,
                 rng: np.random.Generator | None = None) -> tuple[RGBDFrame, np.ndarray]:
    """Ray-cast the table and parts; returns (frame, ids) with ids int32 H x W: -1 = nothing,
    0 = table, i + 1 = parts[i]. Depth is along cam +z (metres); optional Gaussian depth noise
    (std depth_noise_m, needs rng). Colour is flat per object with Lambertian shading."""
    H, W = intrinsics.shape
    vv, uu = np.mgrid[0:H, 0:W]
    dirs_cam = np.stack([(uu.ravel() - intrinsics.cx) / intrinsics.fx,
                         (vv.ravel() - intrinsics.cy) / intrinsics.fy,
                         np.ones(H * W)], axis=1)
    R, origin = T_table_cam[:3, :3], T_table_cam[:3, 3]
    dirs = dirs_cam @ R.T  # rays in table frame; parameter t is depth along cam z
    with np.errstate(divide="ignore", invalid="ignore"):
        t_table = -origin[2] / dirs[:, 2]
    t_best = np.where(t_table > 0, t_table, np.inf)
    ids = np.where(np.isfinite(t_best), 0, -1)
    for i, part in enumerate(parts):
        if part.kind == "box":
            L, Wd, Hh = part.size
            o, d = _local(origin, dirs, part, Hh / 2)
            t = _hit_box(o, d, np.array([L / 2, Wd / 2, Hh / 2]))
        elif part.kind == "cylinder":
            L, r = part.size
            o, d = _local(origin, dirs, part, r)
            t = _hit_cylinder_x(o, d, L, r)
        else:
            raise ValueError(f"unknown part kind {part.kind!r}; use 'box' or 'cylinder'")
        closer = t < t_best
        t_best = np.where(closer, t, t_best)
        ids = np.where(closer, i + 1, ids)
    depth = np.where(np.isfinite(t_best), t_best, 0.0).reshape(H, W)
    if depth_noise_m > 0:
        if rng is None:
            raise ValueError("depth noise needs an explicit rng (numpy.random.Generator)")
        depth = np.where(depth > 0, depth + rng.normal(0.0, depth_noise_m, depth.shape), 0.0)
    ids = ids.reshape(H, W).astype(np.int32)
    colours = np.array([table_rgb] + [p.rgb for p in parts], dtype=np.float64)
    rgb = np.zeros((H, W, 3))
    hit = ids >= 0
    rgb[hit] = colours[ids[hit]]
    # light from the camera: brighter where the ray meets the surface head-on (approximate by depth)
    shade = np.clip(1.0 - 0.5 * (depth - depth[hit].min()) / max(np.ptp(depth[hit]), 1e-6), 0.5, 1.0) if hit.any() else 1.0
    rgb = np.clip(rgb * (shade[..., None] if hit.any() else 1.0), 0, 255).astype(np.uint8)
    return RGBDFrame(rgb, depth.astype(np.float32), intrinsics), ids


def default_intrinsics(width: int = 640, height: int = 480, hfov_deg: float = 87.0) -> Intrinsics:
    """Pinhole intrinsics of a D455-like colour stream scaled to width x height."""
    fx = (width / 2) / np.tan(np.deg2rad(hfov_deg) / 2)
    return Intrinsics(fx, fx, (width - 1) / 2, (height - 1) / 2, width, height)
