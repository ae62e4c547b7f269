"""The simulator's API: configuration, scene building, queries, motion validity, bad input, reuse."""
import math
import resource

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from fluidsim import Box, BoxContainer, MeshSDF, SimConfig, Sphere, World, make_pose
from fluidsim.backend import compiled_kernel_count
from fluidsim.collision import shapes_intersect
from fluidsim.transforms import apply_delta, delta_between, interpolate_pose, matrix_to_rotvec, rotvec_to_matrix


def test_config_defaults_match_softgym_water():
    cfg = SimConfig()
    assert (cfg.spacing, cfg.dt, cfg.substeps, cfg.iterations) == (0.01815, 0.01, 2, 4)
    assert math.isclose(cfg.kernel_radius, 0.033, rel_tol=1e-9)  # FleX's radius


def test_derived_constants_follow_the_spacing():
    """Rest density is a lattice sum: it scales as 1/spacing^3 (number density) within 1%, and
    epsilon as 1/spacing^2, when the spacing doubles at a fixed kernel ratio."""
    a, b = SimConfig().derived(), SimConfig(spacing=2 * 0.01815).derived()
    assert math.isclose(a.rest_density / b.rest_density, 8.0, rel_tol=1e-6)
    assert math.isclose(a.epsilon / b.epsilon, 4.0, rel_tol=1e-6)
    assert abs(a.rest_density * 0.01815 ** 3 - 1.0) < 0.02  # ~ one particle per spacing^3


@pytest.mark.parametrize("bad", [{"spacing": 0.0}, {"spacing": -1.0}, {"iterations": 0},
                                 {"dt": float("nan")}, {"friction_rate": -1.0}, {"arch": "tpu"},
                                 {"scorr_n": 16}, {"warm_start": 1.5}, {"warm_start": -0.1}])
def test_config_rejects_bad_values_by_name(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        SimConfig(**bad)


@pytest.mark.parametrize("factor", [1.0, 0.9, 3.6, 5.0])
def test_config_bounds_the_kernel_radius_factor(factor):
    """The ghost-fluid wall density sums three lattice planes behind a surface (at 0.5, 1.5 and 2.5
    spacings): exact only while h <= 3.5 spacings; at h <= 1 spacing the rest lattice has no
    neighbour within h. Outside (1, 3.5] the config refuses the factor and names the limit."""
    with pytest.raises(ValueError, match=r"kernel_radius_factor must lie in \(1, 3.5\]"):
        SimConfig(kernel_radius_factor=factor)


@pytest.mark.parametrize("factor", [1.05, 3.5])
def test_kernel_radius_factor_at_the_bounds_is_accepted(factor):
    """Just inside the bounds the derived constants (epsilon, s_corr strength, the ghost-fluid
    scale) are finite and positive."""
    d = SimConfig(kernel_radius_factor=factor).derived()
    assert all(math.isfinite(v) and v > 0 for v in (d.epsilon, d.scorr_strength, d.boundary_scale))


@pytest.mark.parametrize("build, name", [(lambda: SimConfig.from_dict({"spacng": 0.01}), "spacng"),
                                         (lambda: SimConfig().replace(iterationz=3), "iterationz")],
                         ids=["from_dict", "replace"])
def test_config_unknown_field_lists_valid_ones(build, name):
    with pytest.raises(ValueError, match=f"unknown config key 'SimConfig.{name}'; valid keys here: arch, spacing"):
        build()


@pytest.mark.parametrize("build, message", [(lambda: BoxContainer(0.0, 0.1, 0.2), "BoxContainer.inner_x"),
                                            (lambda: Sphere(-0.1), "Sphere.radius"),
                                            (lambda: BoxContainer(0.1, 0.1, 0.01, wall=0.02), "height")],
                         ids=["zero_width", "negative_radius", "height_below_wall"])
def test_shapes_reject_non_positive_sizes(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_non_watertight_mesh_is_refused_by_name():
    mesh = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    mesh.update_faces(np.arange(len(mesh.faces) - 2))  # punch a hole
    with pytest.raises(ValueError, match="'holey'.*not watertight"):
        MeshSDF(mesh, name="holey")


@pytest.mark.parametrize("index, pose, error, message", [
    (0, make_pose(position=(0.0, float("nan"), 0.0)), ValueError, "pose of tool 0.*NaN"),
    (0, np.eye(3), ValueError, "4x4"),
    (5, np.eye(4), IndexError, "no tool 5"),
], ids=["nan", "not_4x4", "no_such_tool"])
def test_bad_pose_raises_and_world_stays_usable(world, index, pose, error, message):
    world.clear()
    i = world.add_tool(BoxContainer(0.1, 0.1, 0.2), make_pose())
    world.add_fluid_block((-0.04, 0.03, -0.04), (0.04, 0.1, 0.04))
    with pytest.raises(error, match=message):
        world.set_tool_pose(index, pose)
    world.step()
    assert np.all(np.isfinite(world.particle_positions()))
    assert np.allclose(world.tool_pose(i), np.eye(4))


@pytest.mark.parametrize("make, message", [
    (lambda cfg: np.zeros((4, 2)), "shape"),
    (lambda cfg: np.full((2, 3), np.nan), "NaN"),
    (lambda cfg: np.array([[0.0, -0.5, 0.0]]), "outside the world box"),
    (lambda cfg: np.full((cfg.max_particles + 1, 3), 0.1), "max_particles"),
], ids=["not_m_by_3", "nan", "outside_box", "over_capacity"])
def test_bad_particles_are_refused(world, make, message):
    world.clear()
    with pytest.raises(ValueError, match=message):
        world.add_particles(make(world.cfg))
    assert world.num_particles == 0


def test_rotation_helpers_round_trip(rng):
    """rotvec <-> matrix and delta <-> pose are inverse to 1e-9 (float64), near 0 and near pi too."""
    for angle in (0.0, 1e-8, 0.3, 2.0, math.pi - 1e-6):
        axis = rng.normal(size=3)
        r = axis / np.linalg.norm(axis) * angle
        assert np.allclose(matrix_to_rotvec(rotvec_to_matrix(r)), r, atol=1e-6)
        # and against an independent implementation (a round trip alone would pass a transposed pair)
        assert np.allclose(rotvec_to_matrix(r), Rotation.from_rotvec(r).as_matrix(), atol=1e-12)
    pose = make_pose(rng.normal(size=3) * 0.5, rng.normal(size=3))
    delta = np.array([0.01, -0.02, 0.005, 0.01, 0.02, -0.015])
    pivot = np.array([0.0, 0.1, 0.0])
    moved = apply_delta(pose, pivot, delta)
    assert np.allclose(delta_between(pose, moved, pivot), delta, atol=1e-9)
    half = interpolate_pose(pose, moved, 0.5, pivot)
    assert np.allclose(delta_between(pose, half, pivot), delta / 2, atol=1e-9)


def test_particles_inside_container(world):
    world.clear()
    cup = BoxContainer(0.1, 0.1, 0.2, 0.02)
    i = world.add_tool(cup, make_pose(rotation=(0, 0, 0.3), position=(0.3, 0.1, 0.0)))
    inside_local = np.array([[0.0, 0.1, 0.0], [0.04, 0.19, -0.04]])
    outside_local = np.array([[0.0, 0.21, 0.0], [0.06, 0.1, 0.0], [0.0, 0.01, 0.0]])
    pose = world.tool_pose(i)
    pts = np.concatenate([inside_local, outside_local]) @ pose[:3, :3].T + pose[:3, 3]
    assert world.particles_inside(i, pts).tolist() == [True, True, False, False, False]


def test_taichi_sdf_matches_numpy_reference(world, rng):
    """The solver's SDF (Taichi, f32) equals the shapes' numpy SDF within 1e-5 m for boxes,
    containers and spheres at random poses."""
    world.clear()
    shapes = [BoxContainer(0.12, 0.08, 0.2, 0.02), Box((0.05, 0.1, 0.02)), Sphere(0.07)]
    poses = [make_pose(rng.normal(size=3) * 0.4, (0.2 * k, 0.3, 0.0)) for k in range(3)]
    for shape, pose in zip(shapes, poses):
        world.add_tool(shape, pose)
    pts = rng.uniform((-0.2, 0.0, -0.2), (0.6, 0.6, 0.2), (500, 3))
    for i, (shape, pose) in enumerate(zip(shapes, poses)):
        local = (pts - pose[:3, 3]) @ pose[:3, :3]
        assert np.allclose(world.tool_sdf(i, pts), shape.sdf(local), atol=1e-5)


@pytest.mark.parametrize("kind", ["sphere", "box"])
def test_mesh_sdf_matches_analytic_within_half_a_voxel(world, rng, kind):
    """A mesh SDF (voxel grid + trilinear lookup) of a trimesh primitive matches the analytic
    signed distance within half a voxel (trilinear interpolation of a distance field errs by at
    most that where the gradient turns, at edges; elsewhere far less), in numpy and in Taichi."""
    if kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
        analytic = Sphere(0.05)
    else:
        mesh = trimesh.creation.box(extents=(0.08, 0.05, 0.1))
        analytic = Box((0.04, 0.025, 0.05))
    sdf = MeshSDF(mesh, resolution=40, padding=0.02, name=kind)
    pts = rng.uniform(sdf.origin + sdf.voxel_size, sdf.origin + (sdf.dims - 2) * sdf.voxel_size, (2000, 3))
    err = np.abs(sdf.sdf(pts) - analytic.sdf(pts))
    assert err.max() < 0.5 * sdf.voxel_size, (err.max(), sdf.voxel_size)
    world.clear()
    world.add_tool(sdf, make_pose(position=(0.1, 0.2, 0.0)))
    taichi_vals = world.tool_sdf(0, pts + [0.1, 0.2, 0.0])
    assert np.allclose(taichi_vals, sdf.sdf(pts), atol=1e-5)


def test_mesh_tool_holds_water(world):
    """Water poured onto a mesh box (solid) rests on top of it: no particle inside it."""
    world.clear()
    mesh = trimesh.creation.box(extents=(0.2, 0.06, 0.2))
    i = world.add_tool(MeshSDF(mesh, resolution=32, name="slab"), make_pose(position=(0.0, 0.1, 0.0)))
    world.add_fluid_block((-0.05, 0.16, -0.05), (0.05, 0.22, 0.05))
    for _ in range(40):
        world.step()
    assert world.tool_sdf(i, world.particle_positions()).min() > 0.0


def test_pose_is_valid_is_exact_for_boxes(world):
    world.clear()
    a = BoxContainer(0.1, 0.1, 0.2, 0.02)   # outer half width 0.07
    b = BoxContainer(0.1, 0.1, 0.15, 0.02)
    i = world.add_tool(a, make_pose(position=(0.0, 0.0, 0.0)))
    world.add_tool(b, make_pose(position=(0.3, 0.0, 0.0)))
    assert world.pose_is_valid(i, make_pose(position=(0.3 - 0.14 - 1e-4, 0.0, 0.0)))
    assert not world.pose_is_valid(i, make_pose(position=(0.3 - 0.14 + 1e-3, 0.0, 0.0)))
    assert not world.pose_is_valid(i, make_pose(position=(0.0, -1e-3, 0.0)))  # below the floor
    # Above the other cup's rim, over its mouth: clear; dipped 1 mm into its wall: not.
    assert world.pose_is_valid(i, make_pose(position=(0.3 - 0.14 + 0.02, 0.15 + 1e-4, 0.0)))
    assert not world.pose_is_valid(i, make_pose(position=(0.3 - 0.14 + 0.02, 0.15 - 1e-3, 0.0)))
    # Exact where a bounding-box test is not: a's corner inside b's open mouth touches nothing.
    tilted = make_pose(rotation=(0, 0, -0.6), position=(0.3, 0.2, 0.0))
    assert shapes_intersect(a, tilted, b, world.tool_pose(1)) == (not world.pose_is_valid(i, tilted))


def test_many_resets_without_recompiling_or_growing_memory(world, rng):
    """200 scenes of different particle counts and cup sizes in one process: no kernel is compiled
    after the first few, and resident memory grows by less than 20 MB (allocator noise)."""
    def scene():
        world.clear()
        inner = rng.uniform(0.06, 0.16)
        world.add_tool(BoxContainer(inner, inner, 0.3, rng.uniform(0.02, 0.03)), make_pose())
        world.add_fluid_block((-inner / 2, 0.03, -inner / 2), (inner / 2, rng.uniform(0.06, 0.15), inner / 2))
        world.step()

    for _ in range(5):
        scene()
    kernels = compiled_kernel_count()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    for _ in range(200):
        scene()
    assert compiled_kernel_count() == kernels
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - rss < 20


_STALE_USES = {
    "step": lambda w: w.step(),
    "particle_positions": lambda w: w.particle_positions(),
    "add_particles": lambda w: w.add_particles(np.zeros((1, 3))),
    "add_fluid_block": lambda w: w.add_fluid_block((0, 0.1, 0), (0.1, 0.2, 0.1)),
    "add_tool": lambda w: w.add_tool(Sphere(0.02), make_pose(position=(0.3, 0.3, 0.0))),
    "add_ball": lambda w: w.add_ball(0.02, 0.5, (0.3, 0.3, 0.0)),
    "tool_sdf": lambda w: w.tool_sdf(0, np.zeros((2, 3))),
    "has_ball": lambda w: w.has_ball,
    "ball_position": lambda w: w.ball_position(),
    "ball_velocity": lambda w: w.ball_velocity(),
    "tool_pose": lambda w: w.tool_pose(0),
    "particles_inside": lambda w: w.particles_inside(0),
    "set_tool_pose": lambda w: w.set_tool_pose(0, make_pose()),
}


@pytest.mark.parametrize("use", list(_STALE_USES))
def test_a_stale_world_raises_instead_of_showing_another_scene(world, use):
    """A second World of the same capacity takes the fields over; the first one then raises
    (the error World's docstring quotes) instead of silently reading or changing the other scene."""
    world.clear()
    world.add_tool(BoxContainer(0.1, 0.1, 0.2), make_pose())
    world.add_ball(0.02, 0.5, (0.0, 0.3, 0.0))
    other = World()
    other.add_fluid_block((-0.02, 0.05, -0.02), (0.02, 0.09, 0.02))
    try:
        with pytest.raises(RuntimeError, match="this World's fields now hold another World's scene.*own process"):
            _STALE_USES[use](world)
        assert other.num_particles == len(other.particle_positions()) > 0   # the other scene is untouched
    finally:
        world.clear()   # the shared fixture World owns the fields again


def test_world_docstring_quotes_the_stale_world_error(world):
    """World's class docstring quotes the stale-World error word for word (whitespace aside)."""
    world.clear()
    World()   # takes the fields over
    try:
        with pytest.raises(RuntimeError) as info:
            world.step()
    finally:
        world.clear()
    assert " ".join(str(info.value).split()) in " ".join(World.__doc__.split())


def test_a_stale_world_works_again_after_clear(world):
    """clear() takes the fields back: the World steps and queries its own (empty) scene again."""
    world.clear()
    other = World()
    other.add_fluid_block((-0.02, 0.05, -0.02), (0.02, 0.09, 0.02))
    world.clear()
    world.step()
    assert world.num_particles == 0 and len(world.particle_positions()) == 0
    with pytest.raises(RuntimeError, match="another World's scene"):
        other.step()


@pytest.mark.parametrize("bad", [0, 0.0, -0.01, float("nan"), float("inf"), True, "0.01"])
def test_fluid_block_refuses_a_bad_spacing(world, bad):
    """A zero, negative or non-finite spacing (or one that is not a number) is refused by name."""
    world.clear()
    with pytest.raises(ValueError, match="spacing must be a positive finite number"):
        world.add_fluid_block((0, 0.1, 0), (0.1, 0.2, 0.1), spacing=bad)
    assert world.num_particles == 0


def test_fluid_block_size_is_checked_before_building(world):
    """A lattice larger than the capacity left is refused before it is built (a spacing of 1e-5 m
    over 0.1 m would be 1e12 points); a lattice that fits is built whole."""
    world.clear()
    with pytest.raises(ValueError, match=r"1e\+12 particles, more than the \d+ left of SimConfig.max_particles"):
        world.add_fluid_block((0, 0.1, 0), (0.1, 0.2, 0.1), spacing=1e-5)
    assert world.num_particles == 0
    assert world.add_fluid_block((0, 0.1, 0), (0.1, 0.2, 0.1), spacing=0.02) == 125


def test_several_meshes_get_their_own_voxels(world, rng):
    """Two different mesh tools in one scene each keep their own SDF (no voxel overwrite)."""
    world.clear()
    a = MeshSDF(trimesh.creation.icosphere(subdivisions=3, radius=0.04), resolution=24, name="a")
    b = MeshSDF(trimesh.creation.box(extents=(0.06, 0.06, 0.06)), resolution=24, name="b")
    world.add_tool(a, make_pose(position=(0.0, 0.2, 0.0)))
    world.add_tool(b, make_pose(position=(0.3, 0.2, 0.0)))
    pts = rng.uniform(-0.03, 0.03, (200, 3))
    assert np.allclose(world.tool_sdf(0, pts + [0.0, 0.2, 0.0]), a.sdf(pts), atol=1e-5)
    assert np.allclose(world.tool_sdf(1, pts + [0.3, 0.2, 0.0]), b.sdf(pts), atol=1e-5)


def test_kernel_errors_name_the_file_line_and_source(world):
    """A kernel with an error names the file, the line and the offending source, twice in a row."""
    import inspect

    import taichi as ti

    @ti.kernel
    def broken() -> ti.f32:
        return undefined_name + 1.0  # noqa: F821

    line = inspect.getsourcelines(broken)[1] + 2
    for _ in range(2):
        with pytest.raises(Exception) as info:
            broken()
        assert f'test_fluidsim_api.py", line {line}' in str(info.value)
        assert "undefined_name" in str(info.value)


def test_cpu_thread_count_from_env(monkeypatch):
    """FLUIDSIM_CPU_THREADS sets Taichi's CPU pool."""
    from fluidsim.backend import cpu_threads

    monkeypatch.setenv("FLUIDSIM_CPU_THREADS", "3")
    assert cpu_threads() == 3


def test_cpu_thread_count_from_core_count(monkeypatch):
    """Without FLUIDSIM_CPU_THREADS, 3 threads per core on machines of up to 4 cores, else one each."""
    import os

    from fluidsim.backend import cpu_threads

    monkeypatch.delenv("FLUIDSIM_CPU_THREADS", raising=False)
    cores = os.cpu_count() or 1
    assert cpu_threads() == (3 * cores if cores <= 4 else cores)


@pytest.mark.parametrize("bad", ["0", "-2", "two"])
def test_cpu_thread_count_refuses_a_bad_env_value(monkeypatch, bad):
    from fluidsim.backend import cpu_threads

    monkeypatch.setenv("FLUIDSIM_CPU_THREADS", bad)
    with pytest.raises(ValueError, match=f"FLUIDSIM_CPU_THREADS must be a positive integer, got '{bad}'"):
        cpu_threads()
