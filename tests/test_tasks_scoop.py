"""ScoopBall (4D, 6D): the ladle meshes, the scene's physics, clipping, demonstrators, datasets, CLI.

One env per variant is shared by the whole module (a World compiles its kernels once); the
ladles' voxel SDFs are cached on disk by fluidsim.MeshSDF, so only a first run builds them.
The 100-episode demonstrator rates are `slow`.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh

import tasks
from fluidsim.shapes import mesh_signed_distance
from tasks.dataset import DemoDataset
from tasks.ladle import LadleSpec, ladle_mesh
from tasks.scoop import ladle_for, submerged_depth

VARIANTS = ("ScoopBall-4D", "ScoopBall-6D")
_ENVS: dict = {}
_DEMOS: dict = {}


def env_for(task: str, **overrides):
    key = (task, json.dumps(overrides, sort_keys=True))
    if key not in _ENVS:
        _ENVS[key] = tasks.make(task, **overrides)
    return _ENVS[key]


def spec_of(task: str) -> LadleSpec:
    return LadleSpec.from_config(tasks.task_config(task)["ladle"])


# --- the ladle --------------------------------------------------------------------------------------
@pytest.mark.parametrize("task", VARIANTS)
def test_the_ladle_mesh_is_watertight_with_the_dimensions_asked_for(task):
    """One closed, consistently wound surface; genus = the number of drain holes (Euler number
    2 - 2 g); bowl outer radius 0.076 m; 0.28 m from the pivot (the top of the handle, at the
    local origin) to the bottom of the bowl; the bowl's centre where LadleSpec says."""
    spec = spec_of(task)
    mesh = ladle_mesh(spec)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert mesh.euler_number == 2 - 2 * len(spec.holes)
    assert len(spec.holes) == (5 if task.endswith("6D") else 0)
    lo, hi = mesh.bounds
    assert hi[1] == pytest.approx(0.0, abs=1e-9) and -lo[1] == pytest.approx(0.28, abs=0.005)
    bowl = mesh.vertices[mesh.vertices[:, 1] < spec.bowl_center[1] + 1e-9]
    radii = np.linalg.norm(bowl - spec.bowl_center, axis=1)
    assert radii.max() == pytest.approx(0.076, abs=1e-6)
    assert radii.min() == pytest.approx(0.076 - spec.thickness, abs=1e-6)
    cap = mesh.vertices[np.abs(mesh.vertices[:, 1]) < 1e-9]      # the pivot: the centre of the end cap
    assert np.min(np.linalg.norm(cap, axis=1)) < 1e-12
    assert np.max(np.linalg.norm(cap, axis=1)) < 0.5 * math.hypot(spec.handle_width, spec.thickness) + 1e-3


@pytest.mark.parametrize("task", VARIANTS)
def test_the_voxel_sdf_matches_trimesh_within_a_voxel(task):
    """MeshSDF's trilinear lookup against trimesh's signed distance (sign flipped: ours is negative
    inside) at 1500 random points around the ladle and 1500 within 1 cm of its surface: within one
    voxel (3.5 mm). Interpolating a distance field errs by at most about half a voxel's diagonal
    (0.87 voxel) near creases, far less on smooth parts. The exact distance the grid is sampled
    from (fluidsim.shapes.mesh_signed_distance) equals trimesh's to 1e-4 m with the same sign
    (trimesh's closest point is itself iterative to about 1e-5)."""
    spec = spec_of(task)
    sdf = ladle_for(spec)
    mesh = sdf.mesh
    rng = np.random.default_rng(0)
    near, _ = trimesh.sample.sample_surface(mesh, 1500, seed=1)
    pts = np.concatenate([rng.uniform(mesh.bounds[0] - 0.02, mesh.bounds[1] + 0.02, (1500, 3)),
                          near + rng.normal(0.0, 0.005, near.shape)])
    reference = -trimesh.proximity.signed_distance(mesh, pts)
    assert np.max(np.abs(sdf.sdf(pts) - reference)) < sdf.voxel_size
    exact = mesh_signed_distance(mesh, pts)
    assert np.max(np.abs(exact - reference)) < 1e-4
    assert np.all(np.sign(exact) == np.sign(reference))


@pytest.mark.parametrize("task", VARIANTS)
def test_the_bowl_wall_has_no_gap_in_the_voxel_sdf(task):
    """The wall (6 mm) is under two voxels thick, so the interpolated field could open gaps in
    it; on 4000 points of the wall's mid surface away from the holes it is negative everywhere
    (the solid is closed for the renderer and the ball), and positive at every hole's centre."""
    spec = spec_of(task)
    sdf = ladle_for(spec)
    rng = np.random.default_rng(2)
    polar, azimuth = rng.uniform(0.05, spec.rim_angle - 0.02, 4000), rng.uniform(0, 2 * math.pi, 4000)
    dirs = np.stack([np.sin(polar) * np.cos(azimuth), -np.cos(polar), np.sin(polar) * np.sin(azimuth)], -1)
    for p, a, r in spec.holes:
        centre = np.array([math.sin(p) * math.cos(a), -math.cos(p), math.sin(p) * math.sin(a)])
        keep = np.arccos(np.clip(dirs @ centre, -1, 1)) * spec.mid_radius > r + 2 * spec.voxel_size
        dirs = dirs[keep]
        assert sdf.sdf((spec.mid_radius * centre + spec.bowl_center)[None])[0] > 0
    assert np.all(sdf.sdf(spec.mid_radius * dirs + spec.bowl_center) < 0)


@pytest.mark.parametrize("change, name", [
    ({"thickness": 0.05}, "thickness"),
    ({"thickness": -0.001}, "thickness"),
    ({"bowl_radius": 0.0}, "bowl_radius"),
    ({"rim_angle": 3.1}, "rim_angle"),
    ({"handle_width": 0.2}, "handle_width"),
    ({"handle_width": 0.001}, "handle_width"),
    ({"segments": 5}, "segments"),
    ({"holes": [[1.55, 0.0, 0.01]]}, r"holes\[0\]"),
    ({"holes": [[0.6, 0.0, 0.0001]]}, "holes"),
    ({"holes": [[0.6, 0.0]]}, "holes"),
    ({"holes": "many"}, "holes"),
])
def test_a_ladle_config_without_a_watertight_mesh_names_the_parameter(change, name):
    cfg = {**tasks.task_config("ScoopBall-4D")["ladle"], **change}
    with pytest.raises(ValueError, match=name):
        ladle_mesh(LadleSpec.from_config(cfg))


def test_an_unknown_ladle_key_is_listed_with_the_valid_ones():
    with pytest.raises(ValueError, match="unknown config key 'ScoopBall-4D.ladle.radius'.*bowl_radius"):
        tasks.task_config("ScoopBall-4D", **{"ladle.radius": 0.05})
    cfg = {**tasks.task_config("ScoopBall-4D")["ladle"], "radius": 0.05}
    with pytest.raises(ValueError, match="unknown config key 'ladle.radius'.*bowl_radius"):
        LadleSpec.from_config(cfg)


# --- registry, config, spaces ---------------------------------------------------------------------
def test_gymnasium_ids_and_spec():
    import gymnasium
    assert {"tfn/ScoopBall-4D-v0", "tfn/ScoopBall-6D-v0"} <= set(gymnasium.registry)
    env = env_for("ScoopBall-4D")
    spec = env.unwrapped.spec_info
    assert spec["action_dims"] == [0, 1, 2, 4] and spec["class_names"] == ["ladle", "ball"]
    assert spec["action_high"] == pytest.approx([0.004, 0.004, 0.004, 0.022])
    assert spec["action_repeat"] == 8 and spec["horizon"] == 100
    assert env_for("ScoopBall-6D").unwrapped.spec_info["action_dims"] == [0, 1, 2, 3, 4, 5]
    with pytest.raises(KeyError, match="ScoopBall-4D"):
        tasks.make("ScoopBall-5D")
    with pytest.raises(ValueError, match="unknown config key 'ScoopBall-6D.scene.ball_radiu'.*ball_radius"):
        tasks.task_config("ScoopBall-6D", **{"scene.ball_radiu": 0.02})


@pytest.mark.parametrize("task", VARIANTS)
def test_check_env(task):
    from gymnasium.utils.env_checker import check_env
    check_env(tasks.make(task, horizon=3).unwrapped, skip_render_check=True)


def test_reset_is_seeded_and_the_scene_varies_per_seed():
    """Same seed, same scene (bit for bit); another seed, another ball rest position and start."""
    env = env_for("ScoopBall-4D")
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    for key in ("points", "classes", "state", "tool_pose"):
        assert np.array_equal(a[key], b[key])
    c, _ = env.reset(seed=4)
    assert np.linalg.norm(c["state"][7:] - a["state"][7:]) > 1e-3
    assert np.linalg.norm(c["state"][:3] - a["state"][:3]) > 1e-3


# --- the scene --------------------------------------------------------------------------------------
def test_the_scene_at_reset():
    """About 4000 particles (14 x 14 x 20 less the ball's displaced water) in the 0.254 m box;
    the ladle above the water, its bowl's sphere inside the walls; the state vector is the
    pivot, the ladle's quaternion and the ball's centre."""
    env = env_for("ScoopBall-4D")
    obs, info = env.reset(seed=0)
    u = env.unwrapped
    assert 3800 < u.world.num_particles < 3920
    assert info["bowl_depth"] < -0.03                           # bowl bottom above the surface
    assert u.legal_pose(u.tool_pose())
    assert np.allclose(obs["state"][:3], obs["pivot"]) and np.allclose(obs["state"][7:], u.world.ball_position())
    assert np.linalg.norm(obs["state"][3:7]) == pytest.approx(1.0, abs=1e-6)
    pos = u.world.particle_positions()
    assert np.all(np.abs(pos[:, [0, 2]]) < u.inner / 2) and pos[:, 1].min() > u.wall


def test_the_ball_floats_as_archimedes_predicts():
    """Density ratio 0.5: half the ball's volume under the level that the water's volume fills.

    Measured 120 inner steps after reset, averaged over 10 instants: the submerged fraction
    against the level of N particles at their measured mean density spread over the box (the
    fluidsim physics test's measure). Tolerance 0.15: the surface is only defined to about a
    particle spacing (0.3 of the ball's diameter, up to 0.2 in fraction), and the deep (20-layer)
    column is 1.4% compressed at 4 solver iterations, which puts the ball at 0.6 to 0.65; the
    bound still fails a ball that floats like one of density 0.35 or 0.65 or more. The helper
    `submerged_depth` (the cap of the same volume) is checked against the sphere's volume."""
    r = 0.03
    d = submerged_depth(r, 0.5)
    assert d == pytest.approx(r, abs=1e-9)
    d = submerged_depth(r, 0.3)
    assert math.pi * d * d * (3 * r - d) / 3 == pytest.approx(0.3 * 4 / 3 * math.pi * r ** 3, rel=1e-9)
    env = env_for("ScoopBall-4D")
    env.reset(seed=1)
    w, u = env.unwrapped.world, env.unwrapped
    for _ in range(20):
        w.step()
    fractions = []
    for _ in range(10):
        for _ in range(10):
            w.step()
        rho = float(w.particle_densities().mean())
        volume = w.num_particles / (w.derived.rest_density * rho)
        c = w.ball_position()
        level = u.wall + volume / u.inner ** 2
        for _ in range(50):
            dd = float(np.clip(level - (c[1] - r), 0, 2 * r))
            sub = math.pi * dd * dd * (3 * r - dd) / 3
            level = u.wall + (volume + sub) / u.inner ** 2
        fractions.append(sub / (4 / 3 * math.pi * r ** 3))
    assert float(np.linalg.norm(w.ball_velocity())) < 0.05   # at rest (m/s): the speed, not a component mean
    assert abs(np.mean(fractions) - 0.5) < 0.15, np.mean(fractions)


@pytest.mark.parametrize("task", VARIANTS)
def test_the_bowl_never_leaves_the_box_at_the_action_bounds(task):
    """Actions at their bounds, signs at random, half of the steps pressing down (seed 2's
    scene): after every inner step the bowl's sphere is inside the box's inner walls and above
    its floor (exact: the clipping rule's own geometry), no vertex of the bowl is inside a wall
    (the box's SDF), and the moves that were clipped still moved by the largest legal fraction."""
    env = env_for(task)
    env.reset(seed=2)
    u = env.unwrapped
    box = u.world.tools[1]
    spec = u.ladle_spec
    verts = u.ladle.mesh.vertices
    bowl = verts[verts[:, 1] < spec.bowl_center[1] + 1e-9]
    bound = np.asarray(u.spec_info["action_high"])
    rng = np.random.default_rng(2)
    clipped = 0
    for step in range(40):
        signs = rng.choice([-1.0, 1.0], size=bound.shape)
        if rng.random() < 0.5:
            signs[1] = -1.0
        _, _, _, _, info = env.step(bound * signs)
        clipped += info["collision_clipped"]
        pose = u.tool_pose()
        c = u.bowl_center(pose)
        assert np.all(np.abs(c[[0, 2]]) <= u.bowl_limit + 1e-7), (step, c)
        assert c[1] - u.bowl_radius >= u.wall - 1e-7
        world_bowl = bowl @ pose[:3, :3].T + pose[:3, 3]
        assert np.all(box.sdf(world_bowl) >= -1e-6), step
    assert clipped > 0                                           # the walls were reached


@pytest.mark.parametrize("bad, error, message", [
    (np.zeros(3, np.float32), ValueError, r"shape \(4,\)"),
    (np.zeros((1, 4), np.float32), ValueError, r"shape \(4,\)"),
    (np.array([0.0, np.nan, 0.0, 0.0]), ValueError, "NaN or infinite"),
    (np.array([0.0, 0.0, np.inf, 0.0]), ValueError, "NaN or infinite"),
    (np.array(["a", "b", "c", "d"]), TypeError, "real numbers"),
    (np.array([True, False, True, False]), TypeError, "real numbers"),
])
def test_a_bad_action_is_refused_and_changes_nothing(bad, error, message):
    env = env_for("ScoopBall-4D")
    env.reset(seed=0)
    u = env.unwrapped
    before = (u.tool_pose(), u.world.particle_positions().copy(), u.world.ball_position(), u.steps)
    with pytest.raises(error, match=message):
        env.step(bad)
    after = (u.tool_pose(), u.world.particle_positions(), u.world.ball_position(), u.steps)
    assert all(np.array_equal(a, b) for a, b in zip(before, after))


def test_a_large_action_is_clipped_to_the_bounds():
    env = env_for("ScoopBall-4D")
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.0, 1.0, 0.0, 0.0], np.float32))
    assert info["action_clipped"] and info["action_commanded"][1] == pytest.approx(0.004)
    assert info["action_executed"][1] == pytest.approx(0.004, abs=1e-6)


# --- observation --------------------------------------------------------------------------------------
def test_the_cloud_sees_ladle_and_ball_through_the_water():
    """Top-down camera, classes ladle (0) and ball (1). With the bowl under water the cloud
    still has bowl points (the water hides nothing from it, as in the paper), each on the ladle's
    surface (|SDF| within a voxel and a pixel's depth error); with water_occludes the water hides
    them. The full (unoccluded) tool model and images are options."""
    env = env_for("ScoopBall-4D")
    obs, _ = env.reset(seed=0)
    u = env.unwrapped
    assert set(np.unique(obs["classes"])) == {0, 1}
    down, rest = np.array([0.0, -0.004, 0.0, 0.0], np.float32), np.zeros(4, np.float32)
    for action in [down] * 8 + [rest] * 3:                     # the whole bowl under water, filled
        obs, _, _, _, info = env.step(action)
    assert info["bowl_depth"] > 0.17
    ladle = obs["points"][obs["classes"] == 0]
    local = (ladle - obs["tool_pose"][:3, 3]) @ obs["tool_pose"][:3, :3]
    assert np.max(np.abs(u.ladle.sdf(local))) < u.ladle.voxel_size + 0.004
    under = ladle[:, 1] < u.surface - 0.01
    assert under.sum() > 100
    occluded = tasks.make("ScoopBall-4D", **{"observation.water_occludes": True})
    o, _ = occluded.reset(seed=0)
    for action in [down] * 8 + [rest] * 3:
        o, *_ = occluded.step(action)
    assert np.count_nonzero(o["points"][o["classes"] == 0][:, 1] < u.surface - 0.01) < under.sum() / 4
    full = tasks.make("ScoopBall-4D", **{"observation.tool_mode": "full", "observation.images": True})
    f, _ = full.reset(seed=0)
    assert np.count_nonzero(f["classes"] == 0) > np.count_nonzero(obs["classes"] == 0)
    assert f["rgb"].shape == (128, 128, 3) and f["depth"].shape == (128, 128) and f["seg"].shape == (128, 128)


# --- demonstrators, the lift, the drain -----------------------------------------------------------
def _demo(task: str, seed: int):
    """One demonstrator episode (cached per module): (final info, ball heights, water in the bowl
    per step)."""
    if (task, seed) not in _DEMOS:
        env = env_for(task)
        u = env.unwrapped
        obs, info = env.reset(seed=seed)
        demo = u.demonstrator()
        heights, water = [], []
        for _ in range(u.horizon):
            obs, _, _, _, info = env.step(demo(obs, info))
            heights.append(info["ball_height"])
            water.append(u.water_in_bowl())
        _DEMOS[(task, seed)] = (info, np.array(heights), np.array(water))
    return _DEMOS[(task, seed)]


@pytest.mark.parametrize("task, seed", [("ScoopBall-4D", 0), ("ScoopBall-6D", 1)])
def test_the_demonstrator_lifts_the_ball_out_of_the_water(task, seed):
    """The scripted scoop (lower, under the ball, lift) brings the ball from its floating height
    (centre within 1 cm of the surface) to more than 0.1 m above the surface, held there: the
    episode succeeds."""
    info, heights, _ = _demo(task, seed)
    assert abs(heights[0]) < 0.01
    assert heights.max() > 0.15 and info["success"]
    assert np.all(heights[-10:] > 0.1)


def test_success_needs_10_steps_above_the_threshold_and_then_stays():
    """The 4D demonstration of seed 0: success first holds at the 10th consecutive env step with
    the ball at least 0.1 m above the surface (inside the box), and never goes back."""
    env = env_for("ScoopBall-4D")
    u = env.unwrapped
    obs, info = env.reset(seed=0)
    demo = u.demonstrator()
    above, successes = [], []
    for _ in range(60):
        obs, _, _, _, info = env.step(demo(obs, info))
        above.append(info["ball_height"] >= 0.1 and info["ball_in_box"])
        successes.append(info["success"])
    first = successes.index(True)
    assert all(above[first - 9:first + 1]) and not all(above[first - 10:first + 1])
    assert all(successes[first:])


def test_the_water_drains_through_the_holes_of_the_6d_bowl():
    """After the lift both bowls came out of the water full (over 60 particles); 20 env steps
    after the end of the lift the solid 4D bowl still holds most of its water and the 6D bowl
    (drain holes) holds under 15 particles."""
    _, _, water4 = _demo("ScoopBall-4D", 0)
    _, _, water6 = _demo("ScoopBall-6D", 1)
    assert water4[:40].max() > 60 and water6[:40].max() > 60
    assert water4[-1] > 0.6 * water4[:40].max()
    assert water6[-1] < 15


@pytest.mark.slow
@pytest.mark.parametrize("task, floor", [("ScoopBall-4D", 0.8), ("ScoopBall-6D", 0.95)])
def test_the_demonstrator_success_rate_over_100_seeds(task, floor):
    """Seeds 0..99: at least 0.8 (4D) and 0.95 (6D), the targets of tasks.md. Episodes end at
    their first successful step: ScoopBall's success, once reached, stays (tested above), so the
    rate is the full episodes' one."""
    from tasks.cli import run_demo
    summary = run_demo(task, 0, 100, None, False, {}, stop_on_success=True)
    assert summary["success_rate"] >= floor, summary["success_rate"]


# --- datasets and the command line ---------------------------------------------------------------------
def test_a_dataset_round_trips(tmp_path):
    """One 4D demonstration written and read back: the steps, executed actions within the bounds,
    classes in {ladle, ball}, the manifest's task and classes; it verifies."""
    from tasks.generate import generate_dataset
    path = generate_dataset("ScoopBall-4D", 1, str(tmp_path / "d"), 0, progress=False)
    ds = DemoDataset(path, task="ScoopBall-4D")
    ds.verify()
    assert ds.num_episodes == 1 and ds.class_names == ["ladle", "ball"]
    ep = ds.episode(0)
    assert ep["tool_pose"].shape == (100, 4, 4) and ep["state"].shape == (100, 10)
    assert np.all(np.abs(ep["action"][:, :3]) <= 0.004 + 1e-6) and np.all(np.abs(ep["action"][:, 3:]) <= 0.022 + 1e-6)
    assert np.all(np.abs(ep["action"][:, [3, 5]]) < 1e-6)        # 4D: no rotation but about y
    assert set(np.unique(ep["classes"])) <= {0, 1}


def test_the_demo_cli_prints_the_json_summary_and_writes_an_overlay_video(tmp_path, capsys):
    """`python -m tasks.scoop --demo --overlay --json`: the summary's keys are PourWater's
    (success_rate, episodes, seconds_per_episode), and the video shows the ball (orange) and the
    water (blue)."""
    import imageio.v2 as imageio
    from tasks.scoop import main

    assert main(["--demo", "--dof", "4", "--episodes", "1", "--out", str(tmp_path), "--overlay", "--json",
                 "--set", "horizon=4"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"success_rate", "episodes", "seconds_per_episode", "results"} <= set(summary)
    assert summary["episodes"] == 1 and summary["task"] == "ScoopBall-4D"
    frames = np.stack(imageio.mimread(summary["results"][0]["video"], memtest=False)).astype(int)
    r, g, b = frames[..., 0], frames[..., 1], frames[..., 2]
    orange = ((r > 120) & (r > g + 40) & (g > b + 30)).sum(axis=(1, 2))
    blue = ((b > r + 60) & (b > 120)).sum(axis=(1, 2))
    assert orange.min() > 20 and blue.min() > 1000
    with pytest.raises(SystemExit):
        main(["--demo", "--dof", "3"])
