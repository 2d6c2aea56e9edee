"""Generic closed triangle meshes: a ring-loft builder, mass properties, and the resting pose.

All lengths are metres. A `Mesh` is closed (every edge shared by exactly two faces) with
counter-clockwise winding seen from outside, so face normals point out and the signed volume
is positive.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial import ConvexHull, QhullError


class MeshError(ValueError):
    """A mesh or a mesh recipe is malformed (not closed, inverted, degenerate)."""


@dataclass(frozen=True, eq=False)
class Mesh:
    """Triangle mesh: `vertices` (N, 3) float64 metres, `faces` (M, 3) int32 vertex indices.

    Arrays are stored read-only (meshes are cached and shared).
    """

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        v = np.array(self.vertices, dtype=np.float64)
        f = np.array(self.faces, dtype=np.int32)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise MeshError(f"need vertices (N,3) and faces (M,3), got {v.shape} and {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise MeshError(f"face indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
        v.flags.writeable = False
        f.flags.writeable = False
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    def transformed(self, T_new_old: np.ndarray) -> "Mesh":
        """The same mesh with vertices mapped by a 4x4 rigid transform (p_new = T @ p_old)."""
        T = np.asarray(T_new_old, dtype=np.float64)
        return Mesh(self.vertices @ T[:3, :3].T + T[:3, 3], self.faces)


@dataclass(frozen=True)
class MassProperties:
    """Uniform-density mass properties: mass kg, `com` (3,) m, `inertia` (3,3) kg m^2 about the com."""

    mass: float
    com: np.ndarray
    inertia: np.ndarray


def _band(idx_a: np.ndarray, idx_b: np.ndarray) -> np.ndarray:
    """Triangles bridging two closed rings of equal length (ring a -> ring b, two per quad)."""
    a0, a1 = idx_a, np.roll(idx_a, -1)
    b0, b1 = idx_b, np.roll(idx_b, -1)
    return np.concatenate([np.stack([a0, a1, b1], 1), np.stack([a0, b1, b0], 1)])


def loft_rings(angles: np.ndarray, rings: Sequence[tuple[float, np.ndarray]], *, hollow: bool) -> Mesh:
    """Closed mesh from star-shaped rings about the z axis.

    Ring k is (z_k, r_k) with r_k (n,) radii at the shared `angles` (n,) (radians, strictly
    increasing, spanning less than 2 pi): vertex (r cos a, r sin a, z). The rings trace the
    solid's cross-section counter-clockwise in the (r, z) half-plane, i.e. up the outside, in
    across the top, down the inside, out across the bottom. With `hollow` (a through hole) the
    ring list is a closed loop (the last ring is bridged back to the first); without, the first
    and last rings are closed by flat fans to a centre vertex (bottom and top caps).
    """
    ang = np.asarray(angles, dtype=np.float64)
    n = len(ang)
    if n < 3 or np.any(np.diff(ang) <= 0) or ang[-1] - ang[0] >= 2 * np.pi:
        raise MeshError("angles must be >= 3 strictly increasing values spanning less than 2 pi")
    if len(rings) < 2:
        raise MeshError("a loft needs at least two rings")
    c, s = np.cos(ang), np.sin(ang)
    verts, ring_idx = [], []
    for k, (z, r) in enumerate(rings):
        r = np.broadcast_to(np.asarray(r, dtype=np.float64), (n,))
        if np.any(r <= 0):
            raise MeshError(f"ring {k} has a non-positive radius; radii must be > 0 (caps add the centre)")
        verts.append(np.stack([r * c, r * s, np.full(n, float(z))], 1))
        ring_idx.append(np.arange(k * n, (k + 1) * n))
    faces = [_band(ring_idx[k], ring_idx[k + 1]) for k in range(len(rings) - 1)]
    if hollow:
        faces.append(_band(ring_idx[-1], ring_idx[0]))
    else:
        bottom, top = len(rings) * n, len(rings) * n + 1
        verts.append(np.array([[0.0, 0.0, rings[0][0]], [0.0, 0.0, rings[-1][0]]]))
        r0, r1 = ring_idx[0], ring_idx[-1]
        faces.append(np.stack([np.full(n, bottom), np.roll(r0, -1), r0], 1))
        faces.append(np.stack([np.full(n, top), r1, np.roll(r1, -1)], 1))
    return Mesh(np.concatenate(verts), np.concatenate(faces))


def edge_defects(mesh: Mesh) -> int:
    """Number of directed edges that break closed, consistently wound 2-manifoldness.

    In a closed mesh with consistent winding every directed edge (i, j) occurs exactly once
    and its reverse (j, i) exactly once; this counts the directed edges that do not.
    """
    f = mesh.faces.astype(np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = len(mesh.vertices)
    key = e[:, 0] * n + e[:, 1]
    uniq, counts = np.unique(key, return_counts=True)
    rev = (key % n) * n + key // n
    has_rev = np.isin(rev, uniq)
    dup = counts[np.searchsorted(uniq, key)] != 1
    return int(np.count_nonzero(dup | ~has_rev))


def mesh_volume(mesh: Mesh) -> float:
    """Signed enclosed volume, m^3 (positive for outward winding)."""
    v = mesh.vertices[mesh.faces]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


def mass_properties(mesh: Mesh, density: float) -> MassProperties:
    """Mass, centre of mass and inertia about the com of the solid bounded by `mesh`.

    Exact for a closed polyhedron: sums the signed tetrahedra (origin, face) with
    integral(p p^T dV) = det/120 * (S S^T + sum_i v_i v_i^T), S = v0 + v1 + v2.
    `density` in kg/m^3; the inertia is expressed in the mesh's own axes.
    """
    v = mesh.vertices[mesh.faces]
    det = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2]))
    vol = det.sum() / 6.0
    if not vol > 0:
        raise MeshError(f"mesh encloses volume {vol:.3g} m^3; it must be closed with outward winding")
    ssum = v.sum(axis=1)
    com = (det[:, None] * ssum).sum(axis=0) / (24.0 * vol)
    second = (np.einsum("i,ij,ik->jk", det, ssum, ssum) + np.einsum("i,imj,imk->jk", det, v, v)) / 120.0
    second_c = second - vol * np.outer(com, com)
    inertia = density * (np.trace(second_c) * np.eye(3) - second_c)
    return MassProperties(float(density * vol), com, inertia)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation R (3,3) with R @ a_hat = b_hat (Rodrigues); a, b nonzero (3,)."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        perp /= np.linalg.norm(perp)
        return 2.0 * np.outer(perp, perp) - np.eye(3)
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * (K @ K)


@dataclass(frozen=True)
class RestPose:
    """A stable resting pose on a horizontal plane.

    `R_rest_mesh` (3,3) rotates mesh-frame vectors into a frame whose -z is the support plane's
    outward normal; `height` is the com's distance to the plane (m); `normal_mesh` is that
    outward normal in the mesh frame.
    """

    R_rest_mesh: np.ndarray
    height: float
    normal_mesh: np.ndarray


def most_stable_rest(mesh: Mesh, com: np.ndarray, prefer_normal: Sequence[float] = (0.0, 0.0, -1.0),
                     tie_tol: float = 1e-6) -> RestPose:
    """The stable resting face of the convex hull with the lowest centre of mass.

    A hull face is stable when the com projects inside its support polygon (by more than
    0.1 % of the part size). Among stable faces the lowest com wins; faces within `tie_tol`
    metres (symmetric copies) are broken by the outward normal closest to `prefer_normal`
    (mesh frame). The returned rotation is the smallest one taking that normal to -z.
    """
    pts = mesh.vertices
    com = np.asarray(com, dtype=np.float64)
    try:
        hull = ConvexHull(pts)
    except QhullError as err:
        raise MeshError("cannot take the convex hull of the mesh; is it flat or degenerate?") from err
    size = float(np.ptp(pts, axis=0).max())
    eq = hull.equations
    # Merge coplanar hull triangles: same outward normal and offset.
    key = np.round(np.c_[eq[:, :3], eq[:, 3] / size] * 1e6).astype(np.int64)
    _, group = np.unique(key, axis=0, return_inverse=True)
    prefer = np.asarray(prefer_normal, float) / np.linalg.norm(prefer_normal)
    best: tuple[float, float, np.ndarray] | None = None
    for g in np.unique(group):
        n = eq[group == g][0, :3]
        off = eq[group == g][0, 3]
        height = -(n @ com + off)
        on_plane = pts[np.abs(pts @ n + off) < 1e-9 * max(size, 1.0) + 1e-9]
        if len(on_plane) < 3:
            continue
        u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        w = np.cross(n, u)
        p2 = np.c_[on_plane @ u, on_plane @ w]
        c2 = np.array([com @ u, com @ w])
        try:
            poly = ConvexHull(p2)
        except QhullError:
            continue  # a line contact: neutral at best
        if np.max(poly.equations[:, :2] @ c2 + poly.equations[:, 2]) > -1e-3 * size:
            continue
        score = float(-(n @ prefer))
        if best is None or height < best[0] - tie_tol or (abs(height - best[0]) <= tie_tol and score < best[1]):
            best = (float(height), score, n.copy())
    if best is None:
        raise MeshError("no stable resting face found on the convex hull")
    height, _, n = best
    return RestPose(rotation_between(n, [0.0, 0.0, -1.0]), height, n)
