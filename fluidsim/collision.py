"""Motion validity: does a tool at a proposed pose intersect another tool or the floor?

Exact for boxes and containers (each is a union of oriented boxes; boxes are tested pairwise by
the separating-axis theorem), exact for spheres against boxes and spheres, and approximate
(surface samples against the other shape's SDF) when a mesh is involved. Tasks use it to clip a
move to its largest legal fraction. Poses are 4x4 T_world_local, metres.
"""
from __future__ import annotations

import itertools

import numpy as np

from .shapes import Box, BoxContainer, OrientedBox, Shape, Sphere
from .transforms import transform_points


def _box_parts(shape: Shape) -> list[OrientedBox] | None:
    if isinstance(shape, (BoxContainer, Box)):
        return shape.parts()
    return None


def obb_overlap(c1, r1, h1, c2, r2, h2, margin: float = 0.0) -> bool:
    """Separating-axis test of two oriented boxes (centre, rotation columns = axes, half extents).

    True when they overlap by more than `margin` (m); touching faces do not count as overlap.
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
        for pa in parts_a:
            ca, ra = transform_points(pose_a, pa.center[None])[0], pose_a[:3, :3]
            for pb in parts_b:
                cb, rb = transform_points(pose_b, pb.center[None])[0], pose_b[:3, :3]
                if obb_overlap(ca, ra, pa.half, cb, rb, pb.half, margin):
                    return True
        return False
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
