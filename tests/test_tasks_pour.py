"""PourWater (3D, 6D): the task API, clipping rules, demonstrator, datasets.

Most tests use the smallest cups of the distribution (`SMALL`: 224..450 particles) and short
horizons so the file runs in a few minutes on 2 CPU cores; one env per variant is shared.
"""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

import tasks
from tasks.dataset import DemoDataset

SMALL = {"scene.footprint_particles": [4, 5], "scene.column_factors": [3.5]}
SHORT = {**SMALL, "horizon": 3}

_ENVS: dict = {}


def env_for(task: str, **overrides):
    """One env per (task, overrides) for the whole module: a World compiles its kernels once."""
    key = (task, json.dumps(overrides, sort_keys=True))
    if key not in _ENVS:
        _ENVS[key] = tasks.make(task, **overrides)
    return _ENVS[key]


def snapshot(env):
    w = env.unwrapped.world
    return w.tool_pose(0), w.particle_positions().copy(), env.unwrapped.steps


# --- registry and config -------------------------------------------------------------------------
def test_an_unknown_task_lists_the_valid_ones():
    with pytest.raises(KeyError, match="PourWater-3D"):
        tasks.make("PourWater-2D")


@pytest.mark.parametrize("overrides, message", [
    ({"horizn": 5}, "unknown config key 'PourWater-3D.horizn'; valid keys here: .*horizon"),
    ({"scene.gapp": [0.1, 0.2]}, "unknown config key 'PourWater-3D.scene.gapp'.*gap"),
    ({"scene.gap": "oops"}, "'PourWater-3D.scene.gap' must be a list"),
    ({"scene.gap": ["a", "b"]}, "'PourWater-3D.scene.gap' must be a list"),
    ({"scene.gap": {"lo": 0.1}}, "'PourWater-3D.scene.gap' must be a list"),
    ({"horizon": "long"}, "'PourWater-3D.horizon' must be a number"),
    ({"sim.spacng": 0.02}, "unknown config key 'PourWater-3D.sim.spacng'; valid keys here: arch, spacing"),
    ({"sim.substeps": 2.5}, "config key 'PourWater-3D.sim.substeps' must be int"),
    ({"sim": 3}, "'PourWater-3D.sim' is a section of SimConfig fields"),
])
def test_a_bad_task_override_says_which_key(overrides, message):
    with pytest.raises(ValueError, match=message):
        tasks.task_config("PourWater-3D", **overrides)


def test_the_sim_section_takes_any_simconfig_field():
    cfg = tasks.task_config("PourWater-3D", **{"sim.iterations": 6})
    assert cfg["sim"]["iterations"] == 6 and cfg["sim"]["max_particles"] == 5000


def test_task_overrides_merge_over_the_inherited_config():
    cfg = tasks.task_config("PourWater-6D", **{"scene.gap": [0.1, 0.1]})
    assert cfg["action_dims"] == [0, 1, 2, 3, 4, 5] and cfg["scene"]["gap"] == [0.1, 0.1]
    assert cfg["scene"]["start_pose"]["tilt_y"][1] == pytest.approx(np.pi / 4)


def test_gymnasium_ids_are_registered():
    import gymnasium
    env = gymnasium.make("tfn/PourWater-3D-v0", **SHORT)
    assert env.unwrapped.spec_info["action_dims"] == [0, 1, 5]
    assert env.unwrapped.spec_info["class_names"] == ["controlled_cup", "target_cup", "water"]
    assert "tfn/PourWater-6D-v0" in gymnasium.registry


# --- gymnasium conformance ---------------------------------------------------------------------------
@pytest.mark.parametrize("task", ["PourWater-3D", "PourWater-6D"])
def test_check_env(task):
    from gymnasium.utils.env_checker import check_env
    env = env_for(task, **SHORT)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=5)
    assert obs["state"].shape == (22,) and len(obs["points"]) <= 2000
    assert set(np.unique(obs["classes"])) <= {0, 1, 2}
    assert 0 <= info["fraction_in_target"] <= 1 and info["fraction_in_cup"] == 1.0


@pytest.mark.parametrize("task", ["PourWater-3D", "PourWater-6D"])
def test_reset_reproduces_the_scene_and_settles_the_water(task):
    env = env_for(task, **SHORT)
    a, _ = env.reset(seed=11)
    pos_a = env.unwrapped.world.particle_positions().copy()
    b, _ = env.reset(seed=11)
    assert np.array_equal(a["points"], b["points"]) and np.array_equal(a["state"], b["state"])
    assert np.array_equal(pos_a, env.unwrapped.world.particle_positions())
    assert np.all(env.unwrapped.world.particles_inside(0))          # settled inside the cup
    c, _ = env.reset(seed=12)
    assert not np.array_equal(a["state"], c["state"])


def test_6d_start_pose_is_random_and_legal():
    env = env_for("PourWater-6D", **SHORT)
    tilts = []
    for seed in range(3):
        env.reset(seed=seed)
        pose = env.unwrapped.tool_pose()
        assert env.unwrapped.world.pose_is_valid(0, pose)
        tilts.append(np.degrees(np.arccos(np.clip(pose[1, 1], -1, 1))))
        assert pose[1, 3] > 0.0
    assert max(tilts) > 1.0


# --- actions -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [np.zeros(2), np.zeros(6), np.array([0.0, np.nan, 0.0]),
                                 np.array([np.inf, 0.0, 0.0]), [[0.0, 0.0, 0.0]], ["0.001", "0", "0"],
                                 np.array([1e-3 + 1e-3j, 0, 0]), [True, False, True], [None, 0.0, 0.0]])
def test_bad_action_raises_and_leaves_state(bad):
    """Wrong shapes, NaN, inf, numeric strings, complex numbers, bools and None are refused with
    the state unchanged."""
    env = env_for("PourWater-3D", **SHORT)
    env.reset(seed=1)
    before = snapshot(env)
    with pytest.raises((ValueError, TypeError)):
        env.step(bad)
    after = snapshot(env)
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1]) and before[2] == after[2]


def test_out_of_bounds_action_is_clipped_and_executed_delta_reported():
    env = env_for("PourWater-3D", **SHORT)
    env.reset(seed=1)
    _, _, _, _, info = env.step(np.array([0.0, 0.002, 0.001], np.float32))
    assert not info["action_clipped"] and not info["collision_clipped"]
    # Executed = commanded when nothing clips (float32 poses: 1e-6 of a 0.002 m step).
    np.testing.assert_allclose(info["action_executed"], [0, 0.002, 0, 0, 0, 0.001], atol=1e-6)
    _, _, _, _, info = env.step(np.array([0.0, 0.5, -1.0], np.float32))
    assert info["action_clipped"]
    np.testing.assert_allclose(info["action_executed"], [0, 0.01, 0, 0, 0, -0.015], atol=1e-6)


def test_move_into_the_target_is_clipped_and_cups_never_intersect():
    env = env_for("PourWater-3D", **{**SMALL, "horizon": 40, "scene.gap": [0.05, 0.05]})
    env.reset(seed=2)
    world = env.unwrapped.world
    clipped = False
    for _ in range(12):                      # 12 * 8 * 0.01 m = 0.96 m of commanded +x motion
        _, _, _, _, info = env.step(np.array([0.01, 0.0, 0.0], np.float32))
        assert world.pose_is_valid(0, world.tool_pose(0))              # the reference test
        clipped |= info["collision_clipped"]
    assert clipped
    assert info["action_executed"][0] < 0.001                          # stopped against the target
    gap = (world.tool_pose(1)[0, 3] - world.tools[1].outer_half[0]) - (world.tool_pose(0)[0, 3] + world.tools[0].outer_half[0])
    # Bisection resolves 2^-10 of one inner step (1e-5 m); stopping within 1 mm of contact.
    assert 0.0 <= gap < 1e-3


@pytest.mark.parametrize("rule", ["whole", "slide"])
def test_a_blocked_move_stops_whole_or_slides_along_the_target(rule):
    """Pressed against the target's wall, a move of +x (into it) and +y (along it): `whole` stops
    both components, `slide` executes the +y lift in full and still none of the +x."""
    env = env_for("PourWater-3D", **{**SMALL, "horizon": 40, "scene.gap": [0.05, 0.05], "collision": rule})
    env.reset(seed=2)
    world = env.unwrapped.world
    for _ in range(12):                      # into contact, as in the test above
        env.step(np.array([0.01, 0.0, 0.0], np.float32))
    _, _, _, _, info = env.step(np.array([0.01, 0.004, 0.0], np.float32))
    assert info["collision_clipped"] and world.pose_is_valid(0, world.tool_pose(0))
    assert info["action_executed"][0] < 0.001
    lift = info["action_executed"][1]
    if rule == "whole":
        assert lift < 0.001
    else:
        assert lift == pytest.approx(0.004, abs=1e-5)    # float32 poses, 2^-10 bisection


def test_an_unknown_collision_rule_is_refused():
    with pytest.raises(ValueError, match="collision must be one of .*slide.*bounce"):
        tasks.make("PourWater-3D", collision="bounce")


def test_vectorised_contact_test_matches_the_pairwise_reference():
    """World.pose_is_valid (all box parts in one vectorised separating-axis test) gives the same
    answer as testing every wall pair with the one-pair reference `obb_overlap`, on 300 poses."""
    from fluidsim.collision import lowest_point, obb_overlap
    from fluidsim.transforms import make_pose, transform_points

    env = env_for("PourWater-3D", **SHORT)
    env.reset(seed=3)
    world = env.unwrapped.world
    rng = np.random.default_rng(0)
    target_x = world.tool_pose(1)[0, 3]
    cup, target, target_pose = world.tools[0], world.tools[1], world.tool_pose(1)

    def reference(pose):
        if lowest_point(cup, pose) < -1e-9:
            return False
        for pa in cup.parts():
            for pb in target.parts():
                if obb_overlap(transform_points(pose, pa.center[None])[0], pose[:3, :3], pa.half,
                               transform_points(target_pose, pb.center[None])[0], target_pose[:3, :3], pb.half):
                    return False
        return True

    for _ in range(300):
        pose = make_pose(rng.normal(0, 0.7, 3), rng.uniform([-0.1, -0.05, -0.2], [target_x, 0.4, 0.2]))
        assert world.pose_is_valid(0, pose) == reference(pose)


# --- demonstrator ----------------------------------------------------------------------------------------
def _run_demo(env, seed):
    demo = env.unwrapped.demonstrator()
    obs, info = env.reset(seed=seed)
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(demo(obs, info))
        assert reward == info["fraction_in_target"]
        done = terminated or truncated
    return info


@pytest.mark.parametrize("task,seed", [("PourWater-3D", 0), ("PourWater-3D", 1), ("PourWater-6D", 0)])
def test_demonstrator_succeeds_on_fixed_seeds(task, seed):
    info = _run_demo(env_for(task, **SMALL), seed)
    assert info["success"], info
    assert info["fraction_in_target"] + info["fraction_in_cup"] + info["fraction_spilled"] == pytest.approx(1.0)


# --- datasets ----------------------------------------------------------------------------------------------
TRIVIAL = {**SMALL, "horizon": 3, "success_fraction": 0.0}   # every rollout "succeeds": tests the plumbing


def test_dataset_round_trips(tmp_path):
    out = tasks.generate_dataset("PourWater-3D", 2, str(tmp_path / "d"), seed=7, progress=False, **TRIVIAL)
    ds = DemoDataset(out, task="PourWater-3D")
    assert ds.num_episodes == 2 and ds.seeds == [7, 8]
    assert ds.class_names == ["controlled_cup", "target_cup", "water"] and ds.action_dims == [0, 1, 5]
    ep = ds.episode(0)
    assert ep["tool_pose"].shape == (3, 4, 4) and ep["state"].shape == (3, 22) and ep["action"].shape == (3, 6)
    # The recorded step 0 is the reset observation of that seed.
    env = env_for("PourWater-3D", **TRIVIAL)
    obs, _ = env.reset(seed=7)
    step = ds.step(0, 0)
    np.testing.assert_array_equal(step["points"], obs["points"])
    np.testing.assert_array_equal(step["classes"], obs["classes"])
    np.testing.assert_array_equal(step["state"], obs["state"])
    with pytest.raises(ValueError, match="PourWater-6D"):
        DemoDataset(out, task="PourWater-6D")
    with pytest.raises(ValueError):
        tasks.generate_dataset("PourWater-6D", 1, out, seed=0, progress=False, **TRIVIAL)


def test_generation_interrupted_midway_resumes_cleanly(tmp_path, monkeypatch):
    import tasks.generate as gen
    out = str(tmp_path / "d")
    real = gen.record_episode
    calls = {"n": 0}

    def crashing(env, seed, on_frame=None):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt("killed after 2 episodes")
        return real(env, seed, on_frame)

    monkeypatch.setattr(gen, "record_episode", crashing)
    with pytest.raises(KeyboardInterrupt):
        tasks.generate_dataset("PourWater-3D", 4, out, seed=0, progress=False, **TRIVIAL)
    assert DemoDataset(out).num_episodes == 2
    leftovers = [f for f in os.listdir(out) if f.startswith(".")]
    assert not leftovers
    monkeypatch.setattr(gen, "record_episode", real)
    tasks.generate_dataset("PourWater-3D", 4, out, seed=0, progress=False, **TRIVIAL)
    ds = DemoDataset(out)
    assert ds.num_episodes == 4 and ds.seeds == [0, 1, 2, 3]
    assert ds.manifest["counts"] == {"attempted": 4, "kept": 4, "failed": 0}
    for i in range(4):
        ds.episode(i)


def test_generation_killed_by_signal_resumes(tmp_path):
    """A real kill (SIGKILL) of `python -m tasks.pour --generate` after its first episode file
    appears (between episodes or during a write), then a rerun of the same command."""
    import subprocess
    import sys
    import time
    out = str(tmp_path / "d")
    sets = ["--set", "horizon=3", "--set", "success_fraction=0.0", "--set", "scene.footprint_particles=[4,4]"]
    cmd = [sys.executable, "-m", "tasks.pour", "--generate", "3", "--dof", "3", "--out", out, *sets]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and not os.path.exists(os.path.join(out, "episode_00000.npz")):
        time.sleep(0.2)
    proc.kill()
    proc.wait()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ds = DemoDataset(out)
    assert ds.num_episodes == 3 and sorted(ds.seeds) == [0, 1, 2]
    for i in range(3):
        ds.episode(i)


# --- observation options -------------------------------------------------------------------------------
def test_camera_water_images_and_render_options():
    env = tasks.make("PourWater-3D", render_mode="rgb_array",
                     **{**SHORT, "observation.water": "camera", "observation.images": True})
    obs, info = env.reset(seed=4)
    assert obs["rgb"].shape == (128, 128, 3) and obs["depth"].shape == (128, 128) and obs["seg"].shape == (128, 128)
    assert obs in env.observation_space
    # Camera water: every water point is a back-projected fluid pixel, so at most one per pixel.
    assert np.count_nonzero(obs["classes"] == 2) <= np.count_nonzero(obs["seg"] == 2)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (480, 640, 3)
    with pytest.raises(ValueError, match="unknown config key 'PourWater-3D.observation.watr'.*water"):
        tasks.make("PourWater-3D", **{"observation.watr": "camera"})


def test_demo_cli_writes_an_overlaid_video(tmp_path):
    """`--demo --overlay` writes a video whose frames carry the ground-truth flow colour (magenta
    arrows on the tool) that the plain video lacks."""
    import imageio.v2 as imageio
    from tasks.overlay import FLOW_COLORS
    from tasks.pour_cli import main

    def magenta_pixels(path):
        frames = np.stack(imageio.mimread(path, memtest=False))
        color = np.array(FLOW_COLORS["ground_truth"], int)
        return int(np.sum(np.all(np.abs(frames.astype(int) - color) < 40, axis=-1)))

    counts = {}
    for flag in ("", "--overlay"):
        out = tmp_path / (flag or "plain")
        args = ["--demo", "--dof", "3", "--seed", "0", "--episodes", "1", "--out", str(out), "--set",
                "horizon=6"] + ([flag] if flag else [])
        assert main(args) == 0
        videos = list(out.iterdir())
        assert len(videos) == 1
        counts[flag] = magenta_pixels(str(videos[0]))
    assert counts["--overlay"] > counts[""] + 20


@pytest.mark.parametrize("task", ["PourWater-3D", "PourWater-6D"])
def test_particles_stay_in_the_world_box_at_the_action_bounds(task):
    """Actions at their bounds, signs drawn at random and half of the steps pressing down (the cup
    shaken, tilted and pushed to the floor, seed 1's scene): after every env step no particle is
    below the floor or outside the world box. Before friction's result was clamped into the box,
    PourWater-6D put particles 5 mm under the floor at step 46 of this sequence."""
    env = env_for(task, horizon=60)
    env.reset(seed=1)
    world = env.unwrapped.world
    lo, hi = np.asarray(world.cfg.domain_lo), np.asarray(world.cfg.domain_hi)
    bound = np.asarray(env.unwrapped.spec_info["action_high"])
    rng = np.random.default_rng(1)
    for step in range(50):
        signs = rng.choice([-1.0, 1.0], size=bound.shape)
        if rng.random() < 0.5:
            signs[1] = -1.0                                  # dy: down
        env.step(bound * signs)
        pos = world.particle_positions()
        assert pos[:, 1].min() >= 0.0, (step, float(pos[:, 1].min()))
        assert np.all(pos >= lo) and np.all(pos <= hi), step


def test_generation_with_a_bad_override_writes_nothing(tmp_path):
    """A bad value fails when the task config is merged, before a manifest is written."""
    out = tmp_path / "data"
    with pytest.raises(ValueError, match="'PourWater-3D.scene.gap' must be a list"):
        tasks.generate_dataset("PourWater-3D", 1, str(out), 0, **{"scene.gap": "oops"})
    assert not (out / "manifest.json").exists()


def test_the_pivot_demonstrator_tilts_about_the_pivot_and_pours():
    """demonstrator.tilt_about: pivot (SoftGym's expert, here at its 120 degrees and 0.5 degree per
    inner step): while it pours, the pivot moves only up (the nudges of blocked steps), never
    sideways, and the water lands in the target; an unknown centre is refused."""
    env = env_for("PourWater-3D", **SMALL, **{"demonstrator.tilt_about": "pivot", "demonstrator.max_tilt": 2.094,
                                              "demonstrator.fast_tilt_rate": 0.008727})
    demo = env.unwrapped.demonstrator()
    obs, info = env.reset(seed=2)
    pivots, done = [], False
    while not done:
        obs, _, terminated, truncated, info = env.step(demo(obs, info))
        if demo.phase in ("pour", "hold"):
            pivots.append(env.unwrapped.tool_pose()[:3, 3].copy())
        done = terminated or truncated
    pivots = np.array(pivots)
    assert len(pivots) > 10
    assert np.abs(pivots[:, [0, 2]] - pivots[0, [0, 2]]).max() < 1e-4      # metres: no sideways move
    assert np.all(np.diff(pivots[:, 1]) > -1e-4)                            # only raised
    assert info["success"], info
    with pytest.raises(ValueError, match="tilt_about must be one of"):
        tasks.make("PourWater-3D", **SMALL, **{"demonstrator.tilt_about": "rim"}).unwrapped.demonstrator()
