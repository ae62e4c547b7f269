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
                                 {"dt": float("nan")}, {"friction": 1.5}, {"arch": "tpu"},
                                 {"scorr_n": 16}])
def test_config_rejects_bad_values_by_name(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        SimConfig(**bad)


def test_config_unknown_field_lists_valid_ones():
    with pytest.raises(ValueError, match="unknown SimConfig field.*'spacng'.*valid fields"):
        SimConfig.from_dict({"spacng": 0.01})
    with pytest.raises(ValueError, match="unknown SimConfig field"):
        SimConfig().replace(iterationz=3)


def test_shapes_reject_non_positive_sizes():
    with pytest.raises(ValueError, match="BoxContainer.inner_x"):
        BoxContainer(0.0, 0.1, 0.2)
    with pytest.raises(ValueError, match="Sphere.radius"):
        Sphere(-0.1)
    with pytest.raises(ValueError, match="height"):
        BoxContainer(0.1, 0.1, 0.01, wall=0.02)


def test_non_watertight_mesh_is_refused_by_name():
    mesh = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    mesh.update_faces(np.arange(len(mesh.faces) - 2))  # punch a hole
    with pytest.raises(ValueError, match="'holey'.*not watertight"):
        MeshSDF(mesh, name="holey")


def test_nan_pose_raises_and_world_stays_usable(world):
    world.clear()
    i = world.add_tool(BoxContainer(0.1, 0.1, 0.2), make_pose())
    world.add_fluid_block((-0.04, 0.03, -0.04), (0.04, 0.1, 0.04))
    bad = make_pose(position=(0.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match="pose of tool 0.*NaN"):
        world.set_tool_pose(i, bad)
    with pytest.raises(ValueError, match="4x4"):
        world.set_tool_pose(i, np.eye(3))
    with pytest.raises(IndexError, match="no tool 5"):
        world.set_tool_pose(5, np.eye(4))
    world.step()
    assert np.all(np.isfinite(world.particle_positions()))
    assert np.allclose(world.tool_pose(i), np.eye(4))


def test_bad_particles_are_refused(world):
    world.clear()
    with pytest.raises(ValueError, match="shape"):
        world.add_particles(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="NaN"):
        world.add_particles(np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="outside the world box"):
        world.add_particles(np.array([[0.0, -0.5, 0.0]]))
    with pytest.raises(ValueError, match="max_particles"):
        world.add_particles(np.full((world.cfg.max_particles + 1, 3), 0.1))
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


def test_worlds_of_one_capacity_share_fields_safely(world):
    """A second World of the same capacity takes the fields over; the first one then raises
    instead of silently showing the other scene, and works again after clear()."""
    world.clear()
    world.add_tool(BoxContainer(0.1, 0.1, 0.2), make_pose())
    world.add_ball(0.02, 0.5, (0.0, 0.3, 0.0))
    other = World()
    other.add_fluid_block((-0.02, 0.05, -0.02), (0.02, 0.09, 0.02))
    stale_queries = [world.step, world.particle_positions, lambda: world.add_particles(np.zeros((1, 3))),
                     lambda: world.tool_sdf(0, np.zeros((2, 3))), lambda: world.has_ball, world.ball_position,
                     world.ball_velocity, lambda: world.tool_pose(0), lambda: world.particles_inside(0),
                     lambda: world.set_tool_pose(0, make_pose()), lambda: world.add_fluid_block((0, 0.1, 0), (0.1, 0.2, 0.1))]
    for query in stale_queries:
        with pytest.raises(RuntimeError, match="another World.*own process"):
            query()
    world.clear()
    world.step()
    assert world.num_particles == 0


def test_fluid_block_spacing_and_size_are_checked_before_building(world):
    """A zero, negative or non-finite spacing is refused, and a lattice larger than the capacity
    left is refused before it is built (a spacing of 1e-5 m over 0.1 m would be 1e12 points)."""
    world.clear()
    for bad in (0, 0.0, -0.01, float("nan"), float("inf"), True, "0.01"):
        with pytest.raises(ValueError, match="spacing must be a positive finite number"):
            world.add_fluid_block((0, 0.1, 0), (0.1, 0.2, 0.1), spacing=bad)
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


def test_cpu_thread_count_from_env_or_core_count(monkeypatch):
    """FLUIDSIM_CPU_THREADS sets Taichi's CPU pool; without it, 3 per core on small machines."""
    import os

    from fluidsim.backend import cpu_threads

    monkeypatch.setenv("FLUIDSIM_CPU_THREADS", "3")
    assert cpu_threads() == 3
    for bad in ("0", "-2", "two"):
        monkeypatch.setenv("FLUIDSIM_CPU_THREADS", bad)
        with pytest.raises(ValueError, match=f"FLUIDSIM_CPU_THREADS must be a positive integer, got '{bad}'"):
            cpu_threads()
    monkeypatch.delenv("FLUIDSIM_CPU_THREADS")
    cores = os.cpu_count() or 1
    assert cpu_threads() == (3 * cores if cores <= 4 else cores)
