"""Motion validity: does a tool at a proposed pose intersect another tool or the floor?

Exact for boxes and containers (each is a union of oriented boxes, tested by the separating-axis
theorem: all parts of a shape share its rotation, so the 15 candidate axes are shared by every
part pair and one vectorised numpy test covers them all), exact for spheres against boxes and
spheres, and approximate (surface samples against the other shape's SDF) when a mesh is involved.
Tasks call it several times per inner step to clip a move to its largest legal fraction, so it is
kept to a few numpy calls. Poses are 4x4 T_world_local, metres.

Solids against solids, on the host; how fluid particles collide with solids (per particle, in
Taichi, inside the solver's kernels) is `fluidsim.boundary`.
"""
from __future__ import annotations

import itertools

import numpy as np

from .shapes import Box, BoxContainer, OrientedBox, Shape, Sphere
from .transforms import transform_points


_PART_ARRAYS: dict = {}


def _box_parts(shape: Shape) -> list[OrientedBox] | None:
    if isinstance(shape, (BoxContainer, Box)):
        return shape.parts()
    return None


def _part_arrays(shape: Shape):
    """(centres (P, 3), halves (P, 3)) of a box-built shape in its own frame (cached per shape)."""
    if shape not in _PART_ARRAYS:
        parts = shape.parts()
        _PART_ARRAYS[shape] = (np.array([p.center for p in parts]), np.array([p.half for p in parts]))
    return _PART_ARRAYS[shape]


def box_parts_overlap(shape_a: Shape, pose_a, shape_b: Shape, pose_b, margin: float = 0.0) -> bool:
    """Separating-axis test of every part of one box-built shape against every part of another."""
    (ca, ha), (cb, hb) = _part_arrays(shape_a), _part_arrays(shape_b)
    ra, rb = pose_a[:3, :3], pose_b[:3, :3]
    ca = ca @ ra.T + pose_a[:3, 3]
    cb = cb @ rb.T + pose_b[:3, 3]
    cross = np.cross(ra.T[:, None, :], rb.T[None, :, :]).reshape(9, 3)
    norms = np.linalg.norm(cross, axis=1)
    keep = norms > 1e-9
    axes = np.concatenate([ra.T, rb.T, cross[keep] / norms[keep, None]])       # (K, 3)
    reach_a = ha @ np.abs(ra.T @ axes.T)                                         # (Pa, K)
    reach_b = hb @ np.abs(rb.T @ axes.T)                                         # (Pb, K)
    dist = np.abs((cb[None, :, :] - ca[:, None, :]) @ axes.T)                   # (Pa, Pb, K)
    separated = np.any(dist >= reach_a[:, None, :] + reach_b[None, :, :] - margin, axis=2)
    return not bool(np.all(separated))


def obb_overlap(c1, r1, h1, c2, r2, h2, margin: float = 0.0) -> bool:
    """Separating-axis test of two oriented boxes (centre, rotation columns = axes, half extents).

    True when they overlap by more than `margin` (m); touching faces do not count as overlap.
    The one-pair reference that `box_parts_overlap` vectorises.
    """
    axes = [r1[:, i] for i in range(3)] + [r2[:, i] for i in range(3)]
    for i, j in itertools.product(range(3), range(3)):
        a = np.cross(r1[:, i], r2[:, j])
        norm = np.linalg.norm(a)
        if norm > 1e-9:
            axes.append(a / norm)
    d = c2 - c1
    for axis in axes:
        ra = np.sum(h1 * np.abs(r1.T @ axis))
        rb = np.sum(h2 * np.abs(r2.T @ axis))
        if abs(d @ axis) >= ra + rb - margin:
            return False
    return True


def _sphere_box_overlap(center, radius, c, r, h, margin) -> bool:
    local = r.T @ (center - c)
    nearest = np.clip(local, -h, h)
    return float(np.linalg.norm(local - nearest)) < radius - margin


def shapes_intersect(shape_a: Shape, pose_a, shape_b: Shape, pose_b, margin: float = 0.0,
                     sample_spacing: float = 0.005) -> bool:
    """True when the two posed solids overlap (by more than `margin` metres)."""
    pose_a, pose_b = np.asarray(pose_a, float), np.asarray(pose_b, float)
    # Broad phase: bounding spheres about the local origins.
    gap = np.linalg.norm(pose_a[:3, 3] - pose_b[:3, 3])
    if gap > shape_a.bounding_radius() + shape_b.bounding_radius():
        return False
    parts_a, parts_b = _box_parts(shape_a), _box_parts(shape_b)
    if parts_a is not None and parts_b is not None:
        return box_parts_overlap(shape_a, pose_a, shape_b, pose_b, margin)
    if isinstance(shape_a, Sphere) and parts_b is not None:
        return any(_sphere_box_overlap(pose_a[:3, 3], shape_a.radius, transform_points(pose_b, p.center[None])[0],
                                       pose_b[:3, :3], p.half, margin) for p in parts_b)
    if isinstance(shape_b, Sphere) and parts_a is not None:
        return shapes_intersect(shape_b, pose_b, shape_a, pose_a, margin, sample_spacing)
    if isinstance(shape_a, Sphere) and isinstance(shape_b, Sphere):
        return gap < shape_a.radius + shape_b.radius - margin
    # Approximate: surface samples of each against the other's SDF.
    for s1, p1, s2, p2 in ((shape_a, pose_a, shape_b, pose_b), (shape_b, pose_b, shape_a, pose_a)):
        pts_world = transform_points(p1, s1.surface_samples(sample_spacing))
        inv = np.linalg.inv(p2)
        if np.any(s2.sdf(transform_points(inv, pts_world)) < -margin):
            return True
    return False


def lowest_point(shape: Shape, pose, sample_spacing: float = 0.005) -> float:
    """Lowest world y of the posed solid (exact for boxes and spheres)."""
    pose = np.asarray(pose, float)
    parts = _box_parts(shape)
    if parts is not None:
        signs = np.array(list(itertools.product((-1, 1), repeat=3)), float)
        corners = np.concatenate([p.center + signs * p.half for p in parts])
        return float(transform_points(pose, corners)[:, 1].min())
    if isinstance(shape, Sphere):
        return float(pose[1, 3] - shape.radius)
    return float(transform_points(pose, shape.surface_samples(sample_spacing))[:, 1].min())
