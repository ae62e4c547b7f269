"""Observations of a tool task: the segmented point cloud, tool pose, pivot, state, images.

The cloud comes from `fluidsim`'s camera (depth + object ids, back-projected, at most
`max_points` by a seeded uniform subsample). Class i of the cloud is object `objects[i]`; class 0
is the controlled tool. Water may be the ground-truth particle positions (`water: particles`, the
paper's PourWater setting) or what the camera sees (`water: camera`). World frame, metres, float32.

Videos (`Observer.video_frame`) are drawn by the video camera (`video_camera`: its own pose,
size and style, see `make_video_camera`); they never change what is observed.

Also here: the Gymnasium spaces of variable-size clouds (no padding: a cloud has M <= max_points).
"""
from __future__ import annotations

import numpy as np
from gymnasium import spaces

from fluidsim.camera import Camera
from fluidsim.configtools import ConfigError
from fluidsim.pointcloud import CloudSpec, build_cloud
from fluidsim.render import VIDEO_STYLES, renderer_for

OBSERVATION_KEYS = ("camera", "video_camera", "max_points", "water", "water_occludes", "tool_mode",
                    "allow_empty_tool", "images")
VIDEO_SIZE_RANGE = (16, 4096)   # pixels per side of a video frame; even, for MP4's 4:2:0 colour


class CloudSpace(spaces.Space):
    """(M, *tail) arrays of `dtype` with 0 <= M <= max_points and values in [low, high]."""

    def __init__(self, max_points: int, tail: tuple, dtype, low=-np.inf, high=np.inf, seed=None):
        super().__init__(None, dtype, seed)
        self.max_points, self.tail, self.low, self.high = int(max_points), tuple(tail), low, high

    def contains(self, x) -> bool:
        return (isinstance(x, np.ndarray) and x.dtype == self.dtype and x.ndim == 1 + len(self.tail)
                and x.shape[1:] == self.tail and x.shape[0] <= self.max_points
                and bool(np.all((x >= self.low) & (x <= self.high))))

    def sample(self, mask=None, probability=None):
        m = int(self.np_random.integers(1, self.max_points + 1))
        if np.issubdtype(self.dtype, np.integer):
            return self.np_random.integers(self.low, self.high + 1, (m, *self.tail)).astype(self.dtype)
        return self.np_random.uniform(-1.0, 1.0, (m, *self.tail)).astype(self.dtype)

    @property
    def is_np_flattenable(self) -> bool:
        return False

    def __repr__(self) -> str:
        return f"CloudSpace(M<={self.max_points}, tail={self.tail}, dtype={self.dtype})"


def make_camera(cfg: dict) -> Camera:
    """The task camera from its config: `look_at` (with an optional `up`, needed looking straight
    down) or FleX `yaw`/`pitch` (rad), fov, size."""
    w, h = int(cfg["width"]), int(cfg["height"])
    if "look_at" in cfg:
        return Camera(tuple(cfg["position"]), tuple(cfg["look_at"]), float(cfg["fov_y_deg"]), w, h,
                      up=tuple(cfg.get("up", (0.0, 1.0, 0.0))))
    return Camera.from_angles(tuple(cfg["position"]), float(cfg["yaw"]), float(cfg["pitch"]),
                              float(cfg["fov_y_deg"]), w, h)


def make_video_camera(cfg: dict) -> tuple[Camera, str]:
    """(camera, style) of the videos from `observation.video_camera` (None: the observation camera
    `camera`, style liquid): a camera config as `make_camera` reads it, whose width and height are
    the frame size (even, in VIDEO_SIZE_RANGE) and whose `style` is one of
    `fluidsim.render.VIDEO_STYLES`. A setting that cannot be rendered is a ConfigError naming it."""
    where = "observation.video_camera" if cfg.get("video_camera") else "observation.camera"
    video = dict(cfg.get("video_camera") or cfg["camera"])
    style = video.pop("style", "liquid")
    if style not in VIDEO_STYLES:
        raise ConfigError(f"config key '{where}.style' must be one of {', '.join(VIDEO_STYLES)}, got {style!r}")
    lo, hi = VIDEO_SIZE_RANGE
    for key in ("width", "height"):
        value = video.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi or value % 2:
            raise ConfigError(f"config key '{where}.{key}' must be an even number of pixels in [{lo}, {hi}], "
                              f"got {value!r}")
    try:
        return make_camera(video), style
    except KeyError as e:
        raise ConfigError(f"config key '{where}' lacks {e}: give position with look_at, or yaw and pitch") from None
    except (TypeError, ValueError) as e:
        raise ConfigError(f"config key '{where}' is not a camera that can render: {e}") from None


class Observer:
    """Builds the observation dict of a world. `objects`: object id per class (class 0 = tool).

    water_id: the object id of the fluid (its class may come from particles instead of pixels).
    """

    def __init__(self, world, cfg: dict, objects: tuple[int, ...], water_id: int | None, state_size: int):
        unknown = sorted(set(cfg) - set(OBSERVATION_KEYS))
        if unknown:
            raise KeyError(f"unknown observation key(s) {unknown}; valid keys: {sorted(OBSERVATION_KEYS)}")
        if cfg["water"] not in ("particles", "camera"):
            raise ValueError(f"observation.water must be 'particles' or 'camera', got {cfg['water']!r}")
        self.world, self.cfg = world, cfg
        self.camera = make_camera(cfg["camera"])
        # Videos may use another view than the observation camera (a larger, frontal one).
        self.video_camera, self.video_style = make_video_camera(cfg)
        self.renderer = renderer_for(world, max(self.video_camera.width, self.camera.width),
                                     max(self.video_camera.height, self.camera.height))
        self.spec = CloudSpec(objects=tuple(objects), max_points=int(cfg["max_points"]),
                              water_from_particles=(cfg["water"] == "particles" and water_id in objects),
                              tool_mode=cfg["tool_mode"], allow_empty_tool=bool(cfg["allow_empty_tool"]))
        self.images = bool(cfg["images"])
        self.water_occludes = bool(cfg.get("water_occludes", True))
        self.state_size = state_size
        self.space = self._space()

    def _space(self) -> spaces.Dict:
        n = self.spec.max_points
        d = {"points": CloudSpace(n, (3,), np.float32),
             "classes": CloudSpace(n, (), np.int64, 0, self.spec.num_classes - 1),
             "tool_pose": spaces.Box(-np.inf, np.inf, (4, 4), np.float32),
             "pivot": spaces.Box(-np.inf, np.inf, (3,), np.float32),
             "state": spaces.Box(-np.inf, np.inf, (self.state_size,), np.float32)}
        if self.images:
            h, w = self.camera.height, self.camera.width
            d["rgb"] = spaces.Box(0, 255, (h, w, 3), np.uint8)
            d["depth"] = spaces.Box(0.0, np.inf, (h, w), np.float32)
            d["seg"] = spaces.Box(0, np.iinfo(np.int32).max, (h, w), np.int32)
        return spaces.Dict(d)

    def observe(self, rng: np.random.Generator, tool_pose: np.ndarray, pivot: np.ndarray,
                state: np.ndarray) -> tuple[dict, bool]:
        """(observation dict, tool_visible)."""
        frame = self._render_cloud_frame()
        cloud = build_cloud(frame, self.spec, rng, world=self.world)
        obs = {"points": cloud.points.astype(np.float32), "classes": cloud.classes.astype(np.int64),
               "tool_pose": np.asarray(tool_pose, np.float32), "pivot": np.asarray(pivot, np.float32),
               "state": np.asarray(state, np.float32)}
        if self.images:
            obs.update(rgb=frame.rgb, depth=frame.depth, seg=frame.ids)
        return obs, cloud.tool_visible

    def _render_cloud_frame(self):
        """The observation camera's frame; with `water_occludes: false` without the water, so the
        cloud's objects are seen through it, as in the paper's ScoopBall."""
        self.renderer.world = self.world      # the renderer is shared by the Worlds of one capacity
        return self.renderer.render(self.camera, rgb=self.images, fluid=self.water_occludes)

    def video_frame(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the video camera, in the video style."""
        self.renderer.world = self.world
        return self.renderer.video_frame(self.video_camera, self.video_style)
