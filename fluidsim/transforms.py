"""Rigid transforms in numpy: rotation vectors, 4x4 poses, SE(3) deltas about a pivot.

Conventions: a pose is T_world_local (4x4, float64); a rotation vector is axis * angle (rad).
A delta (t, r) about a pivot p moves a point q to exp(r) (q - p) + p + t (world frame, metres):
`delta_motion` is the one statement of that rule; the tool's pose update (`apply_delta`), the
flow of its points (fluidsim.pointcloud.tool_flow: the env's and the dataset's flow labels) and
the learner's ground-truth motion (tfn.data) all come from it.
"""
from __future__ import annotations

import math

import numpy as np

_EYE3 = np.eye(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def rotvec_to_matrix(rotvec) -> np.ndarray:
    """Rodrigues' formula: (3,) rotation vector -> (3, 3) rotation matrix.

    In Python floats, one array built at the end: this runs several times per inner step for every
    tool, and numpy's fixed per-call cost on 3x3 arrays would dominate it."""
    x, y, z = (float(v) for v in np.asarray(rotvec, dtype=np.float64).reshape(3))
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return np.array([[1.0, -z, y], [z, 1.0, -x], [-y, x, 1.0]])
    x, y, z = x / angle, y / angle, z / angle
    s, c = math.sin(angle), math.cos(angle)
    t = 1.0 - c
    # R = c I + s [a]x + (1 - c) a a^T
    return np.array([[c + t * x * x, t * x * y - s * z, t * x * z + s * y],
                     [t * x * y + s * z, c + t * y * y, t * y * z - s * x],
                     [t * x * z - s * y, t * y * z + s * x, c + t * z * z]])


def matrix_to_rotvec(rotation) -> np.ndarray:
    """(3, 3) rotation matrix -> (3,) rotation vector, stable near 0 and pi."""
    m = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m.tolist()
    cos = min(1.0, max(-1.0, (m00 + m11 + m22 - 1.0) / 2.0))
    angle = math.acos(cos)
    vee = np.array([m21 - m12, m02 - m20, m10 - m01])
    if angle < 1e-6:
        return 0.5 * vee
    if math.pi - angle < 1e-4:
        # Near pi: axis from the symmetric part, sign from the antisymmetric part.
        b = (m + np.eye(3)) / 2.0
        axis = np.sqrt(np.clip(np.diag(b), 0.0, None))
        i = int(np.argmax(axis))
        axis = b[i] / axis[i]
        axis /= np.linalg.norm(axis)
        if np.dot(axis, vee) < 0:
            axis = -axis
        return axis * angle
    return vee * (angle / (2.0 * math.sin(angle)))


def make_pose(rotation=None, position=None) -> np.ndarray:
    """4x4 pose from a rotation (3x3 matrix or (3,) rotation vector) and a position (3,)."""
    pose = np.eye(4)
    if rotation is not None:
        rot = np.asarray(rotation, dtype=np.float64)
        pose[:3, :3] = rotvec_to_matrix(rot) if rot.shape == (3,) else rot.reshape(3, 3)
    if position is not None:
        pose[:3, 3] = np.asarray(position, dtype=np.float64).reshape(3)
    return pose


def check_pose(pose, what: str = "pose") -> np.ndarray:
    """Validate a 4x4 rigid pose (finite, orthonormal rotation, det +1); return it as float64.

    The tolerances are np.allclose's (|a - b| <= atol + 1e-5 |b|), written out: allclose itself
    is slow for 4x4 arrays, and a pose is checked every inner step."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (4, 4):
        raise ValueError(f"{what} must be a 4x4 matrix, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{what} contains NaN or infinite values")
    rot = p[:3, :3]
    if not (np.abs(rot @ rot.T - _EYE3) <= 1e-4 + 1e-5 * _EYE3).all() or np.linalg.det(rot) < 0:
        raise ValueError(f"{what} has a rotation block that is not a proper rotation")
    if not (np.abs(p[3] - _LAST_ROW) <= 1e-8 + 1e-5 * _LAST_ROW).all():
        raise ValueError(f"{what} last row must be [0, 0, 0, 1]")
    return p


def delta_motion(delta, pivot) -> tuple[np.ndarray, np.ndarray]:
    """The SE(3) delta [tx, ty, tz, rx, ry, rz] about the world point `pivot` as the map
    q -> R q + t0 (world frame, metres, float64): R = exp(r), t0 = pivot + t - R pivot, i.e. a
    point q moves to R (q - pivot) + pivot + t. Returns (R (3, 3), t0 (3,))."""
    d = np.asarray(delta, np.float64).reshape(-1)
    c = np.asarray(pivot, np.float64).reshape(-1)
    # d @ d is finite exactly when every entry is (and |d| < 1e154): one numpy call, not two, on
    # the simulator's per-substep path
    if d.shape != (6,) or not math.isfinite(float(d @ d)):
        raise ValueError(f"delta must be 6 finite numbers [t, rotvec], got {delta!r}")
    if c.shape != (3,):
        raise ValueError(f"pivot must be 3 numbers, got {pivot!r}")
    rot = rotvec_to_matrix(d[3:])
    return rot, (c + d[:3]) - rot @ c


def apply_delta(pose, pivot_local, delta) -> np.ndarray:
    """Apply an SE(3) delta [tx, ty, tz, rx, ry, rz] (world frame, about the pivot) to a pose:
    the new pose is the motion q -> R q + t0 of `delta_motion` about the pivot's world position
    composed with the old one.

    pivot_local: the pivot in the tool's own frame. Returns the new 4x4 pose.
    """
    pose = np.asarray(pose, dtype=np.float64)
    motion = np.eye(4)
    motion[:3, :3], motion[:3, 3] = delta_motion(delta, pose[:3, :3] @ np.asarray(pivot_local, float) + pose[:3, 3])
    return motion @ pose


def delta_between(pose_a, pose_b, pivot_local) -> np.ndarray:
    """The delta [t, r] about the pivot that takes pose_a to pose_b (inverse of `apply_delta`)."""
    pose_a, pose_b = np.asarray(pose_a, float), np.asarray(pose_b, float)
    pl = np.asarray(pivot_local, float)
    t = (pose_b[:3, :3] @ pl + pose_b[:3, 3]) - (pose_a[:3, :3] @ pl + pose_a[:3, 3])
    r = matrix_to_rotvec(pose_b[:3, :3] @ pose_a[:3, :3].T)
    return np.concatenate([t, r])


def interpolate_pose(pose_a, pose_b, alpha: float, pivot_local=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Pose a fraction alpha of the way from a to b: the pivot moves on a straight line and the
    rotation about it follows the geodesic (the motion a constant delta about the pivot makes)."""
    return apply_delta(pose_a, pivot_local, alpha * delta_between(pose_a, pose_b, pivot_local))


def invert_pose(pose) -> np.ndarray:
    pose = np.asarray(pose, float)
    inv = np.eye(4)
    inv[:3, :3] = pose[:3, :3].T
    inv[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
    return inv


def transform_points(pose, points) -> np.ndarray:
    """Apply a 4x4 pose to (N, 3) points."""
    pose = np.asarray(pose, float)
    return np.asarray(points, float) @ pose[:3, :3].T + pose[:3, 3]
