"""Segmented point clouds from a rendered `Frame`, their variants, subsampling and tool flow
(the flow of the tool's points under an action, by fluidsim.transforms.delta_motion).

A cloud is world-frame xyz (metres, float32) plus a class index per point. The caller names its
classes as object ids of the id image (`fluidsim.render`): `CloudSpec(objects=(tool_id(0),
tool_id(1), ID_FLUID))` makes class 0 the pixels of tool 0, class 1 those of tool 1, class 2 the
water. Class 0 is always the controlled tool (the convention of `docs/interfaces.md`); a cloud
without a tool point raises `EmptyToolError` unless the spec allows it, in which case the cloud's
`tool_visible` flag is False and the task must act on it. A policy never silently gets no tool.

Variants (the paper's appendix): water from ground-truth particle positions instead of pixels;
the tool as K fixed keypoints of its own frame or as its full unoccluded surface, both moved by its
pose; Gaussian noise on positions; xyz-only (non-segmented) network input via `features`.
Subsampling keeps at most `max_points` (seeded uniform without replacement, or farthest point
sampling); fewer are kept as they are, never padded.
"""
from dataclasses import dataclass

import numpy as np

from .render import ID_FLUID, ID_TOOL0, Frame, object_name
from .shapes import KIND_MESH, Shape
from .transforms import delta_motion

TOOL_CLASS = 0
TOOL_MODES = ("observed", "keypoints", "full")
SAMPLING = ("uniform", "fps")


class EmptyToolError(ValueError):
    """The cloud has no point of the tool (class 0): the camera does not see it."""


@dataclass(frozen=True)
class CloudSpec:
    """What goes into a cloud.

    objects: object id per class, class i <- objects[i]; objects[0] must be a tool (`tool_id(k)`).
    max_points: cap after subsampling (the paper: 2000). sampling: "uniform" (seeded, without
    replacement; the paper's choice) or "fps" (farthest point sampling from a seeded start).
    noise_sigma: std (m) of Gaussian noise added to every kept point (0: none).
    water_from_particles: the ID_FLUID class is the ground-truth particle positions instead of the
    fluid pixels (the original PourWater; the fluid still occludes what is behind it).
    tool_mode: "observed" (the tool pixels, with occlusions), "keypoints" (`num_keypoints` fixed
    points of the tool's own frame, moved by its pose; never dropped by subsampling) or "full"
    (its whole surface sampled every `surface_spacing` m, moved by its pose; no occlusion).
    allow_empty_tool: return a cloud with tool_visible=False instead of raising EmptyToolError.
    """

    objects: tuple[int, ...]
    max_points: int = 2000
    sampling: str = "uniform"
    noise_sigma: float = 0.0
    water_from_particles: bool = False
    tool_mode: str = "observed"
    num_keypoints: int = 10
    surface_spacing: float = 0.01
    allow_empty_tool: bool = False

    def __post_init__(self) -> None:
        objects = tuple(int(o) for o in self.objects)
        object.__setattr__(self, "objects", objects)
        if not objects:
            raise ValueError("CloudSpec.objects is empty: name at least the tool")
        if len(set(objects)) != len(objects):
            raise ValueError(f"CloudSpec.objects {objects} names an object twice")
        if objects[0] < ID_TOOL0:
            raise ValueError(f"CloudSpec.objects[0] must be the controlled tool (tool_id(k) >= {ID_TOOL0}), "
                             f"got {objects[0]} ({object_name(objects[0])})")
        if not (isinstance(self.max_points, (int, np.integer)) and self.max_points >= 1):
            raise ValueError(f"CloudSpec.max_points must be a positive integer, got {self.max_points!r}")
        if self.sampling not in SAMPLING:
            raise ValueError(f"CloudSpec.sampling must be one of {SAMPLING}, got {self.sampling!r}")
        if self.tool_mode not in TOOL_MODES:
            raise ValueError(f"CloudSpec.tool_mode must be one of {TOOL_MODES}, got {self.tool_mode!r}")
        if not (np.isfinite(self.noise_sigma) and self.noise_sigma >= 0):
            raise ValueError(f"CloudSpec.noise_sigma must be >= 0, got {self.noise_sigma!r}")
        if not (isinstance(self.num_keypoints, (int, np.integer)) and 1 <= self.num_keypoints):
            raise ValueError(f"CloudSpec.num_keypoints must be a positive integer, got {self.num_keypoints!r}")
        if self.tool_mode == "keypoints" and self.num_keypoints >= self.max_points:
            raise ValueError(f"CloudSpec: {self.num_keypoints} keypoints leave no room under "
                             f"max_points={self.max_points}")
        if not (np.isfinite(self.surface_spacing) and self.surface_spacing > 0):
            raise ValueError(f"CloudSpec.surface_spacing must be positive, got {self.surface_spacing!r}")

    @property
    def num_classes(self) -> int:
        return len(self.objects)

    @property
    def tool_index(self) -> int:
        """World tool index of the controlled tool (class 0)."""
        return self.objects[0] - ID_TOOL0


@dataclass
class PointCloud:
    """points (M, 3) float32 world m; classes (M,) int64 in [0, num_classes); points are grouped by
    class in class order. tool_visible: class 0 has at least one point. visible_counts (C,): points
    per class before subsampling (pixels, or particles for ground-truth water)."""

    points: np.ndarray
    classes: np.ndarray
    num_classes: int
    tool_visible: bool
    visible_counts: np.ndarray

    def __len__(self) -> int:
        return len(self.points)

    def features(self, segmented: bool = True) -> np.ndarray:
        """Network input: (M, 3 + C) xyz + one-hot class, or (M, 3) xyz only (non-segmented)."""
        if not segmented:
            return self.points.copy()
        onehot = np.zeros((len(self.points), self.num_classes), np.float32)
        onehot[np.arange(len(self.points)), self.classes] = 1.0
        return np.concatenate([self.points, onehot], axis=1)

    def tool_points(self) -> np.ndarray:
        return self.points[self.classes == TOOL_CLASS]


# --- building a cloud -------------------------------------------------------------------------
def build_cloud(frame: Frame, spec: CloudSpec, rng: np.random.Generator, world=None) -> PointCloud:
    """The segmented cloud of `frame` per `spec`; `rng` draws the subsample and the noise.

    `world` (a fluidsim.World) is needed for ground-truth water and the keypoint/full tool modes.
    Raises EmptyToolError when the tool has no point and spec.allow_empty_tool is False.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"build_cloud needs a numpy Generator (np.random.default_rng(seed)), got {type(rng).__name__}")
    needs_world = spec.water_from_particles or spec.tool_mode != "observed"
    if needs_world and world is None:
        raise ValueError(f"CloudSpec(tool_mode={spec.tool_mode!r}, water_from_particles={spec.water_from_particles}) "
                         "needs the world: build_cloud(frame, spec, rng, world=world)")
    if world is not None:
        missing = [o for o in spec.objects if o >= ID_TOOL0 + len(world.tools)]
        if missing:
            raise ValueError(f"CloudSpec names {[object_name(o) for o in missing]} but the world has "
                             f"{len(world.tools)} tool(s)")
    ids = frame.ids
    per_class: list[np.ndarray] = []
    for c, obj in enumerate(spec.objects):
        if obj == ID_FLUID and spec.water_from_particles:
            pts = np.asarray(world.particle_positions(), np.float64)
        elif c == TOOL_CLASS and spec.tool_mode != "observed":
            pts = tool_model_points(world, spec.tool_index, spec.tool_mode, spec.num_keypoints, spec.surface_spacing)
        else:
            pts = frame.camera.backproject(frame.depth, ids == obj)
        per_class.append(pts)
    counts = np.array([len(p) for p in per_class], np.int64)
    if counts[TOOL_CLASS] == 0 and not spec.allow_empty_tool:
        raise EmptyToolError(_empty_tool_message(frame, spec, counts))
    points = np.concatenate(per_class) if per_class else np.zeros((0, 3))
    classes = np.repeat(np.arange(spec.num_classes, dtype=np.int64), counts)
    keep_always = np.zeros(len(points), bool)
    if spec.tool_mode == "keypoints":
        keep_always[: counts[TOOL_CLASS]] = True
    keep = _subsample_with_fixed(points, keep_always, spec.max_points, rng, spec.sampling)
    points, classes = points[keep], classes[keep]
    tool_visible = bool(np.any(classes == TOOL_CLASS))
    if not tool_visible and counts[TOOL_CLASS] > 0 and not spec.allow_empty_tool:
        raise EmptyToolError(f"the subsample of {spec.max_points} points kept none of the {counts[TOOL_CLASS]} "
                             "tool points; raise max_points or pass CloudSpec(allow_empty_tool=True)")
    if spec.noise_sigma > 0:
        points = points + rng.normal(0.0, spec.noise_sigma, points.shape)
    return PointCloud(points=points.astype(np.float32), classes=classes, num_classes=spec.num_classes,
                      tool_visible=tool_visible, visible_counts=counts)


def _empty_tool_message(frame: Frame, spec: CloudSpec, counts: np.ndarray) -> str:
    seen = {object_name(o): int(n) for o, n in zip(*np.unique(frame.ids, return_counts=True))}
    if set(seen) == {"background"}:
        why = "the camera sees nothing at all (every pixel is background): check its position and look_at"
    else:
        why = f"pixels per object in view: {seen}"
    return (f"no point of the tool ({object_name(spec.objects[0])}, class 0) in the cloud: {why}. "
            "A policy must not act on a cloud without its tool; move the camera, or pass "
            "CloudSpec(allow_empty_tool=True) and handle cloud.tool_visible == False")


def _subsample_with_fixed(points, keep_always, max_points, rng, method) -> np.ndarray:
    """Sorted indices: every `keep_always` point plus a subsample of the rest, at most max_points in all."""
    fixed = np.flatnonzero(keep_always)
    free = np.flatnonzero(~keep_always)
    budget = max_points - len(fixed)
    chosen = free[subsample_indices(points[free], budget, rng, method)]
    return np.sort(np.concatenate([fixed, chosen]))


def observe(renderer, camera, spec: CloudSpec, rng: np.random.Generator, rgb: bool = False) -> tuple[PointCloud, Frame]:
    """Render `camera`'s view of the renderer's world and build its cloud: (cloud, frame)."""
    frame = renderer.render(camera, rgb=rgb)
    return build_cloud(frame, spec, rng, world=renderer.world), frame


# --- subsampling ------------------------------------------------------------------------------
def subsample_indices(points, max_points: int, rng: np.random.Generator, method: str = "uniform") -> np.ndarray:
    """Indices (sorted, distinct) of at most max_points of the (N, 3) points; all of them if N <= max_points.

    "uniform": a seeded uniform draw without replacement. "fps": farthest point sampling from a
    start drawn by rng (each next point is the one farthest from those chosen; ties to the lowest index).
    """
    n = len(points)
    if method not in SAMPLING:
        raise ValueError(f"subsampling method must be one of {SAMPLING}, got {method!r}")
    if max_points < 0:
        raise ValueError(f"max_points must be >= 0, got {max_points}")
    if n <= max_points:
        return np.arange(n)
    if method == "uniform":
        return np.sort(rng.choice(n, size=max_points, replace=False))
    return np.sort(farthest_point_indices(points, max_points, int(rng.integers(n))))


def farthest_point_indices(points, k: int, start: int = 0) -> np.ndarray:
    """Greedy farthest point sampling: k distinct indices of (N, 3) points in pick order, from `start`.

    Each pick is the point farthest from those chosen so far. Squared distances in float32 from
    coordinate differences, summed x, y, z in that order; ties go to the lowest index not yet
    chosen, so duplicate points never make an index repeat. This is the one definition of the
    sampling rule: tfn.native's C kernel computes the same indices (the learner's fast path) and
    tfn.pointops falls back to this function where that kernel is not built.
    """
    p = np.asarray(points, dtype=np.float32)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"farthest point sampling needs (N, 3) points, got shape {p.shape}")
    n = len(p)
    if not 0 < k <= n:
        raise ValueError(f"farthest point sampling needs 0 < k <= N, got k={k}, N={n}")
    if not 0 <= start < n:
        raise ValueError(f"farthest point sampling start {start} is not an index of {n} points")
    # one contiguous array per coordinate and preallocated buffers: each pick is a few in-place
    # passes over N floats
    x, y, z = (np.ascontiguousarray(p[:, i]) for i in range(3))
    dist = np.full(n, np.inf, np.float32)
    d, t = np.empty(n, np.float32), np.empty(n, np.float32)
    chosen = np.empty(k, np.int64)
    cur = int(start)
    for j in range(k):
        chosen[j] = cur
        dist[cur] = -1.0  # never picked again, even among duplicate points
        np.subtract(x, x[cur], out=d)
        np.multiply(d, d, out=d)
        np.subtract(y, y[cur], out=t)
        np.multiply(t, t, out=t)
        np.add(d, t, out=d)
        np.subtract(z, z[cur], out=t)
        np.multiply(t, t, out=t)
        np.add(d, t, out=d)
        np.minimum(dist, d, out=dist)
        cur = int(dist.argmax())
    return chosen


# --- tool models (keypoints, full surface) ----------------------------------------------------
_MODEL_CACHE: dict = {}


def _shape_key(shape: Shape):
    try:
        hash(shape)  # frozen dataclass shapes hash by value; MeshSDF by identity
        return shape
    except TypeError:
        return ("id", id(shape))


def tool_surface_local(shape: Shape, spacing: float) -> np.ndarray:
    """(P, 3) points on the surface of `shape` in its own frame, about `spacing` m apart (cached).

    Samples the shape gives that lie inside its solid (faces shared by two wall parts) are dropped
    for analytic shapes; mesh samples lie on the mesh itself.
    """
    key = ("surface", _shape_key(shape), float(spacing))
    if key not in _MODEL_CACHE:
        pts = np.asarray(shape.surface_samples(spacing), np.float64)
        if shape.kind != KIND_MESH:
            pts = pts[shape.sdf(pts) > -1e-6]
        pts = np.unique(np.round(pts, 9), axis=0)
        _MODEL_CACHE[key] = pts
    return _MODEL_CACHE[key]


def tool_keypoints_local(shape: Shape, k: int = 10, spacing: float = 0.01) -> np.ndarray:
    """(k, 3) fixed keypoints of `shape` in its own frame: farthest point sampling of its surface
    started at the sample nearest its local origin's projection (deterministic, cached)."""
    key = ("keypoints", _shape_key(shape), int(k), float(spacing))
    if key not in _MODEL_CACHE:
        surface = tool_surface_local(shape, spacing)
        if len(surface) < k:
            raise ValueError(f"{type(shape).__name__} gives {len(surface)} surface samples, fewer than {k} keypoints")
        start = int(np.argmin(np.sum(surface ** 2, axis=1)))
        _MODEL_CACHE[key] = surface[farthest_point_indices(surface, k, start)]
    return _MODEL_CACHE[key]


def tool_model_points(world, tool_index: int, mode: str, num_keypoints: int = 10, spacing: float = 0.01) -> np.ndarray:
    """World points (float64) of tool `tool_index` at its current pose: "keypoints" or "full" surface."""
    shape = world.tools[tool_index]
    local = (tool_keypoints_local(shape, num_keypoints, spacing) if mode == "keypoints"
             else tool_surface_local(shape, spacing))
    pose = world.tool_pose(tool_index)
    return local @ pose[:3, :3].T + pose[:3, 3]


# --- tool flow --------------------------------------------------------------------------------
def tool_flow(points, delta, pivot) -> np.ndarray:
    """Per-point flow (M, 3) of the delta about the world point `pivot` (`delta_motion`): where
    each of the (M, 3) world points q moves, minus q, in metres: (R - I) q + t0. Same dtype as
    `points` when floating (float32 stays float32), else float64; computed in float64."""
    q = np.asarray(points)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"tool_flow: points must be (M, 3), got shape {q.shape}")
    rot, t0 = delta_motion(delta, pivot)
    flow = q.astype(np.float64) @ (rot - np.eye(3)).T + t0
    return flow.astype(q.dtype if np.issubdtype(q.dtype, np.floating) else np.float64)
