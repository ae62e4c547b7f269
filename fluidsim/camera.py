"""A pinhole depth camera: where it is, where it looks, and its intrinsic and extrinsic matrices.

World frame y-up, metres. The camera frame follows the OpenCV convention: x to the right of the
image, y down the image, z along the optical axis (forward). Depth is the camera-frame z of a point
(metres along the optical axis, not the length of the ray).

Pixels: column u in [0, W), row v in [0, H), row 0 at the top of the image. Pixel (u, v) covers
[u, u+1) x [v, v+1) and is sampled at its centre (u + 0.5, v + 0.5). The principal point is the
image centre (cx, cy) = (W/2, H/2). Square pixels: fx = fy = H / (2 tan(fov_y / 2)) from the
vertical field of view, which for the square images the tasks use (SoftGym: 128 x 128) is the
fx = fy = W / (2 tan(fov / 2)) of SoftGym. A point at camera coordinates (x, y, z), z > 0, lands at
u = fx x / z + cx, v = fy y / z + cy (continuous coordinates; its pixel is floor(u), floor(v)).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def _finite_vec3(value, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,):
        raise ValueError(f"Camera {name} must be 3 numbers, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"Camera {name} must be finite, got {tuple(v)}")
    return v


@dataclass(frozen=True)
class Camera:
    """Pinhole camera at `position` looking at `look_at` (world, m), `up` the world up (y).

    fov_y_deg: vertical field of view (degrees, 0 < fov < 180). width, height: pixels (>= 1).
    up fixes the roll: the image's up direction is `up` projected onto the image plane. A camera
    looking straight down must pass another up, e.g. up=(0, 0, -1) (image top toward -z).
    Built either directly or by `Camera.from_angles` (FleX/SoftGym yaw and pitch).
    """

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    fov_y_deg: float = 45.0
    width: int = 128
    height: int = 128
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    _rotation_cw: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pos = _finite_vec3(self.position, "position")
        target = _finite_vec3(self.look_at, "look_at")
        up = _finite_vec3(self.up, "up")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"Camera {name} must be a positive integer number of pixels, got {value!r}")
        fov = self.fov_y_deg
        if not (isinstance(fov, (int, float, np.floating)) and math.isfinite(fov) and 0.0 < fov < 180.0):
            raise ValueError(f"Camera fov_y_deg must lie in (0, 180) degrees, got {fov!r}")
        forward = target - pos
        dist = float(np.linalg.norm(forward))
        if dist < 1e-9:
            raise ValueError(f"Camera look_at {tuple(target)} equals its position: no viewing direction")
        forward /= dist
        right = np.cross(forward, up)  # camera +x
        if np.linalg.norm(right) < 1e-6 * max(1.0, float(np.linalg.norm(up))):
            raise ValueError(f"Camera up {tuple(up)} is zero or parallel to the viewing direction "
                             f"{tuple(np.round(forward, 6))}; pick another up vector")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)  # camera +y (image rows grow downward)
        # Rows of R_cw are the camera axes in world coordinates: x_cam = R_cw (x_world - position).
        object.__setattr__(self, "position", tuple(map(float, pos)))
        object.__setattr__(self, "look_at", tuple(map(float, target)))
        object.__setattr__(self, "up", tuple(map(float, up)))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "fov_y_deg", float(fov))
        object.__setattr__(self, "_rotation_cw", np.stack([right, down, forward]))

    # --- construction ------------------------------------------------------------------------
    @classmethod
    def from_angles(cls, position, yaw: float, pitch: float, fov_y_deg: float = 45.0,
                    width: int = 128, height: int = 128) -> "Camera":
        """The FleX/SoftGym camera: yaw about +y and pitch (rad) give the viewing direction
        (-sin(yaw) cos(pitch), sin(pitch), -cos(yaw) cos(pitch)); pitch < 0 looks down.

        SoftGym's PourWater camera, for example: position (1.2, 1.5, 0.1) (tasks.md; SoftGym's own
        default was x = 1.4), yaw 0.45 pi, pitch -65 degrees: it looks down toward -x at the cups.
        """
        pos = _finite_vec3(position, "position")
        if not (math.isfinite(yaw) and math.isfinite(pitch)):
            raise ValueError(f"Camera yaw and pitch must be finite, got {yaw!r}, {pitch!r}")
        if abs(math.cos(pitch)) < 1e-6:
            raise ValueError("Camera.from_angles: pitch of +-90 degrees leaves the image orientation "
                             "undefined with y up; use Camera(position, look_at, up=...) instead")
        forward = np.array([-math.sin(yaw) * math.cos(pitch), math.sin(pitch), -math.cos(yaw) * math.cos(pitch)])
        return cls(tuple(pos), tuple(pos + forward), fov_y_deg, width, height)

    def resized(self, width: int, height: int) -> "Camera":
        """The same camera (pose, field of view) with another resolution."""
        return Camera(self.position, self.look_at, self.fov_y_deg, width, height, self.up)

    # --- intrinsics --------------------------------------------------------------------------
    @property
    def focal(self) -> float:
        """fx = fy in pixels: H / (2 tan(fov_y / 2))."""
        return self.height / (2.0 * math.tan(math.radians(self.fov_y_deg) / 2.0))

    @property
    def principal_point(self) -> tuple[float, float]:
        """(cx, cy) in continuous pixel coordinates: the image centre (W/2, H/2)."""
        return self.width / 2.0, self.height / 2.0

    def intrinsics(self) -> np.ndarray:
        """K (3x3, float64): [u, v, 1]^T ~ K [x, y, z]^T for camera-frame points."""
        f = self.focal
        cx, cy = self.principal_point
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    # --- extrinsics --------------------------------------------------------------------------
    @property
    def rotation_world_to_camera(self) -> np.ndarray:
        """R_cw (3x3): rows are the camera x (right), y (down), z (forward) axes in world coordinates."""
        return self._rotation_cw.copy()

    @property
    def forward(self) -> np.ndarray:
        """Unit optical axis (world)."""
        return self._rotation_cw[2].copy()

    def world_to_camera(self) -> np.ndarray:
        """T_camera_world (4x4): x_cam = R_cw (x_world - position)."""
        t = np.eye(4)
        t[:3, :3] = self._rotation_cw
        t[:3, 3] = -self._rotation_cw @ np.asarray(self.position)
        return t

    def camera_to_world(self) -> np.ndarray:
        """T_world_camera (4x4), the camera's pose: the inverse of `world_to_camera`."""
        t = np.eye(4)
        t[:3, :3] = self._rotation_cw.T
        t[:3, 3] = self.position
        return t

    # --- geometry ----------------------------------------------------------------------------
    def project(self, points_world) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world points -> ((N, 2) continuous pixel coordinates (u, v), (N,) depth z in m).

        Points behind the camera (z <= 0) get NaN coordinates.
        """
        p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        cam = (p - np.asarray(self.position)) @ self._rotation_cw.T
        z = cam[:, 2]
        cx, cy = self.principal_point
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.focal * cam[:, 0] / z + cx, self.focal * cam[:, 1] / z + cy], axis=1)
        uv[z <= 0] = np.nan
        return uv, z

    def pixel_directions_camera(self) -> np.ndarray:
        """(H, W, 3) float64: camera-frame ray through each pixel centre, scaled so that z = 1
        (a point at depth d on that ray is d times it)."""
        cx, cy = self.principal_point
        u = (np.arange(self.width) + 0.5 - cx) / self.focal
        v = (np.arange(self.height) + 0.5 - cy) / self.focal
        d = np.empty((self.height, self.width, 3))
        d[..., 0] = u[None, :]
        d[..., 1] = v[:, None]
        d[..., 2] = 1.0
        return d

    def backproject(self, depth, mask=None) -> np.ndarray:
        """World points (M, 3) float64 of the pixels where `mask` (H, W) bool is true (default:
        depth > 0), from a depth image (H, W) in metres along the optical axis. Row-major order."""
        depth = np.asarray(depth)
        if depth.shape != (self.height, self.width):
            raise ValueError(f"depth image has shape {depth.shape}, the camera is {self.height}x{self.width} (HxW)")
        if mask is None:
            mask = depth > 0
        rows, cols = np.nonzero(mask)
        z = depth[rows, cols].astype(np.float64)
        cx, cy = self.principal_point
        cam = np.stack([(cols + 0.5 - cx) / self.focal * z, (rows + 0.5 - cy) / self.focal * z, z], axis=1)
        return cam @ self._rotation_cw + np.asarray(self.position)

    def pixel_footprint(self, depth) -> np.ndarray:
        """Side (m) of one pixel's square footprint on a fronto-parallel surface at `depth` (m)."""
        return np.asarray(depth, dtype=np.float64) / self.focal
