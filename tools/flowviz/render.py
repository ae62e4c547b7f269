"""Pictures of a FlowScene: the camera that frames it, Open3D geometry, PNG renderers, the legend.

`render_png` renders offscreen with Open3D in a child process (`python -m tools.flowviz
--render-child NPZ PNG`), so that a broken GPU/EGL stack cannot take the caller down; if the child
fails, `render_overlay` draws the same view, from the same camera, with tasks.overlay (PIL) and the
legend says so. Open3D's renderer is unlit with post-processing off so the class and flow colours
stay exact in the picture.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile

import numpy as np

from fluidsim.camera import Camera
from tasks.overlay import class_colors, overlay_cloud, overlay_flow

from .scene import FlowLayer, FlowScene, FlowvizError

DEFAULT_VIEW = (0.3, 0.5, 1.0)      # from +z (front), a little above and to the right
FOV_DEG = 40.0
CHILD_TIMEOUT_S = 180
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def view_camera(scene: FlowScene, width: int, height: int, direction=DEFAULT_VIEW) -> Camera:
    """A camera looking at the scene's centre from `direction` (world), framing points and arrows."""
    pts = scene.arrow_ends()
    if len(pts) == 0:
        pts = np.zeros((1, 3))
    lo, hi = pts.min(0), pts.max(0)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    half = np.radians(FOV_DEG) / 2
    half = min(half, np.arctan(np.tan(half) * width / height))   # the narrower of both fields of view
    eye = centre + d * radius / np.sin(half) * 1.05               # the bounding sphere fits, 5 % spare
    up = (0.0, 1.0, 0.0) if abs(d[1]) < 0.99 else (0.0, 0.0, -1.0)
    return Camera(tuple(eye), tuple(centre), FOV_DEG, int(width), int(height), up)


def legend_lines(scene: FlowScene) -> list:
    """[(text, rgb or None)]: title, scale, one line per flow layer and per class present."""
    lines = [(scene.title, None), (f"arrows: flow per inner step x {scene.scale:g}", None)]
    lines += [(f"{lay.label} ({len(lay.points)} tool points)", lay.color) for lay in scene.layers]
    if not any(len(lay.points) for lay in scene.layers):
        lines.append(("no tool points (class 0) in this step", None))
    for c in sorted(set(np.asarray(scene.classes).tolist())):
        lines.append((scene.class_label(c), tuple(int(x) for x in class_colors([c])[0])))
    return lines


def stamp_legend(png: str, scene: FlowScene, note: str | None = None) -> None:
    """Write the legend (and `note`, e.g. which renderer drew it) into the PNG's top-left corner."""
    from PIL import Image, ImageDraw, ImageFont
    img = Image.open(png).convert("RGB")
    draw = ImageDraw.Draw(img)
    size = max(10, img.height // 45)     # text height in pixels
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:          # Pillow < 10.1: fixed bitmap font
        font = ImageFont.load_default()
    y = 4
    for text, color in legend_lines(scene) + ([(note, None)] if note else []):
        x = 4
        if color is not None:
            draw.rectangle([x, y + 2, x + size - 2, y + size], fill=tuple(color))
            x += size + 2
        draw.text((x, y), text, fill=(0, 0, 0), font=font)
        y += size + 4
    img.save(png)


def open3d_geometries(scene: FlowScene) -> list:
    """[(name, geometry, kind)] with kind "points" (the cloud in class colours), "lines" (one
    segment per arrow, named after its layer) or "tips" (the arrow ends as points)."""
    import open3d as o3d
    vec = o3d.utility.Vector3dVector
    cloud = o3d.geometry.PointCloud(vec(np.asarray(scene.points, np.float64)))
    cloud.colors = vec(class_colors(scene.classes).astype(np.float64) / 255)
    out = [("points", cloud, "points")]
    for lay in scene.layers:
        k = len(lay.points)
        ends = lay.points + scene.scale * lay.flow
        lines = o3d.geometry.LineSet(vec(np.concatenate([lay.points, ends]).astype(np.float64)),
                                     o3d.utility.Vector2iVector(np.stack([np.arange(k), np.arange(k) + k], 1)))
        color = np.asarray(lay.color, np.float64) / 255
        lines.colors = vec(np.tile(color, (k, 1)))
        tips = o3d.geometry.PointCloud(vec(ends.astype(np.float64)))
        tips.colors = vec(np.tile(color, (k, 1)))
        out += [(lay.name, lines, "lines"), (lay.name + "_tips", tips, "tips")]
    return out


def _save_scene_npz(scene: FlowScene, camera: Camera, path: str) -> None:
    """What the render child needs: the scene's arrays and the camera's intrinsics and pose."""
    arrays = {"points": scene.points, "classes": np.asarray(scene.classes), "scale": np.array(scene.scale),
              "names": np.array([lay.name for lay in scene.layers], dtype=str), "K": camera.intrinsics(),
              "extrinsic": camera.world_to_camera(), "size": np.array([camera.width, camera.height])}
    for i, lay in enumerate(scene.layers):
        arrays[f"layer{i}_points"], arrays[f"layer{i}_flow"] = lay.points, lay.flow
    np.savez(path, **arrays)


def render_child(npz: str, png: str) -> int:
    """The child process of `render_png`: Open3D's OffscreenRenderer on white -> the PNG `png`."""
    from open3d.visualization import rendering
    from PIL import Image
    z = np.load(npz)
    layers = [FlowLayer(str(name), z[f"layer{i}_points"], z[f"layer{i}_flow"]) for i, name in enumerate(z["names"])]
    scene = FlowScene(z["points"], z["classes"], [], layers, scale=float(z["scale"]))
    w, h = (int(v) for v in z["size"])
    renderer = rendering.OffscreenRenderer(w, h)
    renderer.scene.set_background([1.0, 1.0, 1.0, 1.0])
    renderer.scene.view.set_post_processing(False)
    px = max(2.0, w / 240)      # point size in pixels (4 at 960 wide)
    for name, geometry, kind in open3d_geometries(scene):
        mat = rendering.MaterialRecord()
        if kind == "lines":
            mat.shader, mat.line_width = "unlitLine", max(1.0, px / 2)
        else:
            mat.shader, mat.point_size = "defaultUnlit", px * (1.5 if kind == "tips" else 1.0)
        renderer.scene.add_geometry(name, geometry, mat)
    renderer.setup_camera(z["K"].astype(np.float64), z["extrinsic"].astype(np.float64), w, h)
    Image.fromarray(np.asarray(renderer.render_to_image())[..., :3]).save(png)
    return 0


def render_overlay(scene: FlowScene, camera: Camera) -> np.ndarray:
    """The scene drawn by tasks.overlay on a white (H, W, 3) uint8 frame: the 2-D renderer, and the
    fallback of `render_png`. Dots and shafts are 1 pixel per 480 of frame width, at least 1."""
    px = max(1.0, camera.width / 480)
    img = overlay_cloud(np.full((camera.height, camera.width, 3), 255, np.uint8), camera, scene.points,
                        scene.classes, radius=px)
    for lay in scene.layers:
        img = overlay_flow(img, camera, lay.points, lay.flow, scene.scale, lay.color, thickness=px)
    return img


def _open3d_png(scene: FlowScene, camera: Camera, path: str) -> tuple[bool, str]:
    """Run the render child; -> (whether it wrote `path`, why not)."""
    with tempfile.TemporaryDirectory() as tmp:
        npz = os.path.join(tmp, "scene.npz")
        _save_scene_npz(scene, camera, npz)
        cmd = [sys.executable, "-m", "tools.flowviz", "--render-child", npz, path]
        env = {**os.environ, "PYTHONPATH": REPO_ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
        try:
            child = subprocess.run(cmd, capture_output=True, text=True, timeout=CHILD_TIMEOUT_S, env=env)
        except subprocess.TimeoutExpired:
            return False, f"timed out after {CHILD_TIMEOUT_S} s"
    why = f"exit status {child.returncode}: " + " | ".join(child.stderr.strip().splitlines()[-3:])
    return child.returncode == 0 and os.path.isfile(path), why


def render_png(scene: FlowScene, path: str, width: int = 960, height: int = 720, renderer: str = "auto",
               direction=DEFAULT_VIEW) -> str:
    """Render `scene` to the PNG `path` with its legend; -> the renderer used ("open3d" or "numpy").

    renderer "auto": Open3D, falling back to `render_overlay` (with a message on stderr) if it
    fails; "open3d": Open3D or FlowvizError; "numpy": `render_overlay` only."""
    camera = view_camera(scene, width, height, direction)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    note = "rendered by the numpy renderer (--renderer numpy)"
    if renderer in ("auto", "open3d"):
        ok, why = _open3d_png(scene, camera, path)
        if ok:
            stamp_legend(path, scene)
            return "open3d"
        if renderer == "open3d":
            raise FlowvizError(f"Open3D offscreen rendering failed ({why}); try EGL_PLATFORM=surfaceless "
                               "or OPEN3D_CPU_RENDERING=true, or --renderer numpy")
        print(f"[flowviz] Open3D offscreen rendering failed ({why}); drawing the same view with the "
              "numpy fallback renderer instead (tasks.overlay)", file=sys.stderr)
        note = "rendered by the numpy fallback (Open3D offscreen unavailable)"
    from PIL import Image
    Image.fromarray(render_overlay(scene, camera)).save(path)
    stamp_legend(path, scene, note)
    return "numpy"
