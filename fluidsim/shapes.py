"""Rigid shapes as signed distance fields (SDFs): what tools and containers are made of.

Each shape is described in its own local frame (metres); a World places it with a 4x4 pose.
Signed distance is negative inside the solid. Local frames:

- `BoxContainer`: an open-top box of 5 walls. Origin at the centre of its outer bottom face, y up
  the walls; the cavity is |x| < inner_x/2, |z| < inner_z/2, wall < y, open at y = height.
- `Box`: a solid box centred at the origin with half extents `half_extents`.
- `Sphere`: centred at the origin.
- `MeshSDF`: a watertight trimesh mesh, in the mesh's own frame, sampled once on a voxel grid.

The numpy `sdf()` methods are the reference the Taichi kernels (`fluidsim.sdf`) follow.
"""
from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, field

import numpy as np

KIND_CONTAINER, KIND_BOX, KIND_SPHERE, KIND_MESH = 0, 1, 2, 3


def _positive(name: str, owner: str, value) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{owner}.{name} must be positive and finite, got {value!r}")
    return v


def box_sdf(points: np.ndarray, center, half) -> np.ndarray:
    """Exact signed distance of (N, 3) points to an axis-aligned box."""
    q = np.abs(np.asarray(points, float) - np.asarray(center, float)) - np.asarray(half, float)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.max(q, axis=-1), 0.0)
    return outside + inside


@dataclass(frozen=True)
class OrientedBox:
    """A solid box part in a shape's local frame (used for exact box-vs-box motion checks)."""

    center: np.ndarray
    half: np.ndarray


class Shape:
    """Base class: a rigid solid with a numpy SDF, parts for collision checks and a pivot."""

    kind: int = -1
    pivot_local = np.zeros(3)

    def sdf(self, points_local: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def params(self) -> np.ndarray:
        """Up to 8 floats the Taichi SDF of this kind reads."""
        raise NotImplementedError

    def bounding_radius(self) -> float:
        """Radius of a sphere about the local origin that contains the solid."""
        raise NotImplementedError

    def surface_samples(self, spacing: float) -> np.ndarray:
        """Points on or just inside the surface (local frame), for approximate contact tests."""
        raise NotImplementedError


@dataclass(frozen=True)
class BoxContainer(Shape):
    """Open-top box of 5 walls (a cup, a tank). Sizes in metres; cavity inner_x by inner_z."""

    inner_x: float
    inner_z: float
    height: float
    wall: float = 0.02
    kind: int = field(default=KIND_CONTAINER, init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("inner_x", "inner_z", "height", "wall"):
            _positive(name, "BoxContainer", getattr(self, name))
        if self.height <= self.wall:
            raise ValueError(f"BoxContainer.height ({self.height}) must exceed its wall ({self.wall})")

    @property
    def pivot_local(self) -> np.ndarray:  # the centre of the floor
        return np.zeros(3)

    @property
    def outer_half(self) -> np.ndarray:
        return np.array([self.inner_x / 2 + self.wall, self.height / 2, self.inner_z / 2 + self.wall])

    def sdf(self, points_local):
        p = np.asarray(points_local, float)
        outer = box_sdf(p, (0, self.height / 2, 0), self.outer_half)
        big = self.height + 1.0
        cavity = box_sdf(p, (0, self.wall + big / 2, 0), (self.inner_x / 2, big / 2, self.inner_z / 2))
        return np.maximum(outer, -cavity)

    def params(self):
        return np.array([self.inner_x / 2, self.inner_z / 2, self.height, self.wall, 0, 0, 0, 0], np.float32)

    def parts(self) -> list[OrientedBox]:
        """The 5 walls as solid boxes: floor, -x, +x, -z, +z."""
        ox, oz = self.outer_half[0], self.outer_half[2]
        w, h = self.wall, self.height
        hw = (h - w) / 2
        return [
            OrientedBox(np.array([0, w / 2, 0]), np.array([ox, w / 2, oz])),
            OrientedBox(np.array([-ox + w / 2, w + hw, 0]), np.array([w / 2, hw, oz])),
            OrientedBox(np.array([ox - w / 2, w + hw, 0]), np.array([w / 2, hw, oz])),
            OrientedBox(np.array([0, w + hw, -oz + w / 2]), np.array([ox - w, hw, w / 2])),
            OrientedBox(np.array([0, w + hw, oz - w / 2]), np.array([ox - w, hw, w / 2])),
        ]

    def inside_cavity(self, points_local) -> np.ndarray:
        """(N,) bool: inside the inner volume (above the floor, below the rim)."""
        p = np.asarray(points_local, float)
        return ((np.abs(p[:, 0]) < self.inner_x / 2) & (np.abs(p[:, 2]) < self.inner_z / 2)
                & (p[:, 1] > self.wall) & (p[:, 1] < self.height))

    def bounding_radius(self):
        return float(np.linalg.norm(self.outer_half * [1, 2, 1]))

    def surface_samples(self, spacing):
        return np.concatenate([_box_corners_and_faces(b, spacing) for b in self.parts()])


@dataclass(frozen=True)
class Box(Shape):
    """Solid box centred at the origin; half extents in metres."""

    half_extents: tuple[float, float, float]
    kind: int = field(default=KIND_BOX, init=False, repr=False)

    def __post_init__(self) -> None:
        if len(self.half_extents) != 3:
            raise ValueError("Box.half_extents must have 3 values")
        for v in self.half_extents:
            _positive("half_extents", "Box", v)

    def sdf(self, points_local):
        return box_sdf(points_local, (0, 0, 0), self.half_extents)

    def params(self):
        return np.array([*self.half_extents, 0, 0, 0, 0, 0], np.float32)

    def parts(self):
        return [OrientedBox(np.zeros(3), np.array(self.half_extents, float))]

    def bounding_radius(self):
        return float(np.linalg.norm(self.half_extents))

    def surface_samples(self, spacing):
        return _box_corners_and_faces(self.parts()[0], spacing)


@dataclass(frozen=True)
class Sphere(Shape):
    """Solid sphere of `radius` metres centred at the origin."""

    radius: float
    kind: int = field(default=KIND_SPHERE, init=False, repr=False)

    def __post_init__(self) -> None:
        _positive("radius", "Sphere", self.radius)

    def sdf(self, points_local):
        return np.linalg.norm(np.asarray(points_local, float), axis=-1) - self.radius

    def params(self):
        return np.array([self.radius, 0, 0, 0, 0, 0, 0, 0], np.float32)

    def bounding_radius(self):
        return self.radius

    def surface_samples(self, spacing):
        n = max(12, int(4 * math.pi * self.radius ** 2 / spacing ** 2))
        return _fibonacci_sphere(n) * self.radius


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = math.pi * (1 + 5 ** 0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.cos(phi), np.sin(theta) * np.sin(phi)], -1)


def _box_corners_and_faces(box: OrientedBox, spacing: float) -> np.ndarray:
    axes = [np.linspace(-h, h, max(2, int(math.ceil(2 * h / spacing)) + 1)) for h in box.half]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    on_face = np.any(np.isclose(np.abs(g), box.half, atol=1e-9), axis=1)
    return g[on_face] + box.center


class MeshSDF(Shape):
    """Signed distance of a watertight trimesh mesh, sampled once on a voxel grid.

    The grid covers the mesh bounds plus `padding` (m) on every side, with cubic voxels of
    `voxel_size` (m; default: the longest side / (resolution - 1)). Lookups are trilinear; the
    normal is the gradient of the interpolated field. Grids are cached on disk by mesh hash under
    $FLUIDSIM_CACHE (default ~/.cache/fluidsim), since building one takes seconds.
    """

    kind = KIND_MESH

    def __init__(self, mesh, voxel_size: float | None = None, resolution: int = 64,
                 padding: float = 0.02, name: str = "mesh", pivot_local=(0.0, 0.0, 0.0)) -> None:
        import trimesh

        if not isinstance(mesh, trimesh.Trimesh):
            raise TypeError(f"MeshSDF {name!r}: expected a trimesh.Trimesh, got {type(mesh).__name__}")
        if len(mesh.faces) == 0 or not mesh.is_watertight:
            raise ValueError(f"MeshSDF {name!r}: the mesh is not watertight, so it has no inside; "
                             "repair it (trimesh.repair.fill_holes) or close it before use")
        self.name = name
        self.mesh = mesh
        self.pivot_local = np.asarray(pivot_local, float)
        lo, hi = mesh.bounds[0] - padding, mesh.bounds[1] + padding
        if voxel_size is None:
            voxel_size = float(np.max(hi - lo)) / (resolution - 1)
        self.voxel_size = _positive("voxel_size", f"MeshSDF {name!r}", voxel_size)
        self.dims = np.maximum(2, np.ceil((hi - lo) / voxel_size).astype(int) + 1)
        self.origin = lo
        self.values = self._build_grid()

    def _build_grid(self) -> np.ndarray:
        key = hashlib.sha1(np.ascontiguousarray(self.mesh.vertices, np.float64).tobytes()
                           + np.ascontiguousarray(self.mesh.faces, np.int64).tobytes()
                           + np.array([self.voxel_size, *self.origin, *self.dims], np.float64).tobytes()
                           ).hexdigest()[:20]
        cache_dir = os.environ.get("FLUIDSIM_CACHE", os.path.expanduser("~/.cache/fluidsim"))
        path = os.path.join(cache_dir, f"meshsdf_{key}.npy")
        if os.path.exists(path):
            values = np.load(path)
            if values.shape == tuple(self.dims):
                return values
        axes = [self.origin[i] + np.arange(self.dims[i]) * self.voxel_size for i in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        values = mesh_signed_distance(self.mesh, pts).reshape(tuple(self.dims)).astype(np.float32)
        os.makedirs(cache_dir, exist_ok=True)
        tmp = f"{path}.{os.getpid()}.tmp.npy"
        np.save(tmp, values)
        os.replace(tmp, path)
        return values

    def sdf(self, points_local):
        """Trilinear lookup (outside the grid: distance to the grid box plus the clamped value)."""
        p = np.asarray(points_local, float)
        g = (p - self.origin) / self.voxel_size
        gc = np.clip(g, 0, self.dims - 1 - 1e-4)  # as the Taichi lookup
        i0 = np.floor(gc).astype(int)
        f = gc - i0
        v = self.values
        out = np.zeros(len(p))
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    w = (np.where(dx, f[:, 0], 1 - f[:, 0]) * np.where(dy, f[:, 1], 1 - f[:, 1])
                         * np.where(dz, f[:, 2], 1 - f[:, 2]))
                    out += w * v[i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz]
        return out + np.linalg.norm((g - gc) * self.voxel_size, axis=1)

    def params(self):
        return np.array([*self.origin, self.voxel_size, 0, 0, 0, 0], np.float32)

    def bounding_radius(self):
        return float(np.max(np.linalg.norm(self.mesh.vertices, axis=1)))

    def surface_samples(self, spacing):
        n = max(64, int(self.mesh.area / spacing ** 2))
        pts, _ = __import__("trimesh").sample.sample_surface_even(self.mesh, n, seed=0)
        return np.concatenate([np.asarray(pts), self.mesh.vertices])


# --- exact signed distance to a watertight triangle mesh ------------------------------------------
def _closest_on_triangles(p, a, b, c):
    """Closest points of (N, 3) points p on triangles (N, 3) a, b, c (Ericson, Real-Time Collision
    Detection 5.1.5), and the feature each lies on: 0 face, 1..3 vertex a/b/c, 4 edge ab, 5 bc, 6 ca."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v_face, w_face = vb / denom, vc / denom
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    out = a + v_face[:, None] * ab + w_face[:, None] * ac
    feature = np.zeros(len(p), np.int8)
    # the Voronoi regions, tested in Ericson's order; later assignments only where none matched yet
    cases = [
        ((d1 <= 0) & (d2 <= 0), a, 1),
        ((d3 >= 0) & (d4 <= d3), b, 2),
        ((d6 >= 0) & (d5 <= d6), c, 3),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + t_ab[:, None] * ab, 4),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + t_ac[:, None] * ac, 6),
        ((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), b + t_bc[:, None] * (c - b), 5),
    ]
    done = np.zeros(len(p), bool)
    for mask, point, code in cases:
        m = mask & ~done
        out[m] = point[m]
        feature[m] = code
        done |= m
    return out, feature


def mesh_signed_distance(mesh, points, k: int = 24, chunk: int = 20000) -> np.ndarray:
    """Exact signed distance (m, negative inside, our convention) of (N, 3) points to a watertight
    trimesh mesh: the closest point over the k triangles with the nearest centroids (a point whose
    nearest found triangle is not provably the closest one is checked against every triangle), the
    sign from the angle-weighted pseudo-normal of the closest feature (Baerentzen and Aanaes 2005:
    exact for a closed, consistently oriented mesh). Much faster than trimesh.proximity's
    ray-cast sign; tests compare the two."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, float).reshape(-1, 3)
    tri = np.asarray(mesh.triangles, float)                         # (F, 3, 3)
    normals = np.asarray(mesh.face_normals, float)
    faces = np.asarray(mesh.faces)
    vertex_n = np.zeros((len(mesh.vertices), 3))
    np.add.at(vertex_n, faces, np.asarray(mesh.face_angles)[:, :, None] * normals[:, None, :])
    edge_of = np.asarray(mesh.faces_unique_edges)                    # (F, 3): edges ab, bc, ca
    edge_n = np.zeros((len(mesh.edges_unique), 3))
    np.add.at(edge_n, edge_of, np.repeat(normals[:, None, :], 3, axis=1))
    centroids = tri.mean(axis=1)
    reach = float(np.max(np.linalg.norm(tri - centroids[:, None, :], axis=2)))
    tree = cKDTree(centroids)
    out = np.empty(len(pts))
    for s in range(0, len(pts), chunk):
        p = pts[s:s + chunk]
        best_d = np.full(len(p), np.inf)
        best = np.zeros((len(p), 3))
        best_f = np.zeros(len(p), np.int64)
        best_feat = np.zeros(len(p), np.int8)
        todo = np.arange(len(p))
        # k nearest centroids, k growing for the points whose closest triangle is not yet proven:
        # a triangle whose centroid is farther than the k-th one lies at least (that - reach) away
        for kk in (k, 8 * k, 64 * k, len(tri)):
            kk = min(kk, len(tri))
            dk, cand = tree.query(p[todo], k=kk)
            cand, dk = cand.reshape(len(todo), kk), dk.reshape(len(todo), kk)[:, -1]
            for lo in range(0, len(todo), max(1, 400000 // kk)):      # (points x kk) pairs at once
                sub, f = todo[lo:lo + 400000 // kk], cand[lo:lo + 400000 // kk]
                pp = np.repeat(p[sub], kk, axis=0)
                q, feat = _closest_on_triangles(pp, tri[f.ravel(), 0], tri[f.ravel(), 1], tri[f.ravel(), 2])
                d = np.linalg.norm(pp - q, axis=1).reshape(len(sub), kk)
                j = np.argmin(d, axis=1)
                row = np.arange(len(sub))
                dj = d[row, j]
                better = dj < best_d[sub]
                idx, pick = sub[better], row[better] * kk + j[better]
                best_d[idx], best[idx] = dj[better], q[pick]
                best_f[idx], best_feat[idx] = f.ravel()[pick], feat[pick]
            if kk == len(tri):
                break
            todo = todo[best_d[todo] > dk - reach]
            if not len(todo):
                break
        pseudo = normals[best_f].copy()
        for code, corner in ((1, 0), (2, 1), (3, 2)):
            m = best_feat == code
            pseudo[m] = vertex_n[faces[best_f[m], corner]]
        for code, edge in ((4, 0), (5, 1), (6, 2)):
            m = best_feat == code
            pseudo[m] = edge_n[edge_of[best_f[m], edge]]
        inside = np.einsum("ij,ij->i", p - best, pseudo) < 0
        out[s:s + chunk] = np.where(inside, -best_d, best_d)
    return out
