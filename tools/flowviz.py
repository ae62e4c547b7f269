"""The flow visualizer: a segmented point cloud with tool flow arrows, from a dataset or a policy.

    python -m tools.flowviz --data DIR --episode E --step T [--png FILE] [--ply FILE] [--html FILE]
    python -m tools.flowviz --checkpoint PATH [--seed S] [--step T] [...]       # live policy rollout
    python -m tools.flowviz --data DIR --episode E --step T --checkpoint PATH     # policy on a demo step

Dataset mode shows the ground-truth flow of the tool points (class 0) under the step's executed
action about its pivot (`fluidsim.pointcloud.tool_flow`; docs/interfaces.md). With a checkpoint it
shows the flow the network predicts before the SVD and the flow the SVD's rigid transform induces,
in two colours (plus the ground truth when the step comes from a dataset). Flows are per inner step
(metres); every arrow is drawn from p to p + scale * flow, one scale for all arrows, shown in the
legend / title / file names (`--scale S`, default: a round number that makes the longest arrow
~15 % of the scene). Points are coloured by class (fluidsim.overlay.CLASS_COLORS).

Outputs: `--png` renders offscreen with Open3D (in a child process, so a broken GPU/EGL stack
cannot take this process down; if it fails, the numpy rasteriser of fluidsim.overlay draws the
same view and says so); `--ply` writes the points and one line set per flow (`FILE` and
`FILE-stem.<flow>_x<scale>.ply`, one segment per tool point); `--html` an interactive Plotly page
(a rollout: one frame per step with a slider). With none of them an Open3D window opens (needs a
display): N / right arrow = next step, P / left arrow = previous step, Q / Esc = quit.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field

import numpy as np

from fluidsim.camera import Camera
from fluidsim.overlay import FLOW_COLORS, class_colors, nice_scale, overlay_cloud, overlay_flow
from fluidsim.pointcloud import tool_flow

TOOL_CLASS = 0
DEFAULT_VIEW = (0.3, 0.5, 1.0)      # from +z (front), a little above and to the right
FOV_DEG = 40.0
LAYER_LABELS = {"ground_truth": "ground-truth flow", "predicted": "predicted flow (before SVD)",
                "svd": "flow of the SVD's transform", "action": "flow of the predicted action"}
LAYER_COLOR_NAMES = {"ground_truth": "magenta", "predicted": "green", "svd": "black", "action": "black"}


class FlowvizError(Exception):
    """Bad input; the message says what to do instead."""


@dataclass
class FlowLayer:
    """Arrows of one kind: from `points` (K, 3) along `flow` (K, 3), world metres per inner step."""
    name: str                       # key of FLOW_COLORS / LAYER_LABELS
    points: np.ndarray
    flow: np.ndarray

    @property
    def color(self) -> tuple:
        return FLOW_COLORS.get(self.name, FLOW_COLORS["svd"])

    @property
    def label(self) -> str:
        return LAYER_LABELS.get(self.name, self.name)


@dataclass
class FlowScene:
    """One step to show: the cloud (M, 3) with classes (M,), its flow layers and the arrow scale."""
    points: np.ndarray
    classes: np.ndarray
    class_names: list
    layers: list = field(default_factory=list)
    title: str = ""
    scale: float = 1.0
    step: int = 0

    def arrow_ends(self) -> np.ndarray:
        ends = [lay.points + self.scale * lay.flow for lay in self.layers]
        return np.concatenate([self.points] + ends) if ends else self.points

    def auto_scale(self) -> float:
        """nice_scale over every layer's longest flow and the cloud's extent."""
        longest = max([float(np.linalg.norm(l.flow, axis=1).max()) for l in self.layers if len(l.flow)],
                      default=0.0)
        extent = float(np.ptp(self.points, axis=0).max()) if len(self.points) else 0.0
        return nice_scale(longest, extent)


# --- scenes --------------------------------------------------------------------------------------
def open_dataset(path: str):
    from tasks.dataset import DemoDataset
    try:
        return DemoDataset(path)
    except FileNotFoundError as e:
        raise FlowvizError(f"{e}; pass --data a dataset folder (e.g. one written by "
                           "`python -m tasks.pour --generate N --out DIR`)") from None
    except ValueError as e:
        raise FlowvizError(str(e)) from None


def dataset_step(data, episode: int, step: int) -> dict:
    """The step dict of `data` (a DemoDataset), or FlowvizError naming the valid ranges."""
    n = data.num_episodes
    if n == 0:
        raise FlowvizError(f"{data.path}: the dataset has no episodes yet; generate some first")
    if not 0 <= episode < n:
        raise FlowvizError(f"{data.path}: no episode {episode}; the dataset has {n} episode(s): pass "
                           f"--episode 0..{n - 1}")
    length = data.episode_length(episode)
    if not 0 <= step < length:
        raise FlowvizError(f"{data.path}: episode {episode} has {length} step(s), no step {step}: pass "
                           f"--step 0..{length - 1}")
    try:
        return data.step(episode, step)
    except ValueError as e:
        raise FlowvizError(str(e)) from None


def ground_truth_layer(step: dict) -> FlowLayer:
    points = np.asarray(step["points"], np.float64)
    tool = points[np.asarray(step["classes"]) == TOOL_CLASS]
    return FlowLayer("ground_truth", tool, tool_flow(tool, step["action"], step["pivot"]))


def policy_layers(policy, obs: dict) -> tuple[np.ndarray, np.ndarray, list]:
    """The policy's view of `obs`: (points (M, 3), classes (M,), layers) with the per-point flow it
    predicts before the SVD ("predicted") and the flow of the SVD's transform ("svd") on its tool
    points. Uses `policy.predict_flow(obs)` when the policy has it (the hook asked of tfn), else
    ToolFlowNet's `flow_and_motion`; a policy with neither (a direct-vector baseline) gets one
    layer, the flow of its predicted action ("action")."""
    import torch

    if hasattr(policy, "predict_flow"):
        out = policy.predict_flow(obs)
        pts = np.asarray(out["points"], np.float64)
        cls = np.asarray(out["classes"]).reshape(-1)
        tool = cls == TOOL_CLASS
        layers = [] if out.get("flow") is None else [
            FlowLayer("predicted", pts[tool], np.asarray(out["flow"], np.float64)[tool])]
        rot, t0 = np.asarray(out["rotation"], np.float64), np.asarray(out["translation"], np.float64)
        q = pts[tool]
        return pts, cls, layers + [FlowLayer("svd" if layers else "action", q, q @ rot.T + t0 - q)]
    try:
        from tfn.data import obs_to_batch
    except ImportError as e:
        raise FlowvizError(f"the tfn package is needed for --checkpoint ({e})") from None
    batch = obs_to_batch(obs, policy.num_classes, policy.cfg.max_points)
    pts = batch["pos"][0].double().numpy()
    cls = batch["x"][0].argmax(-1).numpy()
    tool = cls == TOOL_CLASS
    was_training = policy.training
    policy.eval()
    try:
        with torch.no_grad():
            if hasattr(policy, "flow_and_motion"):
                flow, rot, t0, _ = policy.flow_and_motion(batch)
                pred = flow[0].double().numpy() / float(policy.cfg.target_scale)
                rot, t0 = rot[0].double().numpy(), t0[0].double().numpy()
                q = pts[tool]
                return pts, cls, [FlowLayer("predicted", q, pred[tool]), FlowLayer("svd", q, q @ rot.T + t0 - q)]
            action6 = policy.predict_action(batch)[0].double().numpy()
    finally:
        policy.train(was_training)
    q = pts[tool]
    return pts, cls, [FlowLayer("action", q, tool_flow(q, action6, np.asarray(obs["pivot"], np.float64)))]


def load_payload(path: str) -> dict:
    """The raw tfn checkpoint dict (FlowvizError saying what to pass if it cannot be read)."""
    try:
        from tfn import checkpoint
    except ImportError as e:
        raise FlowvizError(f"the tfn package is needed for --checkpoint ({e})") from None
    try:
        return checkpoint.load_raw(path)
    except (FileNotFoundError, ValueError) as e:
        raise FlowvizError(f"{e}; pass --checkpoint a tfn.train run directory or its best.pt / latest.pt") from None


def load_checkpoint(path: str, task: str, class_names, action_dims):
    """The policy of a tfn checkpoint, refused (FlowvizError) if it was trained for another task
    than `task` with its classes and action dims."""
    from tfn import checkpoint
    from tfn.policies import TaskSpec
    payload = load_payload(path)
    if payload["task"] != task:
        raise FlowvizError(f"{payload['path']}: checkpoint of task {payload['task']!r}, but the data is "
                           f"{task!r}; pass a {payload['task']} dataset or a checkpoint trained on {task}")
    try:
        policy, _ = checkpoint.load_policy(payload["path"], TaskSpec(task, list(class_names),
                                                                     [int(d) for d in action_dims]))
    except ValueError as e:
        raise FlowvizError(f"{e}; use a checkpoint trained on this task") from None
    return policy


def data_scene(data, episode: int, step: int, policy=None) -> FlowScene:
    s = dataset_step(data, episode, step)
    title = f"{data.task}  episode {episode}  step {step}"
    if policy is None:
        return FlowScene(np.asarray(s["points"], np.float64), s["classes"], data.class_names,
                         [ground_truth_layer(s)], title, step=step)
    obs = {"points": s["points"], "classes": s["classes"], "pivot": s["pivot"], "tool_pose": s["tool_pose"],
           "state": s["state"]}
    pts, cls, layers = policy_layers(policy, obs)
    return FlowScene(pts, cls, data.class_names, [ground_truth_layer(s)] + layers,
                     title + f"  ({policy.method_name})", step=step)


class PolicyRollout:
    """A live rollout of a checkpoint's policy from `seed`, through the task API; steps on demand."""

    def __init__(self, path: str, seed: int | None):
        payload = load_payload(path)
        from tfn.config import config_from_dict
        from tfn.rollout import make_env, spec_field
        cfg = config_from_dict(payload["config"])
        try:
            self.env = make_env(cfg.eval.env_factory, payload["task"], cfg.data.task_overrides)
        except (KeyError, ImportError, ValueError) as e:
            raise FlowvizError(f"{payload['path']}: cannot make the env of task {payload['task']!r} with "
                               f"{cfg.eval.env_factory!r} ({e.args[0] if e.args else e}); pass a checkpoint "
                               "trained on one of those tasks, or --data DIR of this task's demonstrations") from None
        info = self.env.unwrapped.spec_info
        self.class_names = list(spec_field(info, "class_names"))
        self.policy = load_checkpoint(payload["path"], payload["task"], self.class_names,
                                      [int(d) for d in spec_field(info, "action_dims")])
        self.task = payload["task"]
        self.seed = cfg.eval.seed_start if seed is None else int(seed)
        obs, info = self.env.reset(seed=self.seed)
        self.observations, self.successes, self.done = [obs], [bool(info.get("success", False))], False

    def scene(self, t: int) -> FlowScene:
        """The scene at step min(t, last step of the episode), stepping the env as needed."""
        while len(self.observations) <= t and not self.done:
            obs, _, terminated, truncated, info = self.env.step(self.policy.act(self.observations[-1]))
            self.observations.append(obs)
            self.successes.append(bool(info.get("success", False)))
            self.done = bool(terminated or truncated)
        t = min(t, len(self.observations) - 1)
        pts, cls, layers = policy_layers(self.policy, self.observations[t])
        return FlowScene(pts, cls, self.class_names, layers, f"{self.task}  seed {self.seed}  step {t}  "
                         f"({self.policy.method_name}, success so far: {self.successes[t]})", step=t)

    def close(self) -> None:
        self.env.close()


# --- views ---------------------------------------------------------------------------------------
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
    eye = centre + d * radius / np.sin(half) * 1.05
    up = (0.0, 1.0, 0.0) if abs(d[1]) < 0.99 else (0.0, 0.0, -1.0)
    return Camera(tuple(eye), tuple(centre), FOV_DEG, int(width), int(height), up)


def legend_lines(scene: FlowScene) -> list:
    """[(text, rgb or None)]: title, scale, one line per flow layer and per class."""
    lines = [(scene.title, None), (f"arrows: flow per inner step x {scene.scale:g}", None)]
    lines += [(f"{lay.label} ({len(lay.points)} tool points)", lay.color) for lay in scene.layers]
    if not any(len(lay.points) for lay in scene.layers):
        lines.append(("no tool points (class 0) in this step", None))
    present = sorted(set(np.asarray(scene.classes).tolist()))
    for c in present:
        name = scene.class_names[c] if c < len(scene.class_names) else f"class {c}"
        lines.append((f"class {c}: {name}", tuple(int(x) for x in class_colors([c])[0])))
    return lines


def stamp_legend(png: str, scene: FlowScene, note: str | None = None) -> None:
    """Write the legend into the top-left corner of the PNG file (PIL)."""
    from PIL import Image, ImageDraw, ImageFont
    img = Image.open(png).convert("RGB")
    draw = ImageDraw.Draw(img)
    size = max(10, img.height // 45)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:          # Pillow < 10.1: fixed bitmap font
        font = ImageFont.load_default()
    lines = legend_lines(scene) + ([(note, None)] if note else [])
    y = 4
    for text, color in lines:
        x = 4
        if color is not None:
            draw.rectangle([x, y + 2, x + size - 2, y + size], fill=tuple(color))
            x += size + 2
        draw.text((x, y), text, fill=(0, 0, 0), font=font)
        y += size + 4
    img.save(png)


# --- Open3D geometry -----------------------------------------------------------------------------
def open3d_geometries(scene: FlowScene) -> list:
    """[(name, geometry, kind)] with kind "points", "lines" or "tips" (arrow ends)."""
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


def layer_ply_path(path: str, layer: FlowLayer, scale: float) -> str:
    stem = path[:-4] if path.lower().endswith(".ply") else path
    return f"{stem}.{layer.name}_x{scale:g}.ply"


def write_ply(scene: FlowScene, path: str) -> list:
    """The coloured points to `path`, each flow layer's line set (one segment per tool point, from
    p to p + scale * flow) to `layer_ply_path`; -> the paths written."""
    import open3d as o3d
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    geoms = dict((name, g) for name, g, _ in open3d_geometries(scene))
    written = []
    if not o3d.io.write_point_cloud(path, geoms["points"]):
        raise FlowvizError(f"{path}: Open3D could not write the point cloud")
    written.append(path)
    for lay in scene.layers:
        p = layer_ply_path(path, lay, scene.scale)
        if len(lay.points) == 0:    # Open3D cannot write an empty line set
            print(f"[flowviz] no tool points in this step: no {lay.name} line set written", file=sys.stderr)
            continue
        if not o3d.io.write_line_set(p, geoms[lay.name]):
            raise FlowvizError(f"{p}: Open3D could not write the line set")
        written.append(p)
    return written


def _save_scene_npz(scene: FlowScene, camera: Camera, path: str) -> None:
    arrays = {"points": scene.points, "classes": np.asarray(scene.classes), "scale": np.array(scene.scale),
              "names": np.array([lay.name for lay in scene.layers], dtype=str), "K": camera.intrinsics(),
              "extrinsic": camera.world_to_camera(), "size": np.array([camera.width, camera.height])}
    for i, lay in enumerate(scene.layers):
        arrays[f"layer{i}_points"], arrays[f"layer{i}_flow"] = lay.points, lay.flow
    np.savez(path, **arrays)


def _render_child(npz: str, png: str) -> int:
    """The child process of `render_png`: Open3D's OffscreenRenderer on white, unlit, with
    post-processing off so the colours stay exact."""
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


def render_numpy(scene: FlowScene, camera: Camera) -> np.ndarray:
    """The same view drawn by fluidsim.overlay's rasteriser (the fallback of `render_png`)."""
    px = max(1.0, camera.width / 480)
    img = overlay_cloud(np.full((camera.height, camera.width, 3), 255, np.uint8), camera, scene.points,
                        scene.classes, radius=px)
    for lay in scene.layers:
        img = overlay_flow(img, camera, lay.points, lay.flow, scene.scale, lay.color, thickness=px)
    return img


def render_png(scene: FlowScene, path: str, width: int = 960, height: int = 720, renderer: str = "auto",
               direction=DEFAULT_VIEW) -> str:
    """Render `scene` to the PNG `path` with its legend; -> the renderer used ("open3d" or "numpy")."""
    camera = view_camera(scene, width, height, direction)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    used, note = "numpy", None
    if renderer in ("auto", "open3d"):
        with tempfile.TemporaryDirectory() as tmp:
            npz = os.path.join(tmp, "scene.npz")
            _save_scene_npz(scene, camera, npz)
            cmd = [sys.executable, "-m", "tools.flowviz", "--render-child", npz, path]
            root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
            env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
            try:
                child = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=env)
                ok, why = child.returncode == 0 and os.path.isfile(path), child.stderr.strip().splitlines()[-3:]
                why = f"exit status {child.returncode}: " + " | ".join(why)
            except subprocess.TimeoutExpired:
                ok, why = False, "timed out after 180 s"
        if ok:
            used = "open3d"
        elif renderer == "open3d":
            raise FlowvizError(f"Open3D offscreen rendering failed ({why}); try EGL_PLATFORM=surfaceless "
                               "or OPEN3D_CPU_RENDERING=true, or --renderer numpy")
        else:
            print(f"[flowviz] Open3D offscreen rendering failed ({why}); drawing the same view with the "
                  "numpy fallback renderer instead (fluidsim.overlay)", file=sys.stderr)
            note = "rendered by the numpy fallback (Open3D offscreen unavailable)"
    if used == "numpy":
        from PIL import Image
        Image.fromarray(render_numpy(scene, camera)).save(path)
        note = note or "rendered by the numpy renderer (--renderer numpy)"
    stamp_legend(path, scene, note)
    return used


def write_html(scenes: list, path: str) -> str:
    """An interactive Plotly page of one scene, or of several (a slider over the steps)."""
    import plotly.graph_objects as go

    def traces(scene: FlowScene) -> list:
        out = []
        for c in sorted(set(np.asarray(scene.classes).tolist())):
            p = scene.points[np.asarray(scene.classes) == c]
            name = scene.class_names[c] if c < len(scene.class_names) else f"class {c}"
            rgb = "rgb({},{},{})".format(*class_colors([c])[0])
            out.append(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers", name=f"class {c}: {name}",
                                    marker=dict(size=2, color=rgb)))
        for lay in scene.layers:
            ends = lay.points + scene.scale * lay.flow
            seg = np.full((3 * len(ends), 3), np.nan)
            seg[0::3], seg[1::3] = lay.points, ends
            seg = seg.astype(object)
            seg[2::3] = None
            rgb = "rgb({},{},{})".format(*lay.color)
            out.append(go.Scatter3d(x=seg[:, 0], y=seg[:, 1], z=seg[:, 2], mode="lines", legendgroup=lay.name,
                                    line=dict(color=rgb, width=3), name=f"{lay.label} x{scene.scale:g}"))
            out.append(go.Scatter3d(x=ends[:, 0], y=ends[:, 1], z=ends[:, 2], mode="markers", showlegend=False,
                                    marker=dict(size=2.5, color=rgb), legendgroup=lay.name, name=f"{lay.name} tips"))
        return out

    def title(scene: FlowScene) -> str:
        return f"{scene.title} — arrows: flow per inner step x {scene.scale:g}"

    fig = go.Figure(data=traces(scenes[0]))
    fig.update_layout(title=title(scenes[0]), legend=dict(itemsizing="constant"),
                      scene=dict(aspectmode="data", camera=dict(up=dict(x=0, y=1, z=0))))
    if len(scenes) > 1:
        fig.frames = [go.Frame(data=traces(s), name=str(s.step), layout=dict(title=title(s))) for s in scenes]
        animate = dict(mode="immediate", frame=dict(duration=0, redraw=True))
        fig.update_layout(sliders=[dict(active=0, currentvalue=dict(prefix="step "), steps=[
            dict(label=str(s.step), method="animate", args=[[str(s.step)], animate]) for s in scenes])])
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.write_html(path, include_plotlyjs=True)   # self-contained: opens without internet
    return path


def has_display() -> bool:
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def show_window(scene_at, t0: int, scale_for) -> None:
    """Open3D window on scene_at(t); N / right = next step, P / left = previous, Q / Esc = quit."""
    import open3d as o3d
    state = {"t": t0}
    first = scale_for(scene_at(t0))
    vis = o3d.visualization.VisualizerWithKeyCallback()
    if not vis.create_window(f"flowviz - {first.title} - arrows x {first.scale:g} (N/P: step, Q: quit)", 1280, 900):
        raise FlowvizError("cannot open a window (no usable display); use --png FILE, --ply FILE or --html FILE")

    def show(scene, reset):
        vis.clear_geometries()
        for _, g, _ in open3d_geometries(scene):
            vis.add_geometry(g, reset_bounding_box=reset)
        print(f"[flowviz] {scene.title}; arrows x {scene.scale:g}; " +
              ", ".join(f"{lay.label}: {LAYER_COLOR_NAMES.get(lay.name, '')}" for lay in scene.layers), flush=True)

    def move(delta):
        def callback(_vis):
            try:
                scene = scale_for(scene_at(max(0, state["t"] + delta)))
            except FlowvizError as e:
                print(f"[flowviz] {e}", flush=True)
                return False
            state["t"] = scene.step          # a rollout that ended stays at its last step
            show(scene, False)
            return True
        return callback

    show(first, True)
    vis.get_render_option().point_size = 4.0
    for key in (ord("N"), 262):
        vis.register_key_callback(key, move(+1))
    for key in (ord("P"), 263):
        vis.register_key_callback(key, move(-1))
    vis.register_key_callback(ord("Q"), lambda v: v.close() or False)
    vis.run()
    vis.destroy_window()



# --- command line --------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tools.flowviz", description=__doc__.split("\n\n")[0],
                                epilog="Colours: points by class (tool orange); ground-truth flow magenta, "
                                       "predicted flow green, flow of the SVD's transform black.")
    p.add_argument("--data", help="dataset folder (tasks.dataset format)")
    p.add_argument("--episode", type=int, default=0, help="episode index in the dataset (default 0)")
    p.add_argument("--step", type=int, default=0, help="step index (default 0); a rollout runs up to it")
    p.add_argument("--checkpoint", help="tfn checkpoint file or run directory: show the policy's flow")
    p.add_argument("--seed", type=int, default=None, help="rollout seed (default: the run's first evaluation seed)")
    p.add_argument("--scale", type=float, default=None, help="arrow length per metre of flow (default: automatic)")
    p.add_argument("--png", help="render offscreen to this PNG")
    p.add_argument("--ply", help="write the points and the flow line sets as PLY")
    p.add_argument("--html", help="write an interactive Plotly page")
    p.add_argument("--size", default="960x720", help="PNG size WxH (default 960x720)")
    p.add_argument("--view", default=",".join(map(str, DEFAULT_VIEW)),
                   help="viewing direction x,y,z from the scene centre toward the eye (default %(default)s)")
    p.add_argument("--renderer", choices=("auto", "open3d", "numpy"), default="auto",
                   help="PNG renderer: auto = Open3D offscreen, numpy fallback if that fails")
    p.add_argument("--render-child", nargs=2, metavar=("NPZ", "PNG"), help=argparse.SUPPRESS)
    return p


def run(args) -> list:
    """Do what the parsed arguments ask; -> list of lines describing what was written."""
    if args.scale is not None and not (np.isfinite(args.scale) and args.scale > 0):
        raise FlowvizError(f"--scale must be a positive number, got {args.scale}")
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
        direction = [float(v) for v in args.view.split(",")]
        assert width > 0 and height > 0 and len(direction) == 3 and np.linalg.norm(direction) > 0
    except (ValueError, AssertionError):
        raise FlowvizError(f"--size must look like 960x720 and --view like 0.3,0.5,1 (got {args.size!r}, "
                           f"{args.view!r})") from None
    if not (args.png or args.ply or args.html) and not has_display():
        raise FlowvizError("no display here for the interactive window; write a file instead with "
                           "--png FILE (offscreen render), --ply FILE or --html FILE")
    if args.data is None and args.checkpoint is None:
        raise FlowvizError("nothing to show: pass --data DIR --episode E --step T (a dataset step) or "
                           "--checkpoint PATH [--seed S] (a policy rollout)")
    if args.step < 0 or args.episode < 0:
        raise FlowvizError("--episode and --step count from 0")

    def scale_for(scene: FlowScene) -> FlowScene:
        scene.scale = float(args.scale) if args.scale is not None else scene.auto_scale()
        return scene

    rollout = None
    try:
        if args.data is not None:
            data = open_dataset(args.data)
            policy = None
            if args.checkpoint:
                policy = load_checkpoint(args.checkpoint, data.task, data.class_names, data.action_dims)
            scene_at = lambda t: data_scene(data, args.episode, t, policy)   # noqa: E731
            history = [scale_for(scene_at(args.step))]
        else:
            rollout = PolicyRollout(args.checkpoint, args.seed)
            scene_at = rollout.scene
            history = [scale_for(rollout.scene(args.step))]
            if args.html:   # every step up to T on the page's slider, at one scale
                history = [scale_for(rollout.scene(t)) for t in range(history[-1].step)] + history
                common = float(args.scale) if args.scale is not None else min(s.auto_scale() for s in history)
                for s in history:
                    s.scale = common
        scene = history[-1]
        written = []
        if args.png:
            used = render_png(scene, args.png, width, height, args.renderer, direction)
            written.append(f"{args.png} (rendered by {used}; arrows x {scene.scale:g})")
        if args.ply:
            paths = write_ply(scene, args.ply)
            written += [paths[0]] + [f"{p} (arrows x {scene.scale:g})" for p in paths[1:]]
        if args.html:
            written.append(f"{write_html(history, args.html)} (arrows x {scene.scale:g})")
        if not written:
            show_window(scene_at, args.step, scale_for)
        return written
    finally:
        if rollout is not None:
            rollout.close()


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.render_child:
        return _render_child(*args.render_child)
    try:
        written = run(args)
    except FlowvizError as e:
        print(f"flowviz: error: {e}", file=sys.stderr)
        return 2
    for line in written:
        print(f"[flowviz] wrote {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
