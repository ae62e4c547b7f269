"""Procedural ladle meshes (trimesh) for ScoopBall: a spherical bowl shell and a straight handle.

The mesh is built as one closed surface, without boolean operations:

- the bowl is a spherical shell cap of outer radius `bowl_radius` and wall `thickness`, from the
  bottom pole up to the polar angle `rim_angle` (pi/2: a hemisphere, open at the top); an outer
  and an inner grid of the same (polar, azimuth) parametrisation, joined by the rim strip;
- a drain hole removes the grid cells whose centres lie within `hole_radius` (m, on the mid
  surface) of the hole's centre from both grids, and walls the hole's edge with quads;
- the handle is the rim strip's cells over an arc of `handle_width` (m) extruded along the handle
  direction (vertical, tilted outward by `handle_tilt` rad) to a capped end: its cross-section is
  the rim's (wall thickness by handle_width).

Local frame (metres): the origin is the pivot, the centre of the handle's end cap (the top of
the handle, where a gripper holds the ladle); y points from the bowl up the handle; the bowl's
centre (of the sphere the bowl is cut from) lies in +x and -y of the pivot, at `bowl_center`.
With `handle_tilt` 0 the handle is vertical and the bowl opens upward when the pose is identity.
`ladle_mesh` raises ValueError naming the parameter when a value gives no watertight mesh.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

@dataclass(frozen=True)
class LadleSpec:
    """The ladle's dimensions (m, rad). holes: (polar angle, azimuth, radius) per drain hole, the
    angles of its centre on the bowl (polar from the bottom pole; azimuth 0 toward local +x, the
    far side from the handle), its radius on the mid surface in metres."""

    bowl_radius: float = 0.076
    thickness: float = 0.006
    rim_angle: float = math.pi / 2
    handle_length: float = 0.204
    handle_width: float = 0.014
    handle_tilt: float = 0.0
    segments: int = 64
    rings: int = 24
    holes: tuple = ()
    voxel_size: float = 0.0035
    padding: float = 0.02

    @classmethod
    def from_config(cls, cfg: dict, where: str = "ladle") -> "LadleSpec":
        """From the task config's `ladle:` section, by the project's configuration mechanism
        (fluidsim.configtools.build: unknown keys listed, types checked), then `check`."""
        from fluidsim.configtools import ConfigError, build

        holes = cfg.get("holes") or []
        try:
            holes = tuple(tuple(float(v) for v in h) for h in holes)
        except (TypeError, ValueError):
            holes = None
        if holes is None or any(len(h) != 3 for h in holes):
            raise ConfigError(f"config key '{where}.holes' must be a list of [polar_angle, azimuth, radius], "
                              f"got {cfg.get('holes')!r}")
        spec = build(cls, {**cfg, "holes": holes}, f"{where}.")
        spec.check(where)
        return spec

    def check(self, where: str = "ladle") -> None:
        """Raise ValueError naming the parameter whose value gives no watertight ladle."""
        def bad(name, why):
            raise ValueError(f"{where}.{name}={getattr(self, name)!r}: {why}; no watertight ladle mesh")
        for name in ("bowl_radius", "thickness", "handle_length", "handle_width", "voxel_size", "padding"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                bad(name, "must be a positive number of metres")
        if self.thickness >= 0.5 * self.bowl_radius:
            bad("thickness", f"must be under half the bowl radius ({self.bowl_radius})")
        if not (0.2 < self.rim_angle < 0.95 * math.pi):
            bad("rim_angle", "must lie in (0.2, 0.95 pi) rad")
        if not (-0.45 * math.pi < self.handle_tilt < 0.45 * math.pi):
            bad("handle_tilt", "must lie in (-0.45 pi, 0.45 pi) rad")
        for name, lo in (("segments", 12), ("rings", 4)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                bad(name, f"must be an integer of at least {lo}")
        rim_r = self.mid_radius * math.sin(self.rim_angle)
        if self.handle_width >= 0.5 * math.pi * rim_r:
            bad("handle_width", f"must be under a quarter of the rim's circumference ({0.5 * math.pi * rim_r:.3f} m)")
        if self.handle_width < 1.5 * 2 * math.pi * rim_r / self.segments:
            bad("handle_width", f"must span at least 1.5 azimuth cells ({3 * math.pi * rim_r / self.segments:.4f} m)"
                                " of the rim")
        for k, (polar, azimuth, radius) in enumerate(self.holes):
            if not (radius > 0 and math.isfinite(radius)):
                raise ValueError(f"{where}.holes[{k}] radius {radius!r} must be positive; no watertight ladle mesh")
            # the hole must stay clear of the pole fan and of the rim strip
            cap = (radius / self.mid_radius)
            if polar - cap <= self.rim_angle / self.rings or polar + cap >= self.rim_angle - self.rim_angle / self.rings:
                raise ValueError(f"{where}.holes[{k}] (polar angle {polar}, radius {radius}) must lie between the "
                                 f"bottom pole and the rim (polar angles {self.rim_angle / self.rings:.3f}.."
                                 f"{self.rim_angle - self.rim_angle / self.rings:.3f} rad, its edge included); "
                                 "no watertight ladle mesh")

    @property
    def mid_radius(self) -> float:
        return self.bowl_radius - 0.5 * self.thickness

    @property
    def handle_direction(self) -> np.ndarray:
        """Unit vector from the handle's foot to the pivot, in the bowl frame (outward is -x)."""
        return np.array([-math.sin(self.handle_tilt), math.cos(self.handle_tilt), 0.0])

    @property
    def bowl_center(self) -> np.ndarray:
        """Centre of the bowl's sphere in the ladle's local frame (pivot at the origin), m."""
        return -self._pivot_in_bowl_frame()

    def _pivot_in_bowl_frame(self) -> np.ndarray:
        rim_r = self.mid_radius * math.sin(self.rim_angle)
        rim_y = -self.mid_radius * math.cos(self.rim_angle)
        foot = np.array([-rim_r, rim_y, 0.0])
        return foot + self.handle_length * self.handle_direction


def _azimuths(spec: LadleSpec) -> tuple[np.ndarray, int, int]:
    """Azimuth grid (rad, increasing, periodic) with break points at the handle's edges; the
    handle spans cells [h0, h1) around azimuth pi (local -x, the pivot's side)."""
    rim_r = spec.mid_radius * math.sin(spec.rim_angle)
    half = 0.5 * spec.handle_width / rim_r
    uniform = np.linspace(0.0, 2 * math.pi, spec.segments, endpoint=False)
    step = 2 * math.pi / spec.segments
    keep = np.abs(uniform - math.pi) > half + 0.3 * step
    inside = np.abs(uniform - math.pi) < half - 0.3 * step
    phi = np.sort(np.concatenate([uniform[keep | inside], [math.pi - half, math.pi + half]]))
    h0 = int(np.flatnonzero(np.isclose(phi, math.pi - half))[0])
    h1 = int(np.flatnonzero(np.isclose(phi, math.pi + half))[0])
    return phi, h0, h1


def ladle_mesh(spec: LadleSpec):
    """The ladle as a watertight trimesh.Trimesh in its local frame (see the module docstring)."""
    import trimesh

    spec.check()
    phi, h0, h1 = _azimuths(spec)
    n_phi, n_th = len(phi), spec.rings
    theta = np.linspace(0.0, spec.rim_angle, n_th + 1)[1:]          # ring i: polar angle theta[i]
    r_out, r_in = spec.bowl_radius, spec.bowl_radius - spec.thickness

    def ring_points(radius):
        st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
        return radius * np.stack([st * np.cos(phi), -ct * np.ones_like(phi), st * np.sin(phi)], -1)

    outer, inner = ring_points(r_out), ring_points(r_in)            # (n_th, n_phi, 3)
    verts = [np.array([[0.0, -r_out, 0.0], [0.0, -r_in, 0.0]]), outer.reshape(-1, 3), inner.reshape(-1, 3)]
    pole_out, pole_in = 0, 1
    base_out, base_in = 2, 2 + n_th * n_phi

    def vo(i, j):
        return base_out + i * n_phi + (j % n_phi)

    def vi(i, j):
        return base_in + i * n_phi + (j % n_phi)

    # cells (i, j) between rings i and i + 1, azimuths j and j + 1; the drain holes remove some
    mid_cells = np.stack(np.meshgrid(0.5 * (theta[:-1] + theta[1:]), 0.5 * (phi + np.roll(phi, -1) + (
        np.arange(n_phi) == n_phi - 1) * 2 * math.pi), indexing="ij"), -1)
    removed = np.zeros((n_th - 1, n_phi), bool)
    for polar, azimuth, radius in spec.holes:
        c = np.array([math.sin(polar) * math.cos(azimuth), -math.cos(polar), math.sin(polar) * math.sin(azimuth)])
        t, p = mid_cells[..., 0], mid_cells[..., 1]
        dirs = np.stack([np.sin(t) * np.cos(p), -np.cos(t), np.sin(t) * np.sin(p)], -1)
        angle = np.arccos(np.clip(dirs @ c, -1.0, 1.0))
        hole = angle * spec.mid_radius < radius
        if not hole.any():
            raise ValueError(f"ladle.holes: a hole of radius {radius} m at polar angle {polar} covers no cell of "
                             f"the bowl's grid; raise its radius or ladle.rings / ladle.segments")
        removed |= hole
    faces = []
    for j in range(n_phi):                                           # pole fans
        faces.append((pole_out, vo(0, j), vo(0, j + 1)))
        faces.append((pole_in, vi(0, j + 1), vi(0, j)))
    for i in range(n_th - 1):
        for j in range(n_phi):
            if removed[i, j]:
                continue
            a, b, c, d = vo(i, j), vo(i, j + 1), vo(i + 1, j + 1), vo(i + 1, j)
            faces += [(a, d, c), (a, c, b)]                          # outward: d(theta) x d(phi)
            a, b, c, d = vi(i, j), vi(i, j + 1), vi(i + 1, j + 1), vi(i + 1, j)
            faces += [(a, b, c), (a, c, d)]                          # the inner surface, reversed
    # hole walls: each edge P -> Q of a removed cell's outward loop whose neighbouring cell is kept
    # (the pole fan and the rim strip count as kept) gets the quad vo(P) vo(Q) vi(Q) vi(P)
    for i, j in zip(*np.nonzero(removed)):
        for p, q, (ni, nj) in (((i, j), (i + 1, j), (i, j - 1)), ((i + 1, j), (i + 1, j + 1), (i + 1, j)),
                               ((i + 1, j + 1), (i, j + 1), (i, j + 1)), ((i, j + 1), (i, j), (i - 1, j))):
            if 0 <= ni < n_th - 1 and removed[ni, nj % n_phi]:
                continue
            faces += [(vo(*p), vo(*q), vi(*q)), (vo(*p), vi(*q), vi(*p))]
    top = n_th - 1
    # the rim strip, except the handle's cells
    for j in range(n_phi):
        if h0 <= j < h1:
            continue
        a, b, c, d = vo(top, j), vo(top, j + 1), vi(top, j + 1), vi(top, j)
        faces += [(b, a, d), (b, d, c)]
    # the handle: the loop around its rim cells, extruded along the handle direction and capped
    loop = [vo(top, j) for j in range(h0, h1 + 1)] + [vi(top, j) for j in range(h1, h0 - 1, -1)]
    all_verts = np.concatenate(verts)
    foot = all_verts[loop]
    shift = spec.handle_length * spec.handle_direction
    m = len(loop)
    # rings along the handle about one rim cell apart, so that no triangle is long
    levels = max(1, int(math.ceil(spec.handle_length / (2 * math.pi * spec.mid_radius * math.sin(spec.rim_angle)
                                                        / spec.segments))))
    first = len(all_verts)
    rings = [foot + (lv / levels) * shift for lv in range(1, levels + 1)]
    cap_centre = first + levels * m
    # the cap's centre, the pivot: on the handle's axis, over the middle of the rim at azimuth pi
    all_verts = np.concatenate([all_verts, *rings, [spec._pivot_in_bowl_frame()]])
    index = [loop] + [list(range(first + lv * m, first + (lv + 1) * m)) for lv in range(levels)]
    for lv in range(levels):
        lo, hi = index[lv], index[lv + 1]
        for k in range(m):
            a, b, ta, tb = lo[k], lo[(k + 1) % m], hi[k], hi[(k + 1) % m]
            faces += [(a, ta, tb), (a, tb, b)]
    top_ring = index[-1]
    for k in range(m):
        faces.append((cap_centre, top_ring[(k + 1) % m], top_ring[k]))
    pivot = all_verts[cap_centre].copy()
    mesh = trimesh.Trimesh(all_verts - pivot, np.asarray(faces, np.int64), process=False)
    if mesh.volume < 0:
        mesh.invert()
    if not mesh.is_watertight or not mesh.is_winding_consistent:
        raise ValueError(f"ladle: the parameters {spec} give a mesh that is not watertight (a hole of "
                         "ladle.holes touching another or the rim, or too few ladle.segments / ladle.rings)")
    return mesh


def ladle_sdf(spec: LadleSpec, name: str = "ladle"):
    """The ladle as a fluidsim.MeshSDF (voxel grid of `voxel_size` m), pivot at its local origin."""
    from fluidsim import MeshSDF

    return MeshSDF(ladle_mesh(spec), voxel_size=spec.voxel_size, padding=spec.padding, name=name,
                   pivot_local=(0.0, 0.0, 0.0))
