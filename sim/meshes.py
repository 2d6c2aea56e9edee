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


def _hull_faces(pts: np.ndarray) -> tuple[ConvexHull, float, np.ndarray]:
    """Convex hull of points (N, 3), the points' largest extent (m), and per hull triangle the
    index of its face: coplanar triangles (same outward normal and offset) share one."""
    try:
        hull = ConvexHull(pts)
    except QhullError as err:
        raise MeshError("cannot take the convex hull of the mesh; is it flat or degenerate?") from err
    size = float(np.ptp(pts, axis=0).max())
    eq = hull.equations
    key = np.round(np.c_[eq[:, :3], eq[:, 3] / size] * 1e6).astype(np.int64)
    _, group = np.unique(key, axis=0, return_inverse=True)
    return hull, size, group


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
    hull, size, group = _hull_faces(pts)
    eq = hull.equations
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


@dataclass(frozen=True, eq=False)
class StableRest:
    """One stable way a rigid solid rests on a horizontal plane, up to yaw and the solid's symmetries.

    `R_rest_mesh` (3,3) rotates mesh-frame vectors into a frame with +z up whose table plane is
    z = -`height` below the centre of mass (m); its representative support face is the member of
    `normals_mesh` closest to the preferred normal. `normals_mesh` (k, 3) holds the outward
    normals (mesh frame) of every convex-hull face of the class (symmetric copies: resting on any
    of them is this rest turned about the vertical). `tip_deg` is the stability margin: the energy
    barrier to the nearest other rest (the lowest balance on a hull edge between them, at com
    height h_s) as the angle arccos(height / h_s) by which the part would have to be tipped about
    a support edge to lift its com that far; where that saddle is on a support edge it is the
    plain tipping angle atan(com offset from the edge / height), i.e. the table tilt that tips it.
    90 when every way out lands in this same rest (a cube).
    `probability` is the quasi-static probability of ending here when released at a uniformly
    random orientation just above the plane: the solid angle of the hull faces (seen from the com)
    whose roll-down ends in this rest, over 4 pi, with the mass of rests below the margin handed
    on to where they tip.
    """

    R_rest_mesh: np.ndarray
    height: float
    normals_mesh: np.ndarray
    tip_deg: float
    probability: float


def _congruent_about_z(va: np.ndarray, vb: np.ndarray, tol: float) -> bool:
    """True when point sets va, vb (N, 3) coincide after some rotation of va about the z axis."""
    if va.shape != vb.shape:
        return False
    ra, rb = np.hypot(va[:, 0], va[:, 1]), np.hypot(vb[:, 0], vb[:, 1])
    if not (np.allclose(np.sort(va[:, 2]), np.sort(vb[:, 2]), atol=tol)
            and np.allclose(np.sort(ra), np.sort(rb), atol=tol)):
        return False
    from scipy.spatial import cKDTree

    i = int(np.argmax(ra + 1e-3 * va[:, 2]))
    cand = np.flatnonzero((np.abs(vb[:, 2] - va[i, 2]) < tol) & (np.abs(rb - ra[i]) < tol))
    tree = cKDTree(vb)
    for j in cand:
        th = np.arctan2(vb[j, 1], vb[j, 0]) - np.arctan2(va[i, 1], va[i, 0])
        c, s = np.cos(th), np.sin(th)
        rot = va @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        if tree.query(rot, distance_upper_bound=tol)[0].max() < tol:
            return True
    return False


def _solid_angles(pts: np.ndarray, simplices: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Solid angle (sr) each triangle subtends at `centre` (Van Oosterom & Strackee)."""
    a, b, c = (pts[simplices[:, k]] - centre for k in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    num = np.abs(np.einsum("ij,ij->i", a, np.cross(b, c)))
    den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", a, c) * lb
           + np.einsum("ij,ij->i", b, c) * la)
    return 2.0 * np.arctan2(num, den)


def stable_rests(mesh: Mesh, com: np.ndarray, min_tip_deg: float = 0.0,
                 prefer_normal: Sequence[float] = (0.0, 0.0, -1.0)) -> tuple[StableRest, ...]:
    """Every distinct stable resting pose of the solid bounded by `mesh` (com `com`, mesh frame, m)
    on a horizontal plane whose stability margin is at least `min_tip_deg`, lowest com first.

    The solid rests on a face of its convex hull (as MuJoCo collides it). A face is stable when
    the com projects inside it by more than 0.1 % of the part size (most_stable_rest's test); an
    unstable face tips over the support edge nearest the com's projection onto the face across
    it, and so on until a stable face (the quasi-static roll-down that gives `probability`).
    Stable faces that a rotation about the vertical maps onto each other (the part's symmetries)
    form one rest. Rests whose margin `tip_deg` is below `min_tip_deg` (e.g. a gear balanced on
    its teeth) are left out and their probability goes where they tip. Equal heights are ordered
    by probability. See StableRest for the fields.
    """
    pts = np.asarray(mesh.vertices, dtype=np.float64)
    com = np.asarray(com, dtype=np.float64)
    hull, size, group = _hull_faces(pts)
    tol = 1e-6 * size
    eq, simp, nbr = hull.equations, hull.simplices, hull.neighbors
    group = group.ravel()
    n_groups = int(group.max()) + 1
    omega = np.bincount(group, weights=_solid_angles(pts, simp, com), minlength=n_groups) / (4 * np.pi)

    normal = np.zeros((n_groups, 3))
    height = np.zeros(n_groups)
    edges: list[list[tuple[float, float, int]]] = [[] for _ in range(n_groups)]   # (signed dist, seg dist, nbr group)
    for g in range(n_groups):
        tris = np.flatnonzero(group == g)
        n, off = eq[tris[0], :3], eq[tris[0], 3]
        normal[g] = n
        height[g] = -(n @ com + off)
        q = com + height[g] * n                                  # com projected onto the face plane
        inside = pts[np.unique(simp[tris])].mean(axis=0)
        for t in tris:
            for j in range(3):
                other = nbr[t, j]
                if group[other] == g:
                    continue
                a, b = pts[simp[t, (j + 1) % 3]], pts[simp[t, (j + 2) % 3]]
                m = np.cross(n, b - a)
                m /= np.linalg.norm(m)
                if m @ (inside - a) < 0:
                    m = -m
                ab = b - a
                u = np.clip((q - a) @ ab / (ab @ ab), 0.0, 1.0)
                edges[g].append((float(m @ (q - a)), float(np.linalg.norm(q - (a + u * ab))), int(group[other])))
    stable = np.array([bool(e) and min(s for s, _, _ in e) > 1e-3 * size for e in edges])
    if not stable.any():
        raise MeshError("no stable resting face found on the convex hull")

    def roll_down(g: int) -> int | None:
        seen = set()
        while not stable[g]:
            if g in seen:
                return None                                      # a cycle: no quasi-static answer
            seen.add(g)
            g = min((e for e in edges[g] if e[0] < 0), key=lambda e: e[1])[2]
        return g

    ends = [roll_down(g) for g in range(n_groups)]
    # group the stable faces into rests: congruent about z once each is turned face down
    rests: list[list[int]] = []
    frames: list[np.ndarray] = []
    for g in sorted(np.flatnonzero(stable), key=lambda g: height[g]):
        vg = (pts - com) @ rotation_between(normal[g], [0.0, 0.0, -1.0]).T
        for r, rep in enumerate(rests):
            if abs(height[rep[0]] - height[g]) < tol and _congruent_about_z(frames[r], vg, tol):
                rep.append(int(g))
                break
        else:
            rests.append([int(g)])
            frames.append(vg)
    rest_of = {g: r for r, members in enumerate(rests) for g in members}
    mass = np.zeros(len(rests))
    for g, end in enumerate(ends):
        if end is not None:
            mass[rest_of[end]] += omega[g]
    # The margin of a rest is its energy barrier: the lowest saddle of the com height over the
    # orientations between it and another rest. For a convex hull the saddles are balances on an
    # edge (com straight above the edge, its foot inside the segment, the direction between the
    # two faces' normals); from there the part rolls down to each side's rest.
    lowest = np.full(len(rests), np.inf)
    tips_to = np.full(len(rests), -1)
    for t in range(len(simp)):
        for j in range(3):
            other = nbr[t, j]
            g1, g2 = group[t], group[other]
            if g1 >= g2 or ends[g1] is None or ends[g2] is None:
                continue                                        # each edge once, between distinct faces
            r1, r2 = rest_of[ends[g1]], rest_of[ends[g2]]
            if r1 == r2:
                continue
            a, b = pts[simp[t, (j + 1) % 3]], pts[simp[t, (j + 2) % 3]]
            ab = b - a
            u = (com - a) @ ab / (ab @ ab)
            if not -1e-9 <= u <= 1 + 1e-9:
                continue
            p0 = a + u * ab - com
            coef = np.linalg.lstsq(np.column_stack([normal[g1], normal[g2]]), p0, rcond=None)[0]
            if coef.min() < -1e-9 * np.linalg.norm(p0):
                continue                                        # not a balance between these two faces
            s = float(np.linalg.norm(p0))
            for r, dest in ((r1, r2), (r2, r1)):
                if s < lowest[r]:
                    lowest[r], tips_to[r] = s, dest
    rest_height = np.array([height[m[0]] for m in rests])
    tip = np.where(np.isfinite(lowest), np.degrees(np.arccos(np.clip(rest_height / lowest, -1.0, 1.0))), 90.0)
    keep = tip >= min_tip_deg
    if not keep.any():
        raise MeshError(f"no resting pose has a stability margin of {min_tip_deg} deg; the largest is "
                        f"{tip.max():.1f} deg")
    for r in np.argsort(tip):
        if keep[r]:
            continue
        dest, hops = int(tips_to[r]), 0
        while dest >= 0 and not keep[dest] and hops < len(rests):
            dest, hops = int(tips_to[dest]), hops + 1
        if dest >= 0 and keep[dest]:
            mass[dest] += mass[r]
        mass[r] = 0.0
    prefer = np.asarray(prefer_normal, float) / np.linalg.norm(prefer_normal)
    total = mass[keep].sum()
    out = []
    for r in np.flatnonzero(keep):
        normals = normal[rests[r]]
        rep = normals[int(np.argmax(normals @ prefer))]
        out.append(StableRest(rotation_between(rep, [0.0, 0.0, -1.0]), float(height[rests[r][0]]), normals.copy(),
                              float(tip[r]), float(mass[r] / total) if total > 0 else 0.0))
    out.sort(key=lambda p: (round(p.height / tol), -p.probability))
    return tuple(out)
