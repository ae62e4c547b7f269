"""tfn.real: recordings of the simulator's demonstrators (PourWater, ScoopBall) converted like real
ones and checked against the simulator's own dataset of the same episode; the converter's
refusals; a replay through tfn.serve."""
import json
import os
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch

torch.set_num_threads(1)   # small tensors: a second thread only waits

from scipy.spatial import cKDTree

from fluidsim.pointcloud import tool_flow
from fluidsim.shapes import box_sdf
from fluidsim.transforms import make_pose, rotvec_to_matrix
from tasks.dataset import DemoDataset
from tfn import real

# The ball renders orange, (0.98, 0.55, 0.10) shaded by a scalar: hue 0.085, saturation 0.90,
# value 0.34..0.98. The box around it excludes the red ladle (hue 0) and the green water box (0.35).
BALL_HSV = ((0.05, 0.6, 0.2), (0.12, 1.0, 1.0))
# Per task: the recorded episode, the gripper-to-tool calibration, the target's colour box, and
# the task overrides. The simulator's dataset keeps the tool's full surface ("full": the model
# the converter samples, seen whole) and every point (no subsample), to compare with. ScoopBall
# is made small and slow: 5 layers of water (the bowl stays off the box's floor at depth 0.01 m)
# and demonstrator steps of about 3 mm and 0.024 rad, the raw step of the paper's robot.
SCENES = {
    "PourWater-3D": dict(steps=30, port=5601, target_hsv=None,
                         t_ee_tool=make_pose(rotation=(0.0, 0.3, 0.0), position=(0.0, 0.12, 0.02)),
                         overrides={"observation.tool_mode": "full", "observation.max_points": 20000}),
    "ScoopBall-4D": dict(steps=20, port=5602, target_hsv=BALL_HSV,
                         t_ee_tool=make_pose(rotation=(0.0, 0.0, 0.2), position=(0.0, -0.03, 0.0)),
                         overrides={"observation.tool_mode": "full", "observation.max_points": 20000,
                                    "scene.water_layers": 5, "sim.max_particles": 1000, "demonstrator.depth": 0.01,
                                    "demonstrator.speed": 0.0003, "demonstrator.lower_speed": 0.0003,
                                    "demonstrator.turn_rate": 0.003}),
}
TOOL_POINTS = {"PourWater-3D": 300, "ScoopBall-4D": 2000}


@pytest.fixture(scope="module", params=list(SCENES))
def scene(request, tmp_path_factory):
    """A task's demonstrator from seed 0, recorded (with the simulator's own dataset of the same
    episode) and converted; the task's tool shape as the simulator holds it."""
    import tasks
    task, cfg = request.param, SCENES[request.param]
    tmp = tmp_path_factory.mktemp(task)
    truth = real.record_from_sim(task, str(tmp / "rec"), seed=0, steps=cfg["steps"], t_ee_tool=cfg["t_ee_tool"],
                                 target_hsv=cfg["target_hsv"], dataset=str(tmp / "sim"), **cfg["overrides"])
    real.convert(str(tmp / "rec"), str(tmp / "data"), real.ConvertOptions(tool_points=TOOL_POINTS[task]))
    data, sim = DemoDataset(str(tmp / "data")), DemoDataset(str(tmp / "sim"))
    env = tasks.make(task, **cfg["overrides"])
    env.reset(seed=0)
    shape, target = env.unwrapped.world.tools[env.unwrapped.tool], env.unwrapped.world.tools[1]
    target_pose = env.unwrapped.world.tool_pose(1)
    env.close()
    return SimpleNamespace(task=task, cfg=cfg, sim_config=sim.manifest["task_config"], rec=tmp / "rec", truth=truth, data=data, ep=data.episode(0),
                           sim=sim.episode(0), kept=real.compose(truth["pivots"], 0.01), shape=shape,
                           target=target, target_pose=target_pose, mesh_area=float(real.shape_mesh(shape).area))


def _class_points(ep, t, k):
    lo, hi = ep["offsets"][t], ep["offsets"][t + 1]
    return ep["points"][lo:hi][ep["classes"][lo:hi] == k].astype(np.float64)


def _mean_nearest(a, b) -> float:
    """Mean distance (m) from each point of a to its nearest point of b."""
    return float(cKDTree(b).query(a)[0].mean())


def _distance_to_surface(shape, local):
    """Distance (m) of tool-frame points to the simulator's tool surface: its mesh, or its boxes."""
    if hasattr(shape, "mesh"):
        import trimesh
        return trimesh.proximity.closest_point(shape.mesh, local)[1]
    return np.min([np.abs(box_sdf(local, p.center, p.half)) for p in shape.parts()], axis=0)


def test_tool_points_are_the_simulators_up_to_sampling(scene):
    """Per kept step, the converted tool is the simulator's at that step: the same pose (float32
    storage), every converted point on the simulator's tool surface at it (1e-5 m), and a chamfer
    distance to the simulator's own full-surface tool points (the mean nearest distance, both
    ways) within 20 % over what sampling alone gives: 0.5 sqrt(A / N) for N points spread over the
    area A (the mean nearest-neighbour distance of a uniform sample), summed over both samples."""
    ep, sim = scene.ep, scene.sim
    assert len(ep["offsets"]) - 1 == len(scene.kept) - 1 >= 3
    for i, t in enumerate(scene.kept[:-1]):
        np.testing.assert_allclose(ep["tool_pose"][i], sim["tool_pose"][t], atol=1e-6)
        pose = sim["tool_pose"][t].astype(np.float64)
        ours, theirs = _class_points(ep, i, 0), _class_points(sim, t, 0)
        assert len(ours) == TOOL_POINTS[scene.task]
        assert float(_distance_to_surface(scene.shape, (ours - pose[:3, 3]) @ pose[:3, :3]).max()) < 1e-5, t
        chamfer = _mean_nearest(ours, theirs) + _mean_nearest(theirs, ours)
        bound = 1.2 * 0.5 * (np.sqrt(scene.mesh_area / len(ours)) + np.sqrt(scene.mesh_area / len(theirs)))
        assert chamfer < bound, (t, chamfer, bound)


def test_target_points_are_the_simulators(scene):
    """The HSV box finds the target's pixels of the simulator's camera: the converted target
    points are the simulator's own target points (class 1) at that step, to 1 mm both ways (the
    colour step may differ from the ids at a silhouette's pixels), and there are enough of them."""
    for i, t in enumerate(scene.kept[:-1]):
        ours, theirs = _class_points(scene.ep, i, 1), _class_points(scene.sim, t, 1)
        assert len(ours) >= 0.9 * len(theirs) and len(theirs) > 30, (t, len(ours), len(theirs))
        assert _mean_nearest(ours, theirs) < 1e-3 and _mean_nearest(theirs, ours) < 1e-3, t


@pytest.mark.parametrize("scene", ["PourWater-3D"], indirect=True)
def test_pourwater_target_points_are_on_the_target_cup(scene):
    """PourWater: every target point is on the target cup (within 3 mm, a pixel's footprint at that
    range)."""
    pts = scene.ep["points"][scene.ep["classes"] == 1].astype(np.float64)
    pose = scene.target_pose
    local = (pts - pose[:3, 3]) @ pose[:3, :3]
    assert len(pts) > 100 and float(np.abs(scene.target.sdf(local)).max()) < 3e-3


@pytest.mark.parametrize("scene", ["ScoopBall-4D"], indirect=True)
def test_scoopball_target_points_are_on_the_ball(scene):
    """ScoopBall: every target point lies on the ball's sphere at that step (its centre from the
    simulator's state, 0.1 mm: float32 depth), on the part of it that faces the camera."""
    radius = float(scene.sim_config["scene"]["ball_radius"])
    for i, t in enumerate(scene.kept[:-1]):
        centre = scene.sim["state"][t][7:10].astype(np.float64)
        pts = _class_points(scene.ep, i, 1)
        np.testing.assert_allclose(np.linalg.norm(pts - centre, axis=1), radius, atol=1e-4)
        eye = np.load(scene.rec / f"step_{t:05d}.npz")["T_world_camera"][:3, 3]
        normal, sight = pts - centre, eye - pts
        cosine = np.sum(normal * sight, 1) / np.linalg.norm(normal, axis=1) / np.linalg.norm(sight, axis=1)
        assert np.all(cosine > -1e-2), t


def test_composed_actions_are_long_enough_and_sum_to_the_recorded_motion(scene):
    """Each action moves the pivot at least 1 cm, the raw steps being shorter (so composing
    happened); together they take it from the first pose to the last kept one, which is the
    simulator's executed motion over those steps (1e-5 m), and their rotations compose to the
    tool's turn over them."""
    truth, ep, kept = scene.truth, scene.ep, scene.kept
    moves = ep["action"][:, :3].astype(np.float64)
    assert np.all(np.linalg.norm(moves, axis=1) >= 0.01 - 1e-6)
    if scene.task == "ScoopBall-4D":
        assert np.all(np.diff(kept) >= 2), kept
    np.testing.assert_allclose(moves.sum(0), truth["pivots"][kept[-1]] - truth["pivots"][0], atol=1e-5)
    executed = scene.sim["action"][:kept[-1], :3].astype(np.float64).sum(0) * truth["action_repeat"]
    np.testing.assert_allclose(moves.sum(0), executed, atol=1e-5)
    turn = np.eye(3)
    for r in ep["action"][:, 3:].astype(np.float64):
        turn = rotvec_to_matrix(r) @ turn
    poses = truth["tool_poses"]
    np.testing.assert_allclose(turn, poses[kept[-1]][:3, :3] @ poses[0][:3, :3].T, atol=1e-5)


def test_flow_labels_are_the_simulators_motion(scene):
    """tfn.data's flow of a converted step (the composed action about the pivot) equals, at each
    tool point, the motion of the simulator's dataset over the same env steps: its executed
    per-inner-step deltas, each applied `action_repeat` times about the moving pivot (1e-5 m:
    float32 storage)."""
    from tfn.data import FlowDataset
    sim, repeat = scene.sim, scene.truth["action_repeat"]
    samples = FlowDataset(scene.data, max_points=20000, scale=1.0)      # flow labels in metres
    for i, (a, b) in enumerate(zip(scene.kept[:-1], scene.kept[1:])):
        sample = samples[i]
        tool = sample["tool"].numpy()
        pts, flow = sample["pos"].numpy()[tool].astype(np.float64), sample["flow"].numpy()[tool]
        moved = pts.copy()
        for t in range(a, b):
            moved += tool_flow(moved, sim["action"][t].astype(np.float64) * repeat, sim["pivot"][t].astype(np.float64))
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
    (lambda d: _edit_step(d, 2, rgb=np.zeros((128, 128, 3), np.float32)), r"step 2\): rgb must be \(H, W, 3\) uint8"),
    (lambda d: _edit_step(d, 7, T_world_camera=np.full((4, 4), np.nan)), r"step 7\): T_world_camera: must be a finite 4x4"),
    (lambda d: (d / "step_00009.npz").unlink(), r"step_00009.npz: cannot be read"),
    (lambda d: _edit_meta(d, target_hsv={"lo": [0.1, 0.5], "hi": [0.2, 1.0, 1.0]}), r"target_hsv.lo must be 3 numbers"),
])
@pytest.mark.parametrize("scene", ["PourWater-3D"], indirect=True)
def test_a_broken_recording_is_refused_naming_step_and_field(scene, tmp_path, edit, message):
    rec = _broken(scene.rec, tmp_path, edit)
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
    assert bool(real.hsv_mask(img, *real.DEFAULT_HSV)[0, 0]) is expect


def test_a_converted_episode_replays_through_the_server_bit_for_bit(scene, tmp_path):
    """A separate server process (`python -m tfn.serve`) answers every step of the converted
    episode with exactly the action of the same policy in process."""
    ep, data = scene.ep, scene.data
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
                             f"tcp://127.0.0.1:{scene.cfg['port']}"], stderr=subprocess.DEVNULL, env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        with PolicyClient(f"tcp://127.0.0.1:{scene.cfg['port']}", timeout_s=60) as client:
            for t in range(len(ep["offsets"]) - 1):
                lo, hi = ep["offsets"][t], ep["offsets"][t + 1]
                obs = {"points": ep["points"][lo:hi], "classes": ep["classes"][lo:hi].astype(np.int64),
                       "pivot": ep["pivot"][t]}
                assert np.array_equal(client.act(**obs), policy.act(obs)), t
        proc.terminate()
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.parametrize("scene", ["PourWater-3D"], indirect=True)
def test_the_real_config_trains_translation_only_on_a_converted_recording(scene, tmp_path):
    """configs/real_toolflownet_paper.yaml (shortened): a recording converted with action dims
    0 1 2 trains without any env, keeps the last weights as best.pt, and that policy moves the
    tool by translation only; a missing dataset says how to make one."""
    from tfn import checkpoint
    from tfn import train as tfn_train
    cfg_path = os.path.join(os.path.dirname(__file__), "..", "configs", "real_toolflownet_paper.yaml")
    data = tmp_path / "real"
    real.convert(str(scene.rec), str(data), real.ConvertOptions(tool_points=200, action_dims=(0, 1, 2)))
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
