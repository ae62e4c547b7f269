"""tfn.real: a recording of the simulator's demonstrator converted like a real one, and checked
against the simulator's own truth; the converter's refusals; a replay through tfn.serve."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

torch.set_num_threads(1)   # small tensors: a second thread only waits

from fluidsim.shapes import box_sdf
from fluidsim.transforms import make_pose
from tasks.dataset import DemoDataset
from tfn import real

T_EE_TOOL = make_pose(rotation=(0.0, 0.3, 0.0), position=(0.0, 0.12, 0.02))    # a gripper above the cup
STEPS = 30


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """PourWater-3D seed 0, 30 env steps, recorded and converted -> (recording dir, truth, episode, meta)."""
    tmp = tmp_path_factory.mktemp("real")
    truth = real.record_from_sim("PourWater-3D", str(tmp / "rec"), seed=0, steps=STEPS, t_ee_tool=T_EE_TOOL)
    real.convert(str(tmp / "rec"), str(tmp / "data"), real.ConvertOptions(tool_points=300))
    data = DemoDataset(str(tmp / "data"))
    return tmp / "rec", truth, data.episode(0), data


def _tool_shape():
    import tasks
    env = tasks.make("PourWater-3D")
    env.reset(seed=0)
    shapes = list(env.unwrapped.world.tools)
    env.close()
    return shapes


def test_tool_points_lie_on_the_posed_tool(converted):
    """Up to sampling, the converted tool points are the simulated tool's: each lies on the surface
    of one of the cup's wall boxes at its recorded pose (1e-5 m: float32 storage)."""
    _, truth, ep, _ = converted
    cup = _tool_shape()[0]
    offsets = ep["offsets"]
    for t in range(len(offsets) - 1):
        pts = ep["points"][offsets[t]:offsets[t + 1]][ep["classes"][offsets[t]:offsets[t + 1]] == 0]
        pose = ep["tool_pose"][t].astype(np.float64)
        local = (pts - pose[:3, 3]) @ pose[:3, :3]
        on_a_wall = np.min([np.abs(box_sdf(local, p.center, p.half)) for p in cup.parts()], axis=0)
        assert len(pts) == 300 and float(on_a_wall.max()) < 1e-5, t


def test_target_points_are_the_target_cup(converted):
    """The HSV box picks the target cup's pixels: every target point is on it (within 3 mm, a
    pixel's footprint at that range), and there are enough of them to segment it."""
    _, _, ep, _ = converted
    import tasks
    env = tasks.make("PourWater-3D")
    env.reset(seed=0)
    world = env.unwrapped.world
    target, pose = world.tools[1], world.tool_pose(1)
    env.close()
    pts = ep["points"][ep["classes"] == 1].astype(np.float64)
    local = (pts - pose[:3, 3]) @ pose[:3, :3]
    assert len(pts) > 100 and float(np.abs(target.sdf(local)).max()) < 3e-3


def test_composed_actions_are_long_enough_and_sum_to_the_recorded_motion(converted):
    """Each action moves the pivot at least 1 cm; together they take it from the first pose to the
    last kept one, which equals the simulator's executed motion over those steps (1e-5 m)."""
    _, truth, ep, _ = converted
    moves = ep["action"][:, :3].astype(np.float64)
    assert np.all(np.linalg.norm(moves, axis=1) >= 0.01 - 1e-6)
    kept = real.compose(truth["pivots"], 0.01)
    np.testing.assert_allclose(moves.sum(0), truth["pivots"][kept[-1]] - truth["pivots"][0], atol=1e-5)
    executed = truth["actions"][:kept[-1], :3].sum(0) * truth["action_repeat"]
    np.testing.assert_allclose(moves.sum(0), executed, atol=1e-5)


def test_flow_labels_are_the_tool_points_true_displacement(converted):
    """tfn.data's flow of a converted step (the composed action about the pivot) moves each tool
    point to where the next kept pose puts it (1e-5 m)."""
    _, _, ep, data = converted
    from tfn.data import FlowDataset
    samples = FlowDataset(data, max_points=4000, scale=1.0)          # flow labels in metres
    for t in range(len(ep["offsets"]) - 2):
        sample = samples[t]
        tool = sample["tool"].numpy()
        pts, flow = sample["pos"].numpy()[tool].astype(np.float64), sample["flow"].numpy()[tool]
        a, b = ep["tool_pose"][t].astype(np.float64), ep["tool_pose"][t + 1].astype(np.float64)
        moved = (pts - a[:3, 3]) @ a[:3, :3] @ b[:3, :3].T + b[:3, 3]
        np.testing.assert_allclose(pts + flow, moved, atol=1e-5)


def _broken(rec, tmp_path, edit):
    import shutil
    dst = tmp_path / "broken"
    shutil.copytree(rec, dst)
    edit(dst)
    return dst


def _edit_step(dst, t, **changes):
    path = dst / f"step_{t:05d}.npz"
    with np.load(path) as z:
        arrays = dict(z)
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    np.savez(path, **arrays)


def _edit_meta(dst, **changes):
    meta = json.loads((dst / "recording.json").read_text())
    for k, v in changes.items():
        if v is None:
            meta.pop(k)
        else:
            meta[k] = v
    (dst / "recording.json").write_text(json.dumps(meta))


_NON_RIGID = np.diag([1.0, 2.0, 1.0, 1.0])


@pytest.mark.parametrize("edit, message", [
    (lambda d: _edit_step(d, 3, T_world_ee=None), r"step_00003.npz \(step 3\): missing fields \['T_world_ee'\]"),
    (lambda d: _edit_step(d, 4, T_world_ee=_NON_RIGID), r"step 4\): T_world_ee: is not a rigid transform"),
    (lambda d: _edit_step(d, 5, depth=np.zeros((10, 10), np.float32)), r"step 5\): depth must be \(H, W\) float"),
    (lambda d: _edit_step(d, 6, K=np.diag([100.0, 100.0, 1.0]) + np.array([[0, 0, 900], [0, 0, 0], [0, 0, 0]])),
     r"step 6\): K must be a 3x3 intrinsic matrix for 128x128 images"),
    (lambda d: _edit_meta(d, T_ee_tool=None), r"recording.json: missing fields \['T_ee_tool'\]"),
    (lambda d: _edit_meta(d, T_ee_tool=_NON_RIGID.tolist()), "T_ee_tool: is not a rigid transform"),
    (lambda d: _edit_meta(d, format="rosbag"), "not a tfn-recording v1 recording"),
    (lambda d: (d / "tool.stl").write_bytes(b"not a mesh"), "tool.stl: cannot be loaded as a mesh|the mesh has no faces"),
])
def test_a_broken_recording_is_refused_naming_step_and_field(converted, tmp_path, edit, message):
    rec = _broken(converted[0], tmp_path, edit)
    with pytest.raises(real.RecordingError, match=message):
        real.convert(str(rec), str(tmp_path / "out"))
    assert not (tmp_path / "out").exists()


def test_a_missing_recording_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a recording"):
        real.convert(str(tmp_path / "nothing"), str(tmp_path / "out"))


@pytest.mark.parametrize("rgb, expect", [((60, 180, 75), True), ((220, 55, 55), False), ((40, 115, 235), False),
                                         ((160, 163, 168), False)])
def test_hsv_box_picks_green_only(rgb, expect):
    """The default box (hue 0.25-0.45, saturation >= 0.4): green yes; red, blue, grey no."""
    img = np.array(rgb, np.uint8)[None, None]
    opts = real.ConvertOptions()
    assert bool(real.hsv_mask(img, opts.hsv_lo, opts.hsv_hi)[0, 0]) is expect


def test_a_converted_episode_replays_through_the_server_bit_for_bit(converted, tmp_path):
    """A separate server process (`python -m tfn.serve`) answers the converted episode's steps
    with exactly the actions of the same policy in process."""
    _, _, ep, data = converted
    from tfn import checkpoint
    from tfn.client import PolicyClient
    from tfn.config import Config, config_to_dict
    from tfn.policies import PolicyConfig, TaskSpec, build_policy
    spec = TaskSpec(data.manifest["task"], data.manifest["class_names"], data.manifest["action_dims"])
    torch.manual_seed(0)
    policy = build_policy(PolicyConfig(max_points=512, neighbors1=16, neighbors2=16), spec)
    policy.eval()
    path = tmp_path / "policy.pt"
    checkpoint.save(str(path), policy, config_to_dict(Config(task=spec.task, policy=policy.cfg)))
    proc = subprocess.Popen([sys.executable, "-m", "tfn.serve", "--checkpoint", str(path), "--bind",
                             "tcp://127.0.0.1:5601"], stderr=subprocess.DEVNULL, env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        with PolicyClient("tcp://127.0.0.1:5601", timeout_s=60) as client:
            for t in range(0, len(ep["offsets"]) - 1, 5):
                lo, hi = ep["offsets"][t], ep["offsets"][t + 1]
                obs = {"points": ep["points"][lo:hi], "classes": ep["classes"][lo:hi].astype(np.int64),
                       "pivot": ep["pivot"][t]}
                assert np.array_equal(client.act(**{"classes" if k == "classes" else k: v for k, v in obs.items()}),
                                      policy.act(obs)), t
        proc.terminate()
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_the_real_config_trains_translation_only_on_a_converted_recording(converted, tmp_path):
    """configs/real_toolflownet_paper.yaml (shortened): a recording converted with action dims
    0 1 2 trains without any env, keeps the last weights as best.pt, and that policy moves the
    tool by translation only; a missing dataset says how to make one."""
    from tfn import checkpoint
    from tfn import train as tfn_train
    cfg_path = os.path.join(os.path.dirname(__file__), "..", "configs", "real_toolflownet_paper.yaml")
    data = tmp_path / "real"
    real.convert(str(converted[0]), str(data), real.ConvertOptions(tool_points=200, action_dims=(0, 1, 2)))
    overrides = [f"data.path={data}", "data.num_demos=1", "task=PourWater-3D", f"run_dir={tmp_path / 'run'}",
                 "train.epochs=1", "train.progress=false", "policy.max_points=256", "policy.neighbors1=16",
                 "policy.neighbors2=16"]
    assert tfn_train.main(["--config", cfg_path, *overrides]) == 0
    policy, payload = checkpoint.load_policy(str(tmp_path / "run" / "best.pt"))
    assert payload["action_dims"] == [0, 1, 2] and len(policy.act({
        "points": np.random.default_rng(0).uniform(0, 0.3, (300, 3)).astype(np.float32),
        "classes": np.r_[np.zeros(100, np.int64), np.ones(200, np.int64)], "pivot": np.zeros(3, np.float32)})) == 3
    with pytest.raises(FileNotFoundError, match="python -m tfn.real convert"):
        tfn_train.main(["--config", cfg_path, *overrides[1:], f"data.path={tmp_path / 'none'}",
                        f"run_dir={tmp_path / 'run2'}"])
