"""Draw a segmented point cloud and flow arrows onto an RGB frame (numpy only, no Open3D).

Used by rollout videos (tasks' `--demo`, `tfn.evaluate --video`) and by the flow visualizer's
fallback renderer. Points and flows are in the world frame (metres); they are projected with a
`fluidsim.camera.Camera` (the camera that made the frame, or the same camera at another size: a
camera whose width/height differ from the frame's is resized to it, pose and field of view kept).
Pixels follow `Camera`: column u, row v, row 0 at the top.

Every function returns a new (H, W, 3) uint8 array and leaves its input untouched:

    frame = overlay_cloud(frame, camera, obs["points"], obs["classes"])
    frame = overlay_flow(frame, camera, tool_points, flow, scale=10.0, color=FLOW_COLORS["ground_truth"])
    frame = overlay_step(frame, camera, step, step["action"], scale=10.0)     # cloud + flow of an action
    frame = overlay_prediction(frame, camera, policy.predict_flow(obs), scale=10.0)   # policy's flows

An arrow goes from a point p to p + scale * flow (scale is unitless: metres drawn per metre of
flow); arrows are drawn over everything (no depth test), cloud points nearest-first (z-buffered).
"""
from __future__ import annotations

import math

import numpy as np

from .camera import Camera

# One colour per class index (uint8 RGB); class 0 is the tool. Chosen apart from the arrow colours.
CLASS_COLORS = np.array([
    (255, 127, 0),    # 0 tool: orange
    (128, 128, 128),  # 1: grey (PourWater: target cup)
    (30, 110, 255),   # 2: blue (PourWater: water)
    (23, 190, 207),   # 3: teal
    (148, 103, 189),  # 4: purple
    (140, 86, 75),    # 5: brown
], np.uint8)

# Arrow colours: the ground-truth flow of a dataset step, the network's per-point flow before the
# SVD, and the flow that the SVD's rigid transform induces on the same points.
FLOW_COLORS = {
    "ground_truth": (255, 0, 255),   # magenta
    "predicted": (0, 190, 0),        # green
    "svd": (0, 0, 0),                # black
}


def class_colors(classes, colors=None) -> np.ndarray:
    """(M,) class indices -> (M, 3) uint8 colours from the per-class table `colors` (K, 3)
    (default CLASS_COLORS, repeated cyclically for classes beyond its length)."""
    table = CLASS_COLORS if colors is None else np.asarray(colors, np.uint8).reshape(-1, 3)
    classes = np.asarray(classes).astype(np.int64).reshape(-1)
    if classes.size and classes.min() < 0:
        raise ValueError(f"class indices must be >= 0, got {classes.min()}")
    return table[classes % len(table)]


def nice_scale(max_flow: float, extent: float, fraction: float = 0.15) -> float:
    """An arrow scale (1, 2 or 5 times a power of ten) that draws the longest flow `max_flow` (m)
    at most `fraction` of the scene `extent` (m) long; 1 when there is no flow."""
    if not (max_flow > 0 and extent > 0 and math.isfinite(max_flow) and math.isfinite(extent)):
        return 1.0
    raw = fraction * extent / max_flow
    exponent = math.floor(math.log10(raw))
    for mantissa in (5.0, 2.0, 1.0):
        if mantissa * 10.0 ** exponent <= raw:
            return mantissa * 10.0 ** exponent
    return 10.0 ** exponent


# --- internals -------------------------------------------------------------------------------------
def _canvas(rgb) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"the frame must be an (H, W, 3) uint8 RGB array, got {a.dtype} {a.shape}")
    return a.copy()


def _camera_for(camera: Camera, frame: np.ndarray) -> Camera:
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be a fluidsim.camera.Camera, got {type(camera).__name__}")
    h, w = frame.shape[:2]
    return camera if (camera.width, camera.height) == (w, h) else camera.resized(w, h)


def _points3(points, name: str) -> np.ndarray:
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must be (M, 3), got shape {p.shape}")
    return p


def _disk_offsets(radius: float) -> np.ndarray:
    r = int(math.ceil(radius))
    dv, du = np.mgrid[-r:r + 1, -r:r + 1]
    keep = du ** 2 + dv ** 2 <= radius ** 2 + 1e-9
    return np.stack([du[keep], dv[keep]], 1)


def _stamp(canvas: np.ndarray, u: np.ndarray, v: np.ndarray, colors: np.ndarray, radius: float) -> None:
    """Paint pixels (u, v) (int arrays) and their disk of `radius`; later entries win."""
    h, w = canvas.shape[:2]
    off = _disk_offsets(radius)
    uu = (u[None, :] + off[:, 0:1]).reshape(-1)
    vv = (v[None, :] + off[:, 1:2]).reshape(-1)
    cc = np.broadcast_to(colors[None], (len(off),) + colors.shape).reshape(-1, 3)
    inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    canvas[vv[inside], uu[inside]] = cc[inside]


def _segment_pixels(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (u, v) int arrays along the segments a[i] -> b[i] ((K, 2) continuous coordinates)."""
    if len(a) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    steps = np.ceil(np.abs(b - a).max(1)).astype(np.int64) + 1   # samples per segment, >= 1
    seg = np.repeat(np.arange(len(a)), steps)
    first = np.cumsum(steps) - steps
    k = np.arange(len(seg)) - first[seg]
    t = k / np.maximum(steps[seg] - 1, 1)
    p = a[seg] + (b[seg] - a[seg]) * t[:, None]
    return np.floor(p[:, 0]).astype(np.int64), np.floor(p[:, 1]).astype(np.int64)


def _clip_segments(a, b, lo, hi):
    """Liang-Barsky: segments a -> b (K, 2) clipped to the box [lo, hi]; -> (a', b', kept mask)."""
    d = b - a
    t0, t1 = np.zeros(len(a)), np.ones(len(a))
    keep = np.ones(len(a), bool)
    for axis in (0, 1):
        for p_, q_ in ((-d[:, axis], a[:, axis] - lo[axis]), (d[:, axis], hi[axis] - a[:, axis])):
            parallel = np.abs(p_) < 1e-12
            keep &= ~(parallel & (q_ < 0))
            with np.errstate(divide="ignore", invalid="ignore"):
                r = np.where(parallel, 0.0, q_ / np.where(parallel, 1.0, p_))
            t0 = np.where(~parallel & (p_ < 0), np.maximum(t0, r), t0)
            t1 = np.where(~parallel & (p_ > 0), np.minimum(t1, r), t1)
    keep &= t0 <= t1
    return a + t0[:, None] * d, a + t1[:, None] * d, keep


def _draw_segments(canvas, a, b, color, thickness: float) -> None:
    u, v = _segment_pixels(a, b)
    if len(u):
        colors = np.broadcast_to(np.asarray(color, np.uint8), (len(u), 3))
        _stamp(canvas, u, v, colors, max(0.0, (thickness - 1) / 2))


# --- public ----------------------------------------------------------------------------------------
def overlay_cloud(rgb, camera: Camera, points, classes, colors=None, radius: float = 1.0,
                  alpha: float = 1.0) -> np.ndarray:
    """The frame with each point drawn as a disk of `radius` pixels in its class colour.

    points (M, 3) world; classes (M,) indices; colors: per-class table (K, 3) uint8 (default
    CLASS_COLORS). Nearer points cover farther ones; points behind the camera or off the frame are
    skipped. radius 0 draws single pixels. alpha < 1 blends the colours over the frame.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
    canvas = _canvas(rgb)
    cam = _camera_for(camera, canvas)
    p = _points3(points, "points")
    cls = np.asarray(classes).reshape(-1)
    if cls.shape[0] != p.shape[0]:
        raise ValueError(f"classes must be (M,) with M = {p.shape[0]}, got shape {cls.shape}")
    if len(p) == 0:
        return canvas
    uv, z = cam.project(p)
    ok = np.isfinite(uv).all(1) & (z > 0)
    uv, z, col = uv[ok], z[ok], class_colors(cls[ok], colors)
    order = np.argsort(-z, kind="stable")            # far first: near points are painted last
    u = np.floor(uv[order, 0]).astype(np.int64)
    v = np.floor(uv[order, 1]).astype(np.int64)
    painted = canvas.copy()
    _stamp_zbuffered(painted, u, v, col[order], radius)
    if alpha >= 1.0:
        return painted
    return np.round(alpha * painted + (1.0 - alpha) * canvas).astype(np.uint8)


def _stamp_zbuffered(canvas, u, v, colors, radius) -> None:
    """Like `_stamp` for far-to-near ordered points, with the nearest one winning every pixel."""
    h, w = canvas.shape[:2]
    off = _disk_offsets(radius)
    uu = (u[None, :] + off[:, 0:1]).reshape(-1)
    vv = (v[None, :] + off[:, 1:2]).reshape(-1)
    rank = np.broadcast_to(np.arange(len(u))[None], (len(off), len(u))).reshape(-1)
    inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    uu, vv, rank = uu[inside], vv[inside], rank[inside]
    pixel = vv * w + uu
    # per pixel keep the highest rank (the nearest point): sort by (pixel, -rank), first of each pixel
    order = np.lexsort((-rank, pixel))
    pixel, rank = pixel[order], rank[order]
    first = np.ones(len(pixel), bool)
    first[1:] = pixel[1:] != pixel[:-1]
    flat = canvas.reshape(-1, 3)
    flat[pixel[first]] = colors[rank[first]]


def overlay_flow(rgb, camera: Camera, points, flow, scale: float = 1.0,
                 color=FLOW_COLORS["ground_truth"], thickness: float = 1.0, head: float = 0.3) -> np.ndarray:
    """The frame with an arrow from each point p to p + scale * flow (world, metres).

    points, flow (K, 3); color an RGB triple (0-255); thickness in pixels; head: arrowhead length
    as a fraction of the arrow's length on screen (clamped to 2..8 pixels; 0: no heads). Arrows
    with an end behind the camera are skipped; parts off the frame are clipped.
    """
    canvas = _canvas(rgb)
    cam = _camera_for(camera, canvas)
    p = _points3(points, "points")
    f = _points3(flow, "flow")
    if f.shape != p.shape:
        raise ValueError(f"flow must have the shape of points {p.shape}, got {f.shape}")
    if not (np.isfinite(scale) and np.all(np.isfinite(f))):
        raise ValueError("flow and scale must be finite")
    if len(p) == 0:
        return canvas
    a, za = cam.project(p)
    b, zb = cam.project(p + float(scale) * f)
    ok = np.isfinite(a).all(1) & np.isfinite(b).all(1) & (za > 0) & (zb > 0)
    a, b = a[ok], b[ok]
    h, w = canvas.shape[:2]
    ca, cb, inside = _clip_segments(a, b, (-2.0, -2.0), (w + 2.0, h + 2.0))
    _draw_segments(canvas, ca[inside], cb[inside], color, thickness)
    in_frame = (b[:, 0] > -10) & (b[:, 0] < w + 10) & (b[:, 1] > -10) & (b[:, 1] < h + 10)
    a, b = a[in_frame], b[in_frame]
    if head > 0 and len(a):
        d = b - a
        length = np.linalg.norm(d, axis=1)
        long = length >= 2.0
        d, length, tip = d[long], length[long], b[long]
        unit = d / length[:, None]
        size = np.clip(head * length, 2.0, 8.0)[:, None]
        c, s = math.cos(math.radians(28)), math.sin(math.radians(28))
        for sign in (1.0, -1.0):   # the two barbs: the unit direction rotated by +-28 degrees
            back = np.stack([c * unit[:, 0] - sign * s * unit[:, 1], sign * s * unit[:, 0] + c * unit[:, 1]], 1)
            _draw_segments(canvas, tip, tip - size * back, color, thickness)
    return canvas


def overlay_step(rgb, camera: Camera, obs: dict, action6=None, scale: float | None = None,
                 color=FLOW_COLORS["ground_truth"], radius: float = 1.0, alpha: float = 0.6) -> np.ndarray:
    """One rollout frame: the observation's cloud in class colours and, if `action6` (the 6-vector
    delta about obs["pivot"], e.g. info["action_executed"]) is given, the flow it induces on the
    tool points (class 0) as arrows. scale None: `nice_scale` for this frame (pass a fixed scale for
    a video, so arrow lengths compare across frames). radius, alpha: of the cloud's dots."""
    from .pointcloud import tool_flow   # here, not at the top: the rest of the module is numpy only

    points = np.asarray(obs["points"], np.float64).reshape(-1, 3)
    classes = np.asarray(obs["classes"]).reshape(-1)
    frame = overlay_cloud(rgb, camera, points, classes, radius=radius, alpha=alpha)
    if action6 is None:
        return frame
    tool = points[classes == 0]
    flow = tool_flow(tool, np.asarray(action6, np.float64), np.asarray(obs["pivot"], np.float64))
    if scale is None:
        extent = float(np.ptp(points, axis=0).max()) if len(points) else 0.0
        scale = nice_scale(float(np.linalg.norm(flow, axis=1).max()) if len(flow) else 0.0, extent)
    return overlay_flow(frame, camera, tool, flow, scale, color)


def overlay_prediction(rgb, camera: Camera, prediction: dict, scale: float, radius: float = 1.0,
                       alpha: float = 0.6) -> np.ndarray:
    """One frame of a policy rollout: the cloud the policy saw and, on its tool points (class 0),
    the flow it predicted before the SVD (FLOW_COLORS["predicted"]) and the flow of the SVD's
    transform (FLOW_COLORS["svd"]).

    prediction: {"points" (M, 3), "classes" (M,), "flow" (M, 3) metres per inner step or None,
    "rotation" (3, 3), "translation" (3,)} with the transform q -> R q + t (world), as returned by
    the policy hook `predict_flow(obs)` (tools/flowviz.py describes it).
    """
    points = np.asarray(prediction["points"], np.float64).reshape(-1, 3)
    classes = np.asarray(prediction["classes"]).reshape(-1)
    frame = overlay_cloud(rgb, camera, points, classes, radius=radius, alpha=alpha)
    tool = points[classes == 0]
    if prediction.get("flow") is not None:
        flow = np.asarray(prediction["flow"], np.float64).reshape(-1, 3)[classes == 0]
        frame = overlay_flow(frame, camera, tool, flow, scale, FLOW_COLORS["predicted"])
    rot = np.asarray(prediction["rotation"], np.float64)
    moved = tool @ rot.T + np.asarray(prediction["translation"], np.float64)
    return overlay_flow(frame, camera, tool, moved - tool, scale, FLOW_COLORS["svd"])
