"""Draw a segmented point cloud and flow arrows onto RGB video frames, with PIL's ImageDraw.

Used by rollout videos (`python -m tasks.pour --demo --overlay`, `python -m tfn.evaluate --video`)
and by the 2-D renderer of the flow visualizer (tools.flowviz). It lives in tasks, not in the
simulator, because it draws what a demonstrator or a policy does; tasks' own demo CLI draws with
it, so it cannot live in tfn (tasks never imports tfn).

Points and flows are in the world frame (metres); they are projected with a `fluidsim.camera.Camera`
(the camera that made the frame, or the same camera at another size: a camera whose width/height
differ from the frame's is resized to it, pose and field of view kept). Pixels follow `Camera`:
column u, row v, row 0 at the top; a projected point lands on pixel (floor(u), floor(v)).

Every function returns a new (H, W, 3) uint8 array and leaves its input untouched:

    frame = overlay_cloud(frame, camera, obs["points"], obs["classes"])
    frame = overlay_flow(frame, camera, tool_points, flow, scale=10.0, color=FLOW_COLORS["ground_truth"])
    frame = overlay_step(frame, camera, step, step["action"], scale=10.0)     # cloud + flow of an action
    frame = overlay_prediction(frame, camera, policy.predict_flow(obs), scale=10.0)   # policy's flows
    frame = overlay_caption(frame, "step 12/100  in_target 0.310  success no")        # a text line

An arrow goes from a point p to p + scale * flow (scale is unitless: metres drawn per metre of
flow). Cloud points are painted far to near, so the nearest point covers the others; arrows are
drawn after the cloud, over everything (no depth test). A caption is one line of white text on a
dark band across the top of the frame, its height a fixed fraction of the frame's.
"""
from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from fluidsim.camera import Camera
from fluidsim.pointcloud import tool_flow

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

HEAD_ANGLE_DEG = 28.0     # half-angle of an arrowhead at its tip
HEAD_MIN_PX, HEAD_MAX_PX = 2.0, 8.0   # arrowhead length bounds at thickness 1 (pixels)
# Arrow shafts are clipped to the frame grown by this margin (pixels) before PIL draws them: a
# point near the camera plane projects to coordinates too large for PIL's integer rasteriser.
CLIP_MARGIN_PX = 2.0
CLOUD_DOT_ROWS = 240.0       # rollout videos draw cloud dots of radius frame height / this (px)
CAPTION_HEIGHT = 1.0 / 18.0   # caption band height / frame height (27 pixels at 480)
CAPTION_BAND_ALPHA = 0.6      # opacity of the band behind the caption's text


def class_colors(classes, colors=None) -> np.ndarray:
    """(M,) class indices -> (M, 3) uint8 colours from the per-class table `colors` (K, 3)
    (default CLASS_COLORS, repeated cyclically for classes beyond its length)."""
    table = CLASS_COLORS if colors is None else np.asarray(colors, np.uint8).reshape(-1, 3)
    classes = np.asarray(classes).astype(np.int64).reshape(-1)
    if classes.size and classes.min() < 0:
        raise ValueError(f"class indices must be >= 0, got {classes.min()}")
    return table[classes % len(table)]


def dot_radius(frame_height: int) -> float:
    """The cloud dot radius (whole pixels, at least 1) for a video frame of this height, so the
    dots look alike at every video size: 1 px at 256 rows, 2 px at 480."""
    return float(max(1, round(frame_height / CLOUD_DOT_ROWS)))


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


# --- input checks ----------------------------------------------------------------------------------
def _canvas(rgb) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"the frame must be an (H, W, 3) uint8 RGB array, got {a.dtype} {a.shape}")
    return a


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


def _clip_segments(a: np.ndarray, b: np.ndarray, lo, hi):
    """Liang-Barsky: segments a -> b ((K, 2) pixels) clipped to the box [lo, hi];
    -> (a', b', kept mask), the clipped ends of every segment and which of them meet the box."""
    d = b - a
    t0, t1 = np.zeros(len(a)), np.ones(len(a))
    keep = np.ones(len(a), bool)
    for axis in (0, 1):
        for p_, q_ in ((-d[:, axis], a[:, axis] - lo[axis]), (d[:, axis], hi[axis] - a[:, axis])):
            parallel = np.abs(p_) < 1e-12
            keep &= ~(parallel & (q_ < 0))        # parallel to this edge and outside it
            with np.errstate(divide="ignore", invalid="ignore"):
                r = np.where(parallel, 0.0, q_ / np.where(parallel, 1.0, p_))
            t0 = np.where(~parallel & (p_ < 0), np.maximum(t0, r), t0)
            t1 = np.where(~parallel & (p_ > 0), np.minimum(t1, r), t1)
    keep &= t0 <= t1
    return a + t0[:, None] * d, a + t1[:, None] * d, keep


def _arrowheads(a: np.ndarray, b: np.ndarray, head: float, thickness: float) -> list:
    """Triangles [(tip, barb, barb)] in pixels for the arrows a -> b (K, 2), one per arrow of at
    least 2 pixels; length head * arrow length, clamped to HEAD_MIN_PX..HEAD_MAX_PX times the
    thickness so that a head stays wider than its shaft."""
    d = b - a
    length = np.linalg.norm(d, axis=1)
    long = length >= 2.0
    d, length, tip = d[long], length[long], b[long]
    unit = d / length[:, None]
    width = max(1.0, thickness)
    size = np.clip(head * length, HEAD_MIN_PX * width, HEAD_MAX_PX * width)[:, None]
    c, s = math.cos(math.radians(HEAD_ANGLE_DEG)), math.sin(math.radians(HEAD_ANGLE_DEG))
    barbs = [tip - size * np.stack([c * unit[:, 0] - sign * s * unit[:, 1],
                                    sign * s * unit[:, 0] + c * unit[:, 1]], 1) for sign in (1.0, -1.0)]
    return [(tuple(t), tuple(left), tuple(right)) for t, left, right in zip(tip, barbs[0], barbs[1])]


# --- public ----------------------------------------------------------------------------------------
def overlay_cloud(rgb, camera: Camera, points, classes, colors=None, radius: float = 1.0,
                  alpha: float = 1.0) -> np.ndarray:
    """The frame with each point drawn as a disk of `radius` pixels in its class colour.

    points (M, 3) world; classes (M,) indices; colors: per-class table (K, 3) uint8 (default
    CLASS_COLORS). radius is rounded to whole pixels r (PIL's disks are symmetric about a pixel only
    for whole radii); a disk is PIL's ellipse in the box [u - r, v - r, u + r, v + r] about the
    point's pixel (u, v), and r = 0 draws that single pixel. Points are painted far to near (camera
    depth), so nearer points cover farther ones; points behind the camera are skipped. alpha < 1
    blends the painted colours over the frame: alpha * colour + (1 - alpha) * frame, rounded.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
    if radius < 0:
        raise ValueError(f"radius must be >= 0 pixels, got {radius}")
    frame = _canvas(rgb)
    cam = _camera_for(camera, frame)
    p = _points3(points, "points")
    cls = np.asarray(classes).reshape(-1)
    if cls.shape[0] != p.shape[0]:
        raise ValueError(f"classes must be (M,) with M = {p.shape[0]}, got shape {cls.shape}")
    if len(p) == 0:
        return frame.copy()
    uv, z = cam.project(p)
    h, w = frame.shape[:2]
    ok = np.isfinite(uv).all(1) & (z > 0)
    r = int(round(radius))
    ok[ok] = ((uv[ok, 0] > -r - 1) & (uv[ok, 0] < w + r + 1) &
              (uv[ok, 1] > -r - 1) & (uv[ok, 1] < h + r + 1))   # disks that can touch the frame
    uv, z, col = uv[ok], z[ok], class_colors(cls[ok], colors)
    order = np.argsort(-z, kind="stable")            # far first: near points are painted last
    pix = np.floor(uv[order]).astype(np.int64).tolist()
    col = [tuple(c) for c in col[order].tolist()]
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    for (u, v), c in zip(pix, col):
        if r == 0:
            draw.point((u, v), fill=c)
        else:
            draw.ellipse((u - r, v - r, u + r, v + r), fill=c)
    painted = np.array(image, np.uint8)
    if alpha >= 1.0:
        return painted
    return np.round(alpha * painted + (1.0 - alpha) * frame).astype(np.uint8)


def overlay_flow(rgb, camera: Camera, points, flow, scale: float = 1.0,
                 color=FLOW_COLORS["ground_truth"], thickness: float = 1.0, head: float = 0.3) -> np.ndarray:
    """The frame with an arrow from each point p to p + scale * flow (world, metres).

    points, flow (K, 3); color an RGB triple (0-255); thickness: shaft width in pixels (rounded);
    head: arrowhead length as a fraction of the arrow's length on screen (clamped to 2..8 pixels
    times the thickness; 0: no heads), drawn as a filled triangle at the tip. Arrows with an end
    behind the camera are skipped; shafts are clipped to the frame; a tip off the frame gets no head.
    """
    frame = _canvas(rgb)
    cam = _camera_for(camera, frame)
    p = _points3(points, "points")
    f = _points3(flow, "flow")
    if f.shape != p.shape:
        raise ValueError(f"flow must have the shape of points {p.shape}, got {f.shape}")
    if not (np.isfinite(scale) and np.all(np.isfinite(f))):
        raise ValueError("flow and scale must be finite")
    if len(p) == 0:
        return frame.copy()
    a, za = cam.project(p)
    b, zb = cam.project(p + float(scale) * f)
    ok = np.isfinite(a).all(1) & np.isfinite(b).all(1) & (za > 0) & (zb > 0)
    a, b = np.floor(a[ok]), np.floor(b[ok])          # the pixels the ends land on
    h, w = frame.shape[:2]
    ca, cb, meets = _clip_segments(a, b, (-CLIP_MARGIN_PX,) * 2, (w - 1 + CLIP_MARGIN_PX, h - 1 + CLIP_MARGIN_PX))
    fill = tuple(int(x) for x in np.asarray(color, np.uint8).reshape(3))
    width = max(1, int(round(thickness)))
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    for s, e in zip(np.round(ca[meets]).tolist(), np.round(cb[meets]).tolist()):
        draw.line([tuple(s), tuple(e)], fill=fill, width=width)
    if head > 0:
        tip_in = (b[:, 0] >= 0) & (b[:, 0] < w) & (b[:, 1] >= 0) & (b[:, 1] < h)
        for triangle in _arrowheads(a[tip_in], b[tip_in], head, thickness):
            draw.polygon(triangle, fill=fill)
    return np.array(image, np.uint8)


def overlay_step(rgb, camera: Camera, obs: dict, action6=None, scale: float | None = None,
                 color=FLOW_COLORS["ground_truth"], radius: float = 1.0, alpha: float = 0.6) -> np.ndarray:
    """One rollout frame: the observation's cloud in class colours and, if `action6` (the 6-vector
    delta about obs["pivot"], e.g. info["action_executed"]) is given, the flow it induces on the
    tool points (class 0) as arrows. scale None: `nice_scale` for this frame (pass a fixed scale for
    a video, so arrow lengths compare across frames). radius, alpha: of the cloud's dots."""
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
    transform (FLOW_COLORS["svd"]), the latter drawn last.

    prediction: {"points" (M, 3), "classes" (M,), "flow" (M, 3) metres per inner step or None,
    "rotation" (3, 3), "translation" (3,)} with the transform q -> R q + t (world), as returned by
    the policy hook `predict_flow(obs)` (tools.flowviz.data.policy_layers describes it).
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


def _caption_font(size: int):
    """Pillow's own scalable font at `size` pixels (Pillow >= 10.1 with FreeType), else its small
    fixed bitmap font: no font file is needed either way."""
    try:
        return ImageFont.load_default(size=size)
    except TypeError:
        return ImageFont.load_default()


def overlay_caption(rgb, text: str) -> np.ndarray:
    """The frame with `text` (one line) in white on a translucent dark band across its top.
    The band is CAPTION_HEIGHT of the frame's height (at least 10 pixels); text that runs past
    the right edge is cut there."""
    frame = _canvas(rgb)
    if not isinstance(text, str) or "\n" in text:
        raise ValueError(f"a caption is one line of text, got {text!r}")
    h, w = frame.shape[:2]
    band = min(h, max(10, int(round(CAPTION_HEIGHT * h))))
    out = frame.copy()
    out[:band] = np.round(out[:band] * (1.0 - CAPTION_BAND_ALPHA)).astype(np.uint8)
    image = Image.fromarray(out)
    font = _caption_font(max(8, int(0.62 * band)))
    ImageDraw.Draw(image).text((max(2, band // 3), band / 2), text, fill=(255, 255, 255), font=font, anchor="lm")
    return np.array(image, np.uint8)
