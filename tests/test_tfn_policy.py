"""Policies in the env's action convention, flow labels, losses, and the overfit test."""
import numpy as np
import pytest
import torch

torch.set_num_threads(1)   # small tensors; and on a busy 2-vCPU machine a spinning 2nd thread slows every op
from scipy.spatial.transform import Rotation

from tasks.dataset import DatasetWriter, DemoDataset
from tfn.data import FlowDataset, collate
from tfn.losses import consistency_loss, point_matching_loss
from tfn.policies import PolicyConfig, TaskSpec, build_policy

SPEC3 = TaskSpec("PourWater-3D", ["tool", "target", "water"], [0, 1, 5])
SMALL = dict(max_points=256, neighbors1=16, neighbors2=16)


def _tool_cloud(rng, n=60):
    """An L-shaped box tool (metres) plus some other-class points."""
    a = np.stack([rng.uniform(0, 0.1, n // 2), rng.uniform(0, 0.02, n // 2), rng.uniform(0, 0.02, n // 2)], 1)
    b = np.stack([rng.uniform(0, 0.02, n // 2), rng.uniform(0, 0.1, n // 2), rng.uniform(0, 0.02, n // 2)], 1)
    return np.concatenate([a, b])


def _obs(rng, pivot):
    tool = _tool_cloud(rng) + [0.3, 0.2, 0.1]
    other = rng.uniform(0, 0.4, (40, 3))
    return {"points": np.concatenate([tool, other]).astype(np.float32),
            "classes": np.array([0] * len(tool) + [1] * 20 + [2] * 20), "pivot": np.asarray(pivot, np.float32)}


def _true_flow(points, action, pivot):
    rot = Rotation.from_rotvec(action[3:]).as_matrix()
    return (points - pivot) @ rot.T + pivot + action[:3] - points


def test_toolflownet_act_recovers_action_about_pivot():
    """With the network replaced by the exact flow of a known action, act() returns that action about
    the task's pivot, in action_dims order; 1e-5 relative to the 1e-3-sized action (float32 flow)."""
    rng = np.random.default_rng(0)
    pivot = np.array([0.32, 0.21, 0.11])
    obs = _obs(rng, pivot)
    action = np.array([2e-3, -1e-3, 0, 0, 0, 8e-3])
    policy = build_policy(PolicyConfig(**SMALL), SPEC3)

    def exact_flow(batch):
        p = batch["pos"][0].double().numpy()
        f = _true_flow(p, action, pivot) * policy.cfg.target_scale
        return torch.from_numpy(f).float()[None] * batch["tool"][..., None]

    policy.run_net = exact_flow
    got = policy.act(obs)
    assert got.shape == (3,) and got.dtype == np.float32
    np.testing.assert_allclose(got, action[[0, 1, 5]], atol=2e-6)
    # a full 6-DoF action survives too (all dims kept)
    action = np.array([1e-3, 2e-3, -1e-3, 4e-3, -3e-3, 6e-3])
    policy6 = build_policy(PolicyConfig(**SMALL), TaskSpec("PourWater-6D", SPEC3.class_names, list(range(6))))
    policy6.run_net = lambda b: torch.from_numpy(
        _true_flow(b["pos"][0].double().numpy(), action, pivot) * 250).float()[None]
    np.testing.assert_allclose(policy6.act(obs), action, atol=2e-6)


@pytest.mark.parametrize("method", ["directvector", "densetransformation"])
def test_vector_methods_act_gives_a_finite_action(method):
    rng = np.random.default_rng(1)
    policy = build_policy(PolicyConfig(method=method, **SMALL), SPEC3)
    a = policy.act(_obs(rng, [0, 0, 0]))
    assert a.shape == (3,) and np.isfinite(a).all()


def test_dense_transformation_reads_its_action_at_the_pivot():
    """The action is the network's output on a tool point inserted at the pivot. With the network
    replaced by one whose output on each point is that point's position (x, y, z, x, y, z), moving
    the pivot by d (the cloud unchanged) moves the action by d / target_scale in the task's dims
    (dx, dy, rz: x, y and z). A stub, not the initial network: an untrained network barely depends
    on where a point is (~1e-7 of its output), below bf16's resolution where precision auto picks it."""
    rng = np.random.default_rng(2)
    policy = build_policy(PolicyConfig(method="densetransformation", dropout=0.0, **SMALL), SPEC3)
    seen = {}

    class PositionNet(torch.nn.Module):
        def forward(self, pos, x, counts):
            seen["first_is_tool"] = bool((x[:, 0, 0] == 1).all())   # the inserted point is a tool point
            return torch.cat([pos, pos], -1).float()

    policy.net = PositionNet()
    obs = _obs(rng, [0.3, 0.2, 0.1])
    a = policy.act(obs)
    d = np.array([0.05, -0.03, 0.02], np.float32)
    b = policy.act({**obs, "pivot": obs["pivot"] + d})
    np.testing.assert_allclose((b - a) * policy.cfg.target_scale, d, atol=1e-5)
    assert seen["first_is_tool"]


@pytest.mark.parametrize("bad, match", [("classes", "classes must lie"), ("no_pivot", "lacks 'pivot'")])
def test_bad_observation_raises(bad, match):
    rng = np.random.default_rng(1)
    policy = build_policy(PolicyConfig(method="directvector", **SMALL), SPEC3)
    if bad == "classes":
        obs = {**_obs(rng, [0, 0, 0]), "classes": np.full(100, 3)}
    else:
        obs = {"points": np.zeros((3, 3)), "classes": np.zeros(3)}
    with pytest.raises(ValueError, match=match):
        policy.act(obs)


def test_unknown_method_raises():
    with pytest.raises(ValueError, match="unknown method"):
        build_policy(PolicyConfig(method="nope"), SPEC3)


@pytest.mark.parametrize("method", ["toolflownet", "directvector", "densetransformation"])
def test_unknown_loss_raises(method):
    with pytest.raises(ValueError, match=rf"{method} loss must be one of \['.*'\], got 'l1'"):
        build_policy(PolicyConfig(method=method, loss="l1", **SMALL), SPEC3)


IMAGE_SIDE = 40   # synthetic camera images (pixels); the image methods' tests resize them to 32


def _images(obs, side=IMAGE_SIDE):
    """Camera-like images of a cloud: an orthographic view along -z over [0, 0.45] m in x and y;
    per pixel the class of the nearest point (seg_class, -1 where none), its depth (metres, 0 where
    none) and a colour per class."""
    px = np.clip((obs["points"][:, :2] / 0.45 * side).astype(int), 0, side - 1)
    seg = np.full((side, side), -1, np.int8)
    depth = np.zeros((side, side), np.float32)
    for (u, v), z, c in sorted(zip(map(tuple, px), 1.0 - obs["points"][:, 2], obs["classes"]), key=lambda e: -e[1]):
        seg[v, u], depth[v, u] = c, z
    colours = np.array([[230, 40, 40], [40, 200, 40], [40, 40, 230], [20, 20, 20]], np.uint8)
    return {"rgb": colours[seg], "depth": depth, "seg_class": seg}


def _write_demo_dataset(path, clouds, actions, pivots, images=False):
    """One single-step episode per cloud; with `images`, the cloud's own images or _images of it."""
    w = DatasetWriter(path, "PourWater-3D", SPEC3.class_names, [0, 1, 5],
                      images=(IMAGE_SIDE, IMAGE_SIDE) if images else None)
    for i, (obs, a, piv) in enumerate(zip(clouds, actions, pivots)):
        w.add_episode(i, [{"points": obs["points"], "classes": obs["classes"], "tool_pose": np.eye(4),
                           "pivot": piv, "action": a, "state": np.zeros(2),
                           **({k: obs.get(k, v) for k, v in _images(obs).items()} if images else {})}])
    return DemoDataset(path)


def test_flow_labels_follow_the_convention(tmp_path):
    """Label = (exp(r)(q - pivot) + pivot + t - q) * 250 on tool points, 0 elsewhere; float32 (1e-4 scaled)."""
    rng = np.random.default_rng(2)
    pivot = np.array([0.3, 0.25, 0.12])
    obs = _obs(rng, pivot)
    action = np.array([1e-3, -2e-3, 0, 0, 0, 1e-2])
    ds = FlowDataset(_write_demo_dataset(tmp_path, [obs], [action], [pivot]), 1000, 250.0)
    s = ds[0]
    tool = obs["classes"] == 0
    want = np.where(tool[:, None], _true_flow(obs["points"].astype(np.float64), action, pivot) * 250, 0)
    np.testing.assert_allclose(s["flow"].numpy(), want, atol=1e-4)
    rot, t0 = s["rot_gt"].double(), s["t_gt"].double()
    p = torch.from_numpy(obs["points"]).double()
    torch.testing.assert_close((p @ rot.T + t0 - p)[tool].float() * 250, s["flow"][tool], atol=1e-4, rtol=0)
    # subsampling is fixed per step (cached plans stay valid)
    small = FlowDataset(ds.demos, 50, 250.0)
    assert torch.equal(small[0]["pos"], small[0]["pos"]) and len(small[0]["pos"]) == 50


def test_labels_come_from_the_commanded_action_when_asked(tmp_path):
    """train.action_labels: "executed" labels a clipped step with what the tool did, "commanded"
    with what the demonstrator asked for (the official code's labels); anything else is refused."""
    rng = np.random.default_rng(5)
    pivot = np.array([0.3, 0.25, 0.12])
    obs = _obs(rng, pivot)
    executed, commanded = np.array([1e-3, 0, 0, 0, 0, 0]), np.array([4e-3, -1e-3, 0, 0, 0, 2e-2])
    w = DatasetWriter(tmp_path, "PourWater-3D", SPEC3.class_names, [0, 1, 5])
    w.add_episode(0, [{"points": obs["points"], "classes": obs["classes"], "tool_pose": np.eye(4), "pivot": pivot,
                       "action": executed, "action_commanded": commanded, "state": np.zeros(2)}])
    demos = DemoDataset(tmp_path)
    tool = obs["classes"] == 0
    p = obs["points"].astype(np.float64)
    for labels, action in (("executed", executed), ("commanded", commanded)):
        s = FlowDataset(demos, 1000, 250.0, action_labels=labels)[0]
        np.testing.assert_allclose(s["action"].numpy(), action, atol=1e-7)
        want = np.where(tool[:, None], _true_flow(p, action, pivot) * 250, 0)
        np.testing.assert_allclose(s["flow"].numpy(), want, atol=1e-4)
    with pytest.raises(ValueError, match="action_labels must be one of"):
        FlowDataset(demos, 1000, 250.0, action_labels="planned")
    from tfn.config import config_from_dict
    with pytest.raises(ValueError, match="'train.action_labels' must be one of"):
        config_from_dict({"train": {"action_labels": "planned"}})


def test_first_found_neighbours_reach_training_and_acting(tmp_path):
    """policy.neighbor_selection: "first" is the plan a training sample caches and the one the
    policy builds when it acts (both from PolicyConfig.hierarchy); other values are refused."""
    from tfn.config import config_from_dict
    from tfn.networks import build_plan

    rng = np.random.default_rng(6)
    pivot = np.array([0.3, 0.25, 0.12])
    obs = _obs(rng, pivot)
    demos = _write_demo_dataset(tmp_path, [obs], [np.zeros(6)], [pivot])
    cfg = PolicyConfig(method="toolflownet", neighbor_selection="first", **SMALL)
    sample = FlowDataset(demos, cfg.max_points, 250.0, cfg.hierarchy)[0]
    nearest = build_plan(sample["pos"][None], torch.tensor([len(sample["pos"])]), PolicyConfig(**SMALL).hierarchy)
    first = build_plan(sample["pos"][None], torch.tensor([len(sample["pos"])]), cfg.hierarchy)
    assert torch.equal(sample["plan"]["nbr1"].long(), first["nbr1"])
    assert not torch.equal(first["nbr1"], nearest["nbr1"])        # a 60-point tool: balls hold more than 16
    policy = build_policy(cfg, SPEC3)
    assert np.all(np.isfinite(policy.act(obs)))
    with pytest.raises(ValueError, match="'policy.neighbor_selection' must be one of"):
        config_from_dict({"policy": {"neighbor_selection": "random"}})


def test_resampled_clouds_change_by_epoch_and_repeat_by_seed(tmp_path):
    """resample: each epoch draws another subsample of a cloud (the same one again for the same
    epoch), its labels follow it, and over the epochs every point is seen; without resample the
    draw is the fixed per-step one at every epoch."""
    rng = np.random.default_rng(4)
    pivot = np.array([0.3, 0.25, 0.12])
    obs = _obs(rng, pivot)
    action = np.array([1e-3, -2e-3, 0, 0, 0, 1e-2])
    demos = _write_demo_dataset(tmp_path, [obs], [action], [pivot])
    fixed, fresh = FlowDataset(demos, 50, 250.0), FlowDataset(demos, 50, 250.0, resample=True)
    first = fixed[0]["pos"]
    fixed.set_epoch(3)
    assert torch.equal(fixed[0]["pos"], first)
    draws = []
    for epoch in range(40):
        fresh.set_epoch(epoch)
        s = fresh[0]
        assert torch.equal(s["pos"], fresh[0]["pos"]) and len(s["pos"]) == 50
        p = s["pos"].double().numpy()
        tool = s["tool"].numpy()
        want = np.where(tool[:, None], _true_flow(p, action, pivot) * 250, 0)
        np.testing.assert_allclose(s["flow"].numpy(), want, atol=1e-4)
        draws.append(s["pos"])
    assert not torch.equal(draws[0], draws[1])
    seen = np.unique(torch.cat(draws).numpy(), axis=0)
    assert len(seen) == len(np.unique(obs["points"], axis=0))     # (1 - 50/M)^40 < 1e-4 per point
    # a dataset that caches plans gives each epoch's draw its own plan, the one built for it
    hierarchy = PolicyConfig(method="toolflownet", max_points=50, neighbors1=8, neighbors2=8).hierarchy
    planned = FlowDataset(demos, 50, 250.0, hierarchy, resample=True)
    for epoch in (0, 1):
        planned.set_epoch(epoch)
        s = planned[0]
        again = FlowDataset(demos, 50, 250.0, hierarchy, resample=True)
        again.set_epoch(epoch)
        assert torch.equal(s["pos"], draws[epoch])
        assert all(torch.equal(s["plan"][key], v) for key, v in again[0]["plan"].items())
    assert any(not torch.equal(planned[0]["plan"][key], v) for key, v in FlowDataset(
        demos, 50, 250.0, hierarchy, resample=True)[0]["plan"].items())
    # a cloud of at most max_points is never subsampled, resample or not
    whole = FlowDataset(demos, 1000, 250.0, resample=True)
    whole.set_epoch(5)
    np.testing.assert_array_equal(whole[0]["pos"].numpy(), obs["points"])


def test_losses_zero_at_truth_and_tool_only():
    """PM and consistency vanish for the true motion and ignore non-tool points."""
    rng = np.random.default_rng(3)
    p = torch.from_numpy(rng.standard_normal((2, 30, 3))).float()
    rot = torch.from_numpy(Rotation.random(2, random_state=3).as_matrix()).float()
    t = torch.randn(2, 3)
    tool = torch.zeros(2, 30, dtype=torch.bool)
    tool[:, :10] = True
    flow = (p @ rot.transpose(1, 2) + t[:, None] - p) * 250
    flow[:, 10:] = 1e3
    assert float(point_matching_loss(p, rot, t, rot, t, tool, 250)) < 1e-4
    assert float(consistency_loss(p, rot, t, flow, tool, 250)) < 1e-3
    pm = point_matching_loss(p, rot, t + torch.tensor([0.01, 0, 0]), rot, t, tool, 250)
    assert abs(float(pm) - 2.5) < 1e-4                       # 1 cm off in 250-scaled units


def test_overfit_recovers_each_transform(tmp_path):
    """Four clouds with known rigid flows (rotations of 2-4 degrees about tilted axes, 6-DoF): ToolFlowNet
    fits them until the SVD action of every cloud is within 0.3 degrees / 0.3 mm of its transform
    (about a tenth of the motion itself: clearly learnt, not chance)."""
    torch.manual_seed(0)
    rng = np.random.default_rng(4)
    spec = TaskSpec("PourWater-6D", SPEC3.class_names, list(range(6)))
    clouds, actions, pivots = [], [], []
    for i in range(4):
        pivot = rng.uniform(0.2, 0.3, 3)
        clouds.append(_obs(rng, pivot))
        axis = rng.standard_normal(3)
        axis /= np.linalg.norm(axis)
        actions.append(np.concatenate([rng.uniform(-3e-3, 3e-3, 3), axis * np.deg2rad(2 + i * 0.7)]))
        pivots.append(pivot)
    demos = _write_demo_dataset(tmp_path, clouds, actions, pivots)
    cfg = PolicyConfig(max_points=256, neighbors1=16, neighbors2=16, dropout=0.0)
    policy = build_policy(cfg, spec)
    ds = FlowDataset(demos, cfg.max_points, cfg.target_scale, cfg.hierarchy)
    batch = collate([ds[i] for i in range(len(ds))])
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    for step in range(800):
        policy.train()
        loss, _ = policy.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 25 == 24:
            policy.eval()
            with torch.no_grad():
                pred = policy.predict_action(batch).double()
            gt = batch["action"].double()
            ang = (Rotation.from_rotvec(pred[:, 3:].numpy()).inv() * Rotation.from_rotvec(gt[:, 3:].numpy())).magnitude()
            terr = (pred[:, :3] - gt[:, :3]).norm(dim=1)
            if np.rad2deg(ang).max() < 0.3 and float(terr.max()) < 3e-4:
                break
    print("overfit steps", step + 1)
    assert np.rad2deg(ang).max() < 0.3, np.rad2deg(ang)
    assert float(terr.max()) < 3e-4, terr


def test_predict_flow_hook_matches_act():
    """predict_flow(obs) returns the cloud the network saw, its flow (ToolFlowNet) or None
    (Direct Vector), a rigid transform, and the same action as act(obs)."""
    import numpy as np
    from tfn.policies import METHODS, PolicyConfig, TaskSpec

    rng = np.random.default_rng(0)
    obs = {"points": rng.normal(size=(300, 3)).astype(np.float32) * 0.05,
           "classes": (rng.uniform(size=300) < 0.5).astype(np.int64), "pivot": np.zeros(3, np.float32)}
    spec = TaskSpec("PourWater-3D", ["cup", "target", "water"], [0, 1, 5])
    for method in ("toolflownet", "directvector"):
        policy = METHODS[method](PolicyConfig(method=method, max_points=256, neighbors1=8, neighbors2=8), spec)
        out = policy.predict_flow(obs)
        assert out["points"].shape == (256, 3) and out["classes"].shape == (256,)
        assert (out["flow"] is None) == (method == "directvector")
        if out["flow"] is not None:
            assert out["flow"].shape == (256, 3)
        assert np.allclose(out["rotation"] @ out["rotation"].T, np.eye(3), atol=1e-5)
        assert np.allclose(out["action"], policy.act(obs), atol=1e-6)


def _config_policy(name: str) -> PolicyConfig:
    """The `policy:` section of a shipped config (its inherit chain resolved), at test size;
    `name` may add overrides after a space ("pour3d_directvector-d_cpu policy.loss=pm")."""
    import os

    from tfn.config import load_config
    name, *overrides = name.split()
    path = os.path.join(os.path.dirname(__file__), "..", "configs", f"{name}.yaml")
    cfg = load_config(path, ["policy.max_points=256", "policy.neighbors1=16", "policy.neighbors2=16",
                             "policy.dropout=0.0", "policy.image_size=32", *overrides])
    return cfg.policy


IMAGE_CONFIGS = [f"pour3d_directvector-{v}_cpu" for v in ("d", "ds", "rgb", "rgbs", "rgbd", "rgbds")]


@pytest.mark.parametrize("name", ["pour3d_toolflownet_cpu", "pour3d_toolflownet-noskip_cpu",
                                  "pour3d_toolflownet-mseaftersvd_cpu", "pour3d_toolflownet-pmbeforesvd_cpu",
                                  "pour3d_toolflownet-noconsistency_cpu", "pour3d_directvector_cpu",
                                  "pour3d_directvector-pm_cpu", "pour3d_densetransformation_cpu",
                                  "pour3d_densetransformation-pm_cpu", *IMAGE_CONFIGS,
                                  "pour3d_directvector-rgbds_cpu policy.loss=pm"])
def test_each_method_and_ablation_learns(tmp_path, name):
    """Each Table 1 row we ship trains: 60 Adam steps on four clouds with known rigid motions
    (for the image rows: the clouds' synthetic camera images, resized from 40 to 32 pixels) take
    its loss below half its starting value (the starting loss of a random network is of the
    order of the motion itself; a method that cannot learn stays there). Then, in eval mode, it
    acts on one observation as a rollout asks it to: a finite action of the task's dims."""
    torch.manual_seed(0)
    rng = np.random.default_rng(5)
    clouds, actions, pivots = [], [], []
    for _ in range(4):
        pivot = rng.uniform(0.2, 0.3, 3)
        clouds.append(_obs(rng, pivot))
        actions.append(np.array([rng.uniform(-4e-3, 4e-3), rng.uniform(-4e-3, 4e-3), 0, 0, 0, rng.uniform(-0.03, 0.03)]))
        pivots.append(pivot)
    demos = _write_demo_dataset(tmp_path, clouds, actions, pivots, images=name.split()[0] in IMAGE_CONFIGS)
    cfg = _config_policy(name)
    policy = build_policy(cfg, SPEC3)
    batch = collate([s for s in FlowDataset(demos, cfg.max_points, cfg.target_scale, cfg.hierarchy,
                                            segmentation=policy.segmentation)])
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    policy.train()
    losses = []
    for _ in range(60):
        loss, _ = policy.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-5:]) < 0.5 * losses[0], (losses[0], losses[-5:])
    policy.eval()
    obs = {**clouds[0], **_images(clouds[0])} if name.split()[0] in IMAGE_CONFIGS else clouds[0]
    action = policy.act(obs)
    assert action.shape == (len(SPEC3.action_dims),) and np.all(np.isfinite(action))


def _image_obs(rng, pivot=(0.25, 0.2, 0.1)):
    obs = _obs(rng, pivot)
    return {**obs, **_images(obs)}


@pytest.mark.parametrize("image_input, masks", [("depth", False), ("rgbd", True)])
def test_image_methods_act_as_they_train(tmp_path, image_input, masks):
    """act(obs) on an observation with images is the action the network predicts for the same
    step read back from a dataset (depth rounded to millimetres on both paths), in action_dims
    order; the cloud does not enter it."""
    rng = np.random.default_rng(11)
    obs = _image_obs(rng)
    obs["depth"] = obs["depth"] + np.float32(3e-4)          # sub-millimetre: both paths round it the same
    demos = _write_demo_dataset(tmp_path, [obs], [np.zeros(6)], [obs["pivot"]], images=True)
    torch.manual_seed(0)
    policy = build_policy(PolicyConfig(method="directvector", input=image_input, image_masks=masks, loss="mse",
                                       image_size=32, max_points=64), SPEC3)
    policy.eval()
    with torch.no_grad():
        trained_on = policy.predict_action(collate([FlowDataset(demos, 64, 250.0)[0]]))[0, [0, 1, 5]].numpy()
    got = policy.act(obs)
    assert got.shape == (3,) and got.dtype == np.float32 and np.abs(got).max() > 0
    np.testing.assert_allclose(got, trained_on, rtol=1e-5, atol=1e-9)
    other = {**obs, "points": obs["points"][::-1].copy(), "classes": obs["classes"][::-1].copy()}
    np.testing.assert_allclose(policy.act(other), got, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("change, match", [
    (lambda o: {k: v for k, v in o.items() if k != "seg_class"}, r"lacks image fields \['seg_class'\]"),
    (lambda o: {**o, "rgb": o["rgb"].astype(np.float32) / 255}, "'rgb' must be .* uint8"),
    (lambda o: {**o, "rgb": o["rgb"][:, :20]}, "'depth' has shape"),
    (lambda o: {**o, "depth": np.where(np.arange(o["depth"].size).reshape(o["depth"].shape) == 7, np.nan,
                                       o["depth"]).astype(np.float32)}, "'depth' has non-finite"),
    (lambda o: {**o, "depth": o["depth"] - 1}, r"'depth' has values outside"),
    (lambda o: {**o, "seg_class": np.full_like(o["seg_class"], 3)},
     r"'seg_class' must hold integer classes in \[-1, 3\)"),
])
def test_image_methods_refuse_bad_images(change, match):
    policy = build_policy(PolicyConfig(method="directvector", input="rgbd", image_masks=True, loss="mse",
                                       image_size=32, max_points=64), SPEC3)
    with pytest.raises(ValueError, match=match):
        policy.act(change(_image_obs(np.random.default_rng(12))))


def test_image_inputs_and_sizes_are_checked():
    """An unknown input, masks without an image, an image for a cloud-only method, an image too
    small for the CNN and a loss Direct Vector lacks: each a ValueError that names it."""
    def build(**kw):
        return build_policy(PolicyConfig(**{"method": "directvector", "loss": "mse", **kw}), SPEC3)

    with pytest.raises(ValueError, match=r"unknown policy.input 'ir'; valid: \['cloud', 'depth', 'rgb', 'rgbd'\]"):
        build(input="ir")
    with pytest.raises(ValueError, match="image_masks .* needs policy.input depth, rgb or rgbd, not 'cloud'"):
        build(image_masks=True)
    with pytest.raises(ValueError, match=r"method 'toolflownet' takes point clouds only .* \['directvector'\]"):
        build(method="toolflownet", loss="pm", input="rgb")
    with pytest.raises(ValueError, match=r"too small .*\(at least 15x15\)"):
        build(input="depth", image_size=14)
    with pytest.raises(ValueError, match="directvector loss must be one of"):
        build(input="depth", loss="pm_before_svd")
    policy = build(input="rgb")
    assert type(policy).__name__ == "ImageDirectVectorPolicy" and policy.method_name == "directvector"


def test_image_method_configs_ask_for_images():
    """An image method without the images task option would train on a dataset without images and
    roll out in an env without them: the config is refused, naming the option."""
    import os

    from tfn.config import load_config
    configs = os.path.join(os.path.dirname(__file__), "..", "configs")
    with pytest.raises(ValueError, match=r"policy.input 'rgb' learns from camera images: set data.task_overrides"):
        load_config(os.path.join(configs, "pour3d_directvector_cpu.yaml"), ["policy.input=rgb"])
    with pytest.raises(ValueError, match=r"unknown policy.input 'rgbx'"):
        load_config(os.path.join(configs, "pour3d_directvector-rgb_cpu.yaml"), ["policy.input=rgbx"])
    rgb = os.path.join(configs, "pour3d_directvector-rgb_cpu.yaml")
    assert load_config(rgb).data.task_overrides == {"observation": {"images": True}}
    with pytest.raises(ValueError, match="learns from camera images"):
        load_config(rgb, ["data.task_overrides.observation.images=false"])


def test_image_method_parameter_count_is_the_papers():
    """At the paper's 100x100 input the CNN has the 3.0M parameters of its appendix (Table 9)."""
    policy = build_policy(PolicyConfig(method="directvector", input="rgb", loss="mse", image_size=100), SPEC3)
    assert abs(sum(p.numel() for p in policy.parameters()) - 3.0e6) < 0.1e6


def test_image_row_configs_choose_their_channels():
    """The six image rows are Direct Vector configs that differ only in their channels (and run dir)."""
    import os

    from tfn.config import config_to_dict, load_config
    from tfn.policies.image_direct_vector import image_channels
    configs = os.path.join(os.path.dirname(__file__), "..", "configs")
    want = {"d": ("depth",), "ds": ("depth", "masks"), "rgb": ("rgb",), "rgbs": ("rgb", "masks"),
            "rgbd": ("rgb", "depth"), "rgbds": ("rgb", "depth", "masks")}
    base = None
    for variant, channels in want.items():
        cfg = load_config(os.path.join(configs, f"pour3d_directvector-{variant}_cpu.yaml"))
        assert cfg.policy.method == "directvector" and image_channels(cfg.policy) == channels
        rest = config_to_dict(cfg)
        for key in ("input", "image_masks"):
            rest["policy"].pop(key)
        rest.pop("run_dir")
        assert base is None or rest == base, variant
        base = rest
