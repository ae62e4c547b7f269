"""tools.flowviz on a small synthetic dataset: offscreen PNG, PLY round trip, HTML, checkpoints, bad input.

The dataset: a box-shaped tool cloud (class 0) moved by a known action about its pivot each step,
a target cloud (class 1) and some "water" (class 2), written with tasks.dataset's writer.
"""

import subprocess
import sys

import numpy as np
import pytest

from fluidsim.pointcloud import tool_flow
from tasks.dataset import DatasetWriter
from tasks.overlay import FLOW_COLORS
from tools import flowviz

CLASS_NAMES = ["tool", "target", "water"]
ACTION = np.array([0.004, 0.002, 0.0, 0.0, 0.0, 0.01])    # per inner step: m, rad (about z)
STEPS = 3


def box_surface(lo, hi, n=6) -> np.ndarray:
    """Points on the faces of the axis-aligned box [lo, hi], n per edge."""
    g = np.linspace(0.0, 1.0, n)
    a, b = (x.ravel() for x in np.meshgrid(g, g, indexing="ij"))
    faces = []
    for axis in range(3):
        u, v = [i for i in range(3) if i != axis]
        for side in (0.0, 1.0):
            q = np.zeros((n * n, 3))
            q[:, axis], q[:, u], q[:, v] = side, a, b
            faces.append(q)
    unit = np.unique(np.concatenate(faces).round(9), axis=0)
    return np.asarray(lo) + unit * (np.asarray(hi) - np.asarray(lo))


def write_synthetic_dataset(path, task="Synthetic-3D") -> str:
    rng = np.random.default_rng(0)
    tool = box_surface([-0.1, 0.0, -0.05], [0.0, 0.12, 0.05])
    target = rng.uniform([0.15, 0.0, -0.05], [0.25, 0.12, 0.05], (150, 3))
    water = rng.uniform([-0.09, 0.01, -0.04], [-0.01, 0.06, 0.04], (100, 3))
    pivot = np.array([-0.05, 0.0, 0.0])
    steps = []
    for _ in range(STEPS):
        pose = np.eye(4)
        pose[:3, 3] = pivot
        steps.append({"points": np.concatenate([tool, target, water]),
                      "classes": np.repeat([0, 1, 2], [len(tool), len(target), len(water)]),
                      "tool_pose": pose, "pivot": pivot, "action": ACTION, "state": np.zeros(2)})
        tool = tool + tool_flow(tool, ACTION, pivot)
        pivot = pivot + ACTION[:3]
    writer = DatasetWriter(str(path), task, CLASS_NAMES, [0, 1, 5])
    writer.add_episode(0, steps)
    return str(path)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("flowviz") / "demos")


def _run(capsys, *args):
    code = flowviz.main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def _near(img, color, tol=60):
    return np.abs(img.astype(int) - np.asarray(color)).sum(-1) <= tol


def test_png_is_rendered_offscreen_with_arrows_where_the_tool_is(dataset, tmp_path, capsys):
    from PIL import Image
    png = tmp_path / "step.png"
    code, out, err = _run(capsys, "--data", dataset, "--episode", 0, "--step", 1, "--png", png, "--size", "320x240")
    assert code == 0, err
    assert "rendered by open3d" in out, (out, err)     # Open3D's OffscreenRenderer, not the fallback
    img = np.asarray(Image.open(png).convert("RGB"))
    assert img.shape == (240, 320, 3)
    assert (img != 255).any(-1).mean() > 0.02           # not blank
    # where the tool and its arrows project, with the same camera the renderer used
    scene = flowviz.data_scene(flowviz.open_dataset(dataset), 0, 1)
    scene.scale = scene.auto_scale()
    assert f"x {scene.scale:g}" in out
    cam = flowviz.view_camera(scene, 320, 240)
    tool = scene.layers[0]
    uv, _ = cam.project(np.concatenate([tool.points, tool.points + scene.scale * tool.flow]))
    (u0, v0), (u1, v1) = np.floor(uv.min(0)).astype(int) - 3, np.ceil(uv.max(0)).astype(int) + 3
    magenta = _near(img, FLOW_COLORS["ground_truth"])
    magenta[:70, :200] = False                            # the legend's swatch
    inside = magenta[max(v0, 0):v1, max(u0, 0):u1].sum()
    assert inside > 100
    assert magenta.sum() - inside <= 0.02 * magenta.sum()   # arrows only there


def test_numpy_renderer_draws_the_ground_truth_arrows(dataset, tmp_path, capsys):
    from PIL import Image
    png = tmp_path / "numpy.png"
    code, out, err = _run(capsys, "--data", dataset, "--step", 0, "--png", png, "--size", "320x240",
                          "--renderer", "numpy", "--scale", 10)
    assert code == 0, err
    assert "rendered by numpy" in out and "x 10" in out
    img = np.asarray(Image.open(png).convert("RGB"))
    assert _near(img[80:], FLOW_COLORS["ground_truth"], 10).sum() > 100


def test_overlay_renderer_ends_every_arrow_where_the_view_camera_projects_it(dataset):
    scene = flowviz.data_scene(flowviz.open_dataset(dataset), 0, 1)
    scene.scale = 10.0
    cam = flowviz.view_camera(scene, 320, 240)
    img = flowviz.render_overlay(scene, cam)
    tool = scene.layers[0]
    uv, _ = cam.project(tool.points + scene.scale * tool.flow)
    u, v = np.floor(uv).astype(int).T
    assert np.all(img[v, u] == np.asarray(FLOW_COLORS["ground_truth"], np.uint8))


def test_module_runs_as_a_command():
    import os
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run([sys.executable, "-m", "tools.flowviz", "--help"], capture_output=True, text=True,
                         cwd=root, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "--renderer {auto,open3d,numpy}" in out.stdout and "--render-child" not in out.stdout


def test_ply_round_trips_one_segment_per_tool_point(dataset, tmp_path, capsys):
    import open3d as o3d
    ply = tmp_path / "step.ply"
    code, out, err = _run(capsys, "--data", dataset, "--step", 2, "--ply", ply, "--scale", 20)
    assert code == 0, err
    step = flowviz.open_dataset(dataset).step(0, 2)
    tool = step["points"][step["classes"] == 0].astype(np.float64)
    cloud = o3d.io.read_point_cloud(str(ply))
    assert len(cloud.points) == len(step["points"]) and cloud.has_colors()
    lines = o3d.io.read_line_set(str(tmp_path / "step.ground_truth_x20.ply"))
    assert len(lines.lines) == len(tool)
    seg = np.asarray(lines.lines)
    pts = np.asarray(lines.points)
    np.testing.assert_allclose(pts[seg[:, 0]], tool, atol=1e-6)
    np.testing.assert_allclose(pts[seg[:, 1]] - pts[seg[:, 0]], 20 * tool_flow(tool, ACTION, step["pivot"]), atol=1e-5)


def test_html_page_holds_the_traces(dataset, tmp_path, capsys):
    page = tmp_path / "step.html"
    code, _, err = _run(capsys, "--data", dataset, "--step", 1, "--html", page, "--scale", 5)
    assert code == 0, err
    text = page.read_text()
    for name in ("class 0: tool", "class 1: target", "class 2: water", "ground-truth flow x5", '"scatter3d"'):
        assert name in text, name


@pytest.mark.parametrize("args, hint", [
    (["--episode", 3], "--episode 0..0"),
    (["--step", 7], "--step 0..2"),
    (["--step", -1], "count from 0"),
    (["--scale", -2], "--scale must be a positive"),
    (["--size", "big"], "--size must look like 960x720"),
    (["--size", "0x10"], "--size must look like 960x720"),
    (["--view", "1,2"], "--view like 0.3,0.5,1"),
    (["--view", "0,0,0"], "--view like 0.3,0.5,1"),
], ids=["episode", "step", "negative_step", "scale", "size_text", "size_zero", "view_2d", "view_zero"])
def test_missing_dataset_step_says_what_to_pass(dataset, tmp_path, capsys, args, hint):
    code, _, err = _run(capsys, "--data", dataset, *args, "--ply", tmp_path / "x.ply")
    assert code == 2 and hint in err and "Traceback" not in err


def test_missing_dataset_folder(tmp_path, capsys):
    code, _, err = _run(capsys, "--data", tmp_path / "nowhere", "--png", tmp_path / "x.png")
    assert code == 2 and "no dataset manifest" in err and "--data" in err


def test_no_display_without_file_outputs(dataset, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    code, _, err = _run(capsys, "--data", dataset, "--step", 0)
    assert code == 2
    assert "no display" in err and "--png FILE" in err and "--html FILE" in err


# --- checkpoints (needs tfn) ---------------------------------------------------------------------
def _checkpoint(path, task, class_names, factory="tasks", method="toolflownet"):
    torch = pytest.importorskip("torch")
    from tfn import checkpoint
    from tfn.config import Config, config_to_dict
    from tfn.policies import PolicyConfig, TaskSpec, build_policy
    torch.manual_seed(0)
    cfg = Config(task=task, protocol="test")
    cfg.policy = PolicyConfig(method=method, max_points=128, neighbors1=8, neighbors2=8)
    cfg.eval.env_factory, cfg.eval.seed_start = factory, 3
    policy = build_policy(cfg.policy, TaskSpec(task, class_names, [0, 1, 5]))
    checkpoint.save(str(path), policy, config_to_dict(cfg))
    return str(path)


def test_checkpoint_on_a_dataset_step_shows_predicted_and_svd_flow(dataset, tmp_path, capsys):
    ckpt = _checkpoint(tmp_path / "syn.pt", "Synthetic-3D", CLASS_NAMES)
    code, out, err = _run(capsys, "--data", dataset, "--step", 1, "--checkpoint", ckpt, "--ply", tmp_path / "p.ply",
                          "--html", tmp_path / "p.html", "--scale", 10)
    assert code == 0, err
    for layer in ("ground_truth", "predicted", "svd"):
        assert (tmp_path / f"p.{layer}_x10.ply").is_file(), out
    text = (tmp_path / "p.html").read_text()
    assert "predicted flow (before SVD) x10" in text and "flow of the SVD's transform x10" in text


def test_checkpoint_of_another_task_is_refused(dataset, tmp_path, capsys):
    ckpt = _checkpoint(tmp_path / "other.pt", "FakePlace-3D", ["tool", "target"])
    code, _, err = _run(capsys, "--data", dataset, "--checkpoint", ckpt, "--png", tmp_path / "x.png")
    assert code == 2 and "checkpoint of task 'FakePlace-3D'" in err and "Traceback" not in err


def test_rollout_of_a_task_without_an_env_is_refused(tmp_path, capsys):
    ckpt = _checkpoint(tmp_path / "unknown.pt", "Synthetic-3D", CLASS_NAMES)   # the task package has no such env
    code, _, err = _run(capsys, "--checkpoint", ckpt, "--seed", 0, "--ply", tmp_path / "x.ply")
    assert code == 2 and "cannot make the env of task 'Synthetic-3D'" in err


def test_missing_checkpoint(dataset, tmp_path, capsys):
    pytest.importorskip("torch")
    code, _, err = _run(capsys, "--data", dataset, "--checkpoint", tmp_path / "none.pt", "--ply", tmp_path / "x.ply")
    assert code == 2 and "no checkpoint here" in err


def test_live_rollout_of_a_policy(tmp_path, capsys):
    """A live rollout through the task API (the fake task of the tfn tests, no simulator)."""
    pytest.importorskip("test_tfn_fake_env")
    ckpt = _checkpoint(tmp_path / "fake.pt", "FakePlace-3D", ["tool", "target"], "fake")
    code, out, err = _run(capsys, "--checkpoint", ckpt, "--seed", 4, "--step", 2, "--html", tmp_path / "r.html",
                          "--ply", tmp_path / "r.ply", "--scale", 50)
    assert code == 0, err
    assert (tmp_path / "r.predicted_x50.ply").is_file() and (tmp_path / "r.svd_x50.ply").is_file()
    text = (tmp_path / "r.html").read_text()
    assert "FakePlace-3D  seed 4  step 2" in text and '"sliders"' in text.replace(" ", "")


def test_direct_vector_policy_gets_its_action_flow(dataset, tmp_path, capsys):
    ckpt = _checkpoint(tmp_path / "dv.pt", "Synthetic-3D", CLASS_NAMES, method="directvector")
    code, out, err = _run(capsys, "--data", dataset, "--checkpoint", ckpt, "--ply", tmp_path / "d.ply", "--scale", 1)
    assert code == 0, err
    assert (tmp_path / "d.action_x1.ply").is_file()


def test_window_steps_through_time_by_keys(dataset, capsys, monkeypatch):
    """The interactive window's key callbacks, with a stand-in for Open3D's window (no display here)."""
    import open3d as o3d

    class FakeWindow:
        def __init__(self):
            self.callbacks, self.geometries, self.title = {}, [], None

        def create_window(self, title, *size):
            self.title = title
            return True

        def clear_geometries(self):
            self.geometries = []

        def add_geometry(self, g, reset_bounding_box=True):
            self.geometries.append(g)

        def get_render_option(self):
            return type("Options", (), {})()

        def register_key_callback(self, key, fn):
            self.callbacks[key] = fn

        def run(self):   # the user presses N, N, N (past the last step), P
            for key in "NNNP":
                self.callbacks[ord(key)](self)
            assert len(self.geometries) == 3 and 262 in self.callbacks and 263 in self.callbacks

        def close(self):
            pass

        def destroy_window(self):
            pass

    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(o3d.visualization, "VisualizerWithKeyCallback", FakeWindow)
    code, out, err = _run(capsys, "--data", dataset, "--step", 0, "--scale", 10)
    assert code == 0, err
    shown = [line.split(";")[0] for line in out.splitlines() if line.startswith("[flowviz] Synthetic")]
    assert shown == [f"[flowviz] Synthetic-3D  episode 0  step {t}" for t in (0, 1, 2, 1)], out
    assert "has 3 step(s), no step 3" in out and "arrows x 10" in out


@pytest.fixture
def broken_offscreen(monkeypatch):
    """The render child fails as on a machine without a usable Vulkan/EGL stack."""
    def broken(cmd, **kw):
        return subprocess.CompletedProcess(cmd, -11, "", "Segmentation fault (core dumped)")
    monkeypatch.setattr(subprocess, "run", broken)


def test_failed_offscreen_renderer_falls_back_and_says_so(dataset, tmp_path, capsys, broken_offscreen):
    from PIL import Image
    png = tmp_path / "fallback.png"
    code, out, err = _run(capsys, "--data", dataset, "--png", png, "--size", "320x240")
    assert code == 0 and "rendered by numpy" in out
    assert "Open3D offscreen rendering failed" in err and "numpy fallback" in err
    img = np.asarray(Image.open(png).convert("RGB"))
    assert _near(img[80:], FLOW_COLORS["ground_truth"], 10).sum() > 100


def test_failed_offscreen_renderer_asked_for_by_name_is_an_error(dataset, tmp_path, capsys, broken_offscreen):
    code, _, err = _run(capsys, "--data", dataset, "--png", tmp_path / "x.png", "--renderer", "open3d")
    assert code == 2 and "EGL_PLATFORM=surfaceless" in err and "--renderer numpy" in err


def test_policy_hook_predict_flow_is_used_when_present():
    """A policy with the requested hook `predict_flow(obs) -> dict` (see tools.flowviz.data.policy_layers)."""
    pytest.importorskip("torch")
    pts = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.5, 0.5, 0.5]])
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])   # 90 degrees about z

    class HookedPolicy:
        def predict_flow(self, obs):
            return {"points": pts, "classes": np.array([0, 0, 1]), "flow": np.full((3, 3), 0.01),
                    "rotation": rot, "translation": np.array([0.0, 0.0, 0.02]), "action": np.zeros(3)}

    _, _, layers = flowviz.policy_layers(HookedPolicy(), {})
    assert [lay.name for lay in layers] == ["predicted", "svd"]
    np.testing.assert_allclose(layers[0].flow, np.full((2, 3), 0.01))
    np.testing.assert_allclose(layers[1].flow, [[0.0, 0.0, 0.02], [-0.1, 0.1, 0.02]], atol=1e-12)
