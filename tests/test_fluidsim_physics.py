"""Physics of the PBF simulator: mass, incompressibility, leakage, buoyancy, determinism."""
import math

import numpy as np
import pytest

from fluidsim import BoxContainer, World, make_pose
from fluidsim.launch import fast_launch_enabled
from fluidsim.neighbors import CPU_PAD_WIDTH, MAX_PAD_WIDTH
from fluidsim.transforms import apply_delta, transform_points, invert_pose


def settled_tank(world, inner=0.16, layers=12, steps=150, ball=None):
    """Water on a lattice in an open box (wall 0.02 m), settled for `steps` inner steps."""
    world.clear()
    s = world.cfg.spacing
    tank = BoxContainer(inner, inner, 0.35, 0.02)
    world.add_tool(tank, make_pose())
    half = inner / 2
    n = world.add_fluid_block((-half, 0.02, -half), (half, 0.02 + layers * s + 1e-6, half))
    if ball is not None:
        world.add_ball(*ball)
    for _ in range(steps):
        world.step()
    return tank, n


def test_mass_containment_and_domain(world):
    """Water poured from a moving, tilting cup into another: the particle count never changes, no
    NaN, no particle inside a solid beyond 0.2 spacing (the projection holds particles at 0.5
    spacing outside every surface after each iteration; the final friction step moves them by a
    fraction of a substep's motion), none outside the world box."""
    world.clear()
    s = world.cfg.spacing
    cup = BoxContainer(0.1, 0.1, 0.22, 0.02)
    target = BoxContainer(0.16, 0.16, 0.18, 0.02)
    i_cup = world.add_tool(cup, make_pose(position=(0.0, 0.25, 0.0)))
    world.add_tool(target, make_pose(position=(0.25, 0.0, 0.0)))
    n0 = world.add_fluid_block((-0.05, 0.27, -0.05), (0.05, 0.40, 0.05))
    pose = world.tool_pose(i_cup)
    for step in range(160):
        delta = np.zeros(6)
        if step >= 20:
            delta[0] = 0.001 if step < 80 else 0.0   # move toward the target
            delta[5] = -0.015 if step < 120 else 0.0  # tilt the mouth toward +x
        pose = apply_delta(pose, cup.pivot_local, delta)
        world.set_tool_pose(i_cup, pose)
        world.step()
    x = world.particle_positions()
    assert world.num_particles == n0 == len(x)
    assert np.all(np.isfinite(x))
    lo, hi = np.array(world.cfg.domain_lo), np.array(world.cfg.domain_hi)
    assert np.all(x >= lo) and np.all(x <= hi)
    for i, shape in enumerate(world.tools):
        local = transform_points(invert_pose(world.tool_pose(i)), x)
        assert shape.sdf(local).min() > -0.2 * s, f"a particle is inside tool {i}"
    # Something was actually poured: some water left the cup.
    assert world.particles_inside(i_cup).sum() < n0


def test_incompressibility_and_flat_surface(world):
    """Water settled in a box: mean density of the interior (particles at least h from every
    wall and from the surface) within 1.5% of rest density (the issue's bound; 4 iterations leave a
    small residual compression), and a free surface flat within 2 spacings (max - min of the
    highest particle in each spacing-sized column)."""
    s = world.cfg.spacing
    h = world.cfg.kernel_radius
    _, n = settled_tank(world, inner=0.16, layers=12, steps=200)
    x = world.particle_positions()
    rho = world.particle_densities()
    top = x[:, 1].max()
    interior = ((np.abs(x[:, 0]) < 0.08 - h) & (np.abs(x[:, 2]) < 0.08 - h)
                & (x[:, 1] > 0.02 + h) & (x[:, 1] < top - h))
    assert interior.sum() > 50
    assert abs(rho[interior].mean() - 1.0) < 0.015, rho[interior].mean()
    assert np.abs(world.particle_velocities()).max() < 0.2  # at rest, not merely momentarily dense
    cols = {}
    for key, y in zip(map(tuple, np.floor(x[:, [0, 2]] / s).astype(int)), x[:, 1]):
        cols[key] = max(cols.get(key, -1.0), y)
    heights = np.array(list(cols.values()))
    assert heights.max() - heights.min() < 2 * s, (heights.min(), heights.max())


def test_no_leak_when_shaken_at_action_bounds(world):
    """A full cup moved at PourWater's bounds (0.01 m and 0.015 rad per inner step) for 100 env
    steps of 8 inner steps, tilted at most 0.24 rad so it never pours: no particle crosses a wall.
    A particle counts as crossed when it is outside the cup's inner column (local |x|, |z| >
    inner/2 + 0.1 spacing, or below the inner floor by 0.1 spacing; the projection keeps particles
    0.5 spacing inside) without having gone over the rim first: 1 m/s reversals slosh water up to
    v^2/2g ~ 0.2 m, and water thrown over the rim is spilled, not leaked. At PourWater's friction
    against its cups (its task config's sim.friction_rate)."""
    from tasks import task_config

    world = World(world.cfg.replace(friction_rate=task_config("PourWater-3D")["sim"]["friction_rate"]))
    s = world.cfg.spacing
    cup = BoxContainer(0.14, 0.14, 0.40, 0.025)
    i = world.add_tool(cup, make_pose(position=(0.4, 0.05, 0.0)))
    n = world.add_fluid_block((0.33, 0.075, -0.07), (0.47, 0.075 + 8 * s + 1e-6, 0.07))
    for _ in range(60):  # settle
        world.step()
    pose = world.tool_pose(i)
    went_over_rim = np.zeros(n, bool)
    leaked = np.zeros(n, bool)
    for env_step in range(100):
        sign = 1.0 if (env_step // 4) % 2 == 0 else -1.0
        tilt = 0.015 if (env_step // 2) % 4 in (0, 3) else -0.015
        delta = np.array([0.01 * sign, 0.01 * (1 if env_step % 2 == 0 else -1), 0.0, 0.0, 0.0, tilt])
        for _ in range(8):
            pose = apply_delta(pose, cup.pivot_local, delta)
            world.set_tool_pose(i, pose)
            world.step()
            local = transform_points(invert_pose(pose), world.particle_positions())
            went_over_rim |= local[:, 1] > cup.height - 0.5 * s
            outside = ((np.abs(local[:, 0]) > cup.inner_x / 2 + 0.1 * s)
                       | (np.abs(local[:, 2]) > cup.inner_z / 2 + 0.1 * s) | (local[:, 1] < cup.wall - 0.1 * s))
            leaked |= outside & ~went_over_rim
    assert not leaked.any(), f"{leaked.sum()} particles crossed a wall"
    assert world.num_particles == n
    assert went_over_rim.sum() < n / 2  # the cup kept most of its water


def _submerged_fraction(world, n, center, radius, tank_inner, floor):
    """Submerged volume fraction against the level the water's volume fills: N particles at the
    measured mean density (each of volume 1/rest_density) spread over the tank's inner area, plus
    the ball's submerged volume (solved by fixed point)."""
    rho = float(world.particle_densities().mean())
    water_volume = n / (world.derived.rest_density * rho)
    area = tank_inner ** 2
    level = floor + water_volume / area
    for _ in range(50):
        d = float(np.clip(level - (center[1] - radius), 0, 2 * radius))
        sub = math.pi * d * d * (3 * radius - d) / 3
        level = floor + (water_volume + sub) / area
    return sub / (4.0 / 3.0 * math.pi * radius ** 3)


@pytest.mark.parametrize("ratio", [0.3, 0.5, 0.8])
def test_ball_floats_at_archimedes_depth(world, ratio):
    """A ball (radius 0.03 m) of density ratio rho comes to rest with a submerged volume fraction
    within 0.1 of rho (the issue's bound; the fluid's surface is only defined to about a particle
    spacing, which is 0.3 of this ball's diameter), its speed below 0.05 m/s (settled, not passing
    through the floating depth)."""
    radius = 0.03
    _, n = settled_tank(world, inner=0.25, layers=7, steps=0, ball=(radius, ratio, (0.0, 0.22, 0.0)))
    for _ in range(300):
        world.step()
    fracs = []
    for _ in range(10):
        for _ in range(10):
            world.step()
        fracs.append(_submerged_fraction(world, n, world.ball_position(), radius, 0.25, 0.02))
    assert np.linalg.norm(world.ball_velocity()) < 0.05  # at rest: the speed, not a mean of signed components
    assert abs(np.mean(fracs) - ratio) < 0.1, (ratio, np.mean(fracs))


def test_heavy_ball_sinks(world):
    """A ball of density ratio 2 ends on the tank floor (within 0.1 spacing of touching)."""
    radius = 0.03
    settled_tank(world, inner=0.25, layers=7, steps=0, ball=(radius, 2.0, (0.0, 0.22, 0.0)))
    for _ in range(250):
        world.step()
    assert world.ball_position()[1] - radius - 0.02 < 0.1 * world.cfg.spacing


def _scripted_run(world, steps=60):
    world.clear()
    cup = BoxContainer(0.1, 0.1, 0.25, 0.02)
    i = world.add_tool(cup, make_pose(position=(0.0, 0.0, 0.0)))
    world.add_fluid_block((-0.05, 0.02, -0.05), (0.05, 0.15, 0.05), jitter=0.1, rng=np.random.default_rng(7))
    world.add_ball(0.025, 0.5, (0.0, 0.2, 0.0))
    pose = world.tool_pose(i)
    for step in range(steps):
        pose = apply_delta(pose, cup.pivot_local, [0.002, 0.001, 0.0, 0.0, 0.0, -0.004])
        world.set_tool_pose(i, pose)
        world.step()
    return world.particle_positions().copy(), world.particle_velocities().copy(), world.ball_position()


def test_determinism_bit_identical(world):
    """Two runs of one scene (moving cup, water, ball) are bit-identical on the CPU."""
    a = _scripted_run(world)
    b = _scripted_run(world)
    for u, v in zip(a, b):
        assert np.array_equal(u, v)


def test_serial_substeps_match_parallel_ones(world):
    """Small scenes run a substep's loops on one thread (SimConfig.serial_max_particles). LLVM
    compiles the serial and the parallel loop forms separately (with fast math), so the two agree
    to float rounding, not bit for bit: after one inner step of the scripted scene (175
    particles, a ball) positions within 1.2e-7 m (eight float32 spacings at 0.14 m, the scene's
    largest height) and velocities within 2.4e-5 m/s (that difference over a 0.005 s substep); each
    form is itself deterministic. Measured: up to 3e-8 m with AVX2's 8-float vectors (Zen 3), 6e-8 m
    and 1.2e-5 m/s with AVX-512's 16 (AMD EPYC with AVX-512): the wider the vector, the more
    the two forms' sums are reordered."""
    cfg = world.cfg
    runs = {}
    try:
        for name, limit in (("serial", 100_000), ("parallel", 0)):
            world.cfg = cfg.replace(serial_max_particles=limit)
            runs[name] = [_scripted_run(world, steps=1) for _ in range(2)]
    finally:
        world.cfg = cfg
    assert world.num_particles > 100
    for name, (first, again) in runs.items():
        assert all(np.array_equal(u, v) for u, v in zip(first, again)), name
    (pos_s, vel_s, ball_s), (pos_p, vel_p, ball_p) = runs["serial"][0], runs["parallel"][0]
    assert np.abs(pos_s - pos_p).max() <= 1.2e-7
    assert np.abs(vel_s - vel_p).max() <= 2.4e-5
    assert np.abs(ball_s - ball_p).max() <= 1e-8


def _launchers(world):
    s = world.solver
    return [s._predict_and_find_neighbours, s._solver_iteration, s._vorticity_and_xsph_viscosity, s._sort_particles,
            s.shapes._upload_poses_fast]


def test_fast_launch_path_is_exact(world):
    """On the CPU the kernels of every substep go through fluidsim.launch's short path; Taichi's own
    call runs the same compiled kernels on the same arguments, so a scene (moving cup, water, ball,
    storage re-sorted every 4 steps) run either way is bit-identical."""
    if not fast_launch_enabled():
        pytest.skip("FLUIDSIM_FAST_LAUNCH=0")
    assert all(k.fast for k in _launchers(world))
    fast = _scripted_run(world, steps=20)
    for k in _launchers(world):
        k.fast = False
    try:
        usual = _scripted_run(world, steps=20)
    finally:
        for k in _launchers(world):
            k.fast = True
    for u, v in zip(fast, usual):
        assert np.array_equal(u, v)


_BAD_LAUNCHES = {
    # case: (a launch with bad arguments, given the world; the error; its message)
    "float_for_int": (lambda w: w.solver._solver_iteration(w.num_particles, 0.5, 0, 0.005, w.cfg.scorr_n, True),
                      TypeError, "solver_iteration: argument 1 must be an integer"),
    "str_for_float": (lambda w: w.solver._solver_iteration(w.num_particles, 0, 0, "0.005", w.cfg.scorr_n, True),
                      TypeError, "solver_iteration: argument 3 must be a number"),
    "too_few_arguments": (lambda w: w.solver._solver_iteration(w.num_particles, 0, 0, 0.005),
                          TypeError, "solver_iteration: takes 6 arguments, got 4"),
    "float64_array": (lambda w: w.solver.shapes._upload_poses_fast(np.zeros((2, w.cfg.max_tools, 4, 4))),
                      TypeError, "_upload_poses: argument 0 must be float32"),
    "wrong_ndim": (lambda w: w.solver.shapes._upload_poses_fast(np.zeros((2, 4, 4), np.float32)),
                   ValueError, "must have 4 dimensions"),
    "strided_array": (lambda w: w.solver.shapes._upload_poses_fast(
        np.zeros((2, w.cfg.max_tools, 4, 8), np.float32)[..., ::2]), TypeError, "C-contiguous"),
}


@pytest.mark.parametrize("case", list(_BAD_LAUNCHES))
def test_fast_launch_checks_its_arguments(world, case):
    """The short path checks what Taichi's call would: a wrong type or array layout raises a named
    error instead of reaching the kernel."""
    if not fast_launch_enabled():
        pytest.skip("FLUIDSIM_FAST_LAUNCH=0")
    _scripted_run(world, steps=1)  # every launcher has its compiled kernel
    launch, error, message = _BAD_LAUNCHES[case]
    with pytest.raises(error, match=message):
        launch(world)


def test_skipping_far_tools_is_exact(world):
    """The solver skips, per particle and tool, the tool SDFs of particles provably out of their
    reach (Lipschitz distance bounds: from the predicted position for every stage, and from
    calculate_lambda's distances for the correction's collisions); that changes no bit of the
    result (a moving, tilting cup of ~700 particles and a mesh paddle moving in its water)."""
    import trimesh

    from fluidsim import MeshSDF

    boundary = world.solver.boundary
    paddle = MeshSDF(trimesh.creation.box(extents=(0.04, 0.12, 0.04)), resolution=24, name="paddle")

    def run():
        world.clear()
        cup = BoxContainer(0.2, 0.2, 0.3, 0.02)
        i = world.add_tool(cup, make_pose())
        j = world.add_tool(paddle, make_pose(position=(0.05, 0.14, 0.0)))
        world.add_fluid_block((-0.1, 0.02, -0.1), (0.1, 0.13, 0.1))
        pose, paddle_pose = world.tool_pose(i), world.tool_pose(j)
        for _ in range(10):
            pose = apply_delta(pose, cup.pivot_local, [0.004, 0.002, 0.0, 0.0, 0.0, 0.01])
            paddle_pose = apply_delta(paddle_pose, paddle.pivot_local, [-0.004, -0.003, 0.0, 0.0, 0.02, 0.0])
            world.set_tool_pose(i, pose)
            world.set_tool_pose(j, paddle_pose)
            world.step()
        n = world.num_particles
        slack = boundary.sdf_slack.to_numpy()[:n, :2]
        gap = boundary.tool_gap.to_numpy()[:n]
        return world.particle_positions().copy(), world.particle_velocities().copy(), slack, gap

    x_fast, v_fast, slack, gap = run()
    far = slack > 0
    assert far.all(axis=1).mean() > 0.06       # both tools skipped for a share of the particles (0.12)
    assert (far[:, 1] & ~far[:, 0]).mean() > 0.25  # the paddle skipped beside the cup's walls (0.48)
    near_but_clear = ~far.all(axis=1) & (gap > 2 * world.solver.k["clearance"][None]) & (gap < 1e3)
    assert near_but_clear.mean() > 0.04         # and the correction's skip for others (0.08)
    boundary.skip_far_tools[None] = 0
    try:
        x_full, v_full, _, _ = run()
    finally:
        boundary.skip_far_tools[None] = 1
    assert np.array_equal(x_fast, x_full) and np.array_equal(v_fast, v_full)


def test_a_rising_tool_lifts_the_ball(world):
    """A kinematic solid box moving up under a resting ball carries it: the ball ends on the box's
    top face (within 0.2 spacing: contact keeps the sphere exactly out of the SDF, and the last
    substep's gravity sinks it by at most g dt^2 ~ 0.25 mm) and has risen with it."""
    from fluidsim import Box

    world.clear()
    s = world.cfg.spacing
    i = world.add_tool(Box((0.06, 0.01, 0.06)), make_pose(position=(0.0, 0.01, 0.0)))
    world.add_ball(0.03, 0.5, (0.0, 0.05, 0.0))
    for _ in range(20):
        world.step()
    for k in range(50):  # 5 mm per inner step: 0.25 m up
        world.set_tool_pose(i, make_pose(position=(0.0, 0.01 + 0.005 * (k + 1), 0.0)))
        world.step()
    top = world.tool_pose(i)[1, 3] + 0.01
    assert abs(world.ball_position()[1] - 0.03 - top) < 0.2 * s
    assert world.ball_position()[1] > 0.25


def test_cohesion_pulls_a_sparse_blob_together():
    """Without gravity, a blob of particles spaced 1.2 x rest spacing stays put without cohesion
    (the unilateral density constraint never pulls) and contracts with it: the mean distance to
    the blob's centre shrinks by more than 2% within 0.3 s."""
    def spread(cohesion):
        w = World(gravity=(0.0, 0.0, 0.0), cohesion=cohesion, vorticity_epsilon=0.0)
        s = w.cfg.spacing
        w.add_fluid_block((0.0, 0.3, 0.0), (0.12, 0.42, 0.12), spacing=1.2 * s)
        x0 = w.particle_positions()
        for _ in range(30):
            w.step()
        x = w.particle_positions()
        return (np.linalg.norm(x - x.mean(0), axis=1).mean() / np.linalg.norm(x0 - x0.mean(0), axis=1).mean())

    assert abs(spread(0.0) - 1.0) < 0.01
    assert spread(2000.0) < 0.98


def test_padded_neighbour_lists_change_only_rounding(world):
    """Lists padded with the sentinel (the CPU default, for vectorised loops) against unpadded
    lists: the sentinel's terms are exactly zero, so only the summation order differs. After 10
    inner steps of a moving cup with a ball that rounding (measured 9e-7 m at most) is held to
    1e-5 m. Later, discontinuous terms (the friction band's edge) amplify it chaotically, to
    ~1 mm by step 20, as any reordering of the sums would; so the comparison stops at 10."""
    grid, solver = world.solver.grid, world.solver
    assert grid.pad_width[None] == CPU_PAD_WIDTH and grid.list_capacity % MAX_PAD_WIDTH == 0
    padded = _scripted_run(world, steps=10)
    counts = grid.count.to_numpy()[:world.num_particles]
    assert np.all(counts % CPU_PAD_WIDTH == 0) and counts.max() <= grid.list_capacity
    grid.set_pad_width(1)
    try:
        plain = _scripted_run(world, steps=10)
    finally:
        grid.set_pad_width(CPU_PAD_WIDTH)
    assert np.abs(padded[0] - plain[0]).max() < 1e-5
    assert np.abs(padded[2] - plain[2]).max() < 1e-5
    # the sentinel slot is untouched by the steps: far away, at rest, lambda 0
    k = solver.sentinel
    assert solver.x[k][0] > 1e3 and solver.pred[0, k][0] > 1e3 and solver.pred[1, k][0] > 1e3
    assert solver.lam[k] == 0 and solver.v[k].norm() == 0 and solver.omega_norm[k] == 0


@pytest.mark.parametrize("n", list(range(1, 16)))
def test_scorr_power_unrolled_at_compile_time(world, n):
    """s_corr's (W / W(dq))^n with n compiled in (pbf.static_power) equals base ** n for every
    exponent SimConfig allows, within float32 rounding of n - 1 products (1e-6 relative per product)."""
    import taichi as ti

    from fluidsim.pbf import static_power

    @ti.kernel
    def power(base: ti.types.ndarray(dtype=ti.f32, ndim=1), out: ti.types.ndarray(dtype=ti.f32, ndim=1),
              exponent: ti.template()):
        for i in range(base.shape[0]):
            out[i] = static_power(base[i], exponent)

    base = np.linspace(0.0, 1.6, 33, dtype=np.float32)
    out = np.zeros_like(base)
    power(base, out, n)
    np.testing.assert_allclose(out, base.astype(np.float64) ** n, rtol=1e-6 * n, atol=1e-30)


@pytest.mark.parametrize("substeps", [2, 4])
def test_tool_friction_is_a_rate_per_second(substeps):
    """SimConfig.friction_rate is per unit time: a lone particle sliding at 0.1 m/s along a flat
    tool (a slab 0.02 m thick, raised off the floor so that only the tool touches it) slows as
    exp(-rate t) at any substep count (to 1%: a lone particle feels no density constraint, so the
    contact's friction is all that acts along the slab). With the default rate, 0 (free slip), it
    keeps its speed to 1e-4 m/s."""
    from fluidsim import Box, SimConfig

    for rate in (10.0, SimConfig().friction_rate):
        w = World(SimConfig(substeps=substeps, friction_rate=rate, max_particles=64))
        w.add_tool(Box((0.3, 0.01, 0.3)), make_pose(position=(0.0, 0.2, 0.0)))
        y = 0.21 + w.cfg.collision_distance
        w.add_particles([[-0.1, y, 0.0]], [[0.1, 0.0, 0.0]])
        steps = 20
        for _ in range(steps):
            w.step()
        v = w.particle_velocities()[0]
        expected = 0.1 * math.exp(-rate * steps * w.cfg.dt)
        assert abs(v[0] - expected) < (1e-2 * expected if rate else 1e-4), (substeps, rate, v)
        assert abs(v[1]) < 1e-3 and abs(v[2]) < 1e-6, v   # resting on the slab, not bouncing
