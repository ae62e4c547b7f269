"""Position Based Fluids (Macklin and Mueller 2013): the solver's stages, named after Algorithm 1.

One substep (`PBFSolver.substep`), stage by stage:

1. `apply_forces_and_predict`: v += dt g, x* = x + dt v, collision response at x*.
2. `find_neighbours`: each particle's list of neighbours within h at x* (`fluidsim.neighbors`).
   With SimConfig.warm_start, `apply_warm_start` then moves x* by a fraction of the last
   substep's accumulated density multipliers (not in Macklin and Mueller).
3. `iterations` times (`solver_iteration`): `calculate_lambda`, then `apply_delta_p_and_collide`
   (delta p with the s_corr tensile-instability term, collision response, x* += delta p).
4. `update_velocity_and_position` (tool friction, v = (x* - x) / dt, x = x*), in the last
   iteration's loop.
5. `vorticity_and_xsph_viscosity`: `compute_vorticity_and_xsph` (omega and the XSPH-smoothed
   velocity), then `apply_confinement_and_cohesion`.

The solver works with number density (1/m^3): C_i = rho_i/rho0 - 1. Solids enter as ghost fluid
(`fluidsim.boundary`). Particle count n is a kernel argument, never a compile-time constant. All
sums run over a particle's own neighbour list in a fixed order, so results are bit-reproducible on
one backend.

Every neighbour loop computes its pair terms (`kernel_pair`) from positions rather than reading a
stored per-pair cache: with no stores in the loop and no branches, LLVM vectorises it, and the lists
are padded with a sentinel so that the vector code runs (see `fluidsim.neighbors`).
"""

import math

import numpy as np
import taichi as ti

from .backend import initialized_arch, serial_short_loops
from .ball import FloatingBall
from .boundary import Boundary
from .config import SimConfig
from .launch import FastKernel
from .neighbors import CPU_PAD_WIDTH, NeighborGrid
from .sdf import ShapeTable, cross, dot, length, vec3
from .wcsph import WCSPHStages

SCORR_N_BITS = 4
"""s_corr exponents up to 2**SCORR_N_BITS - 1 (SimConfig checks it)."""


@ti.func
def static_power(base, n: ti.template()):
    """base ** n for a compile-time integer 1 <= n < 2**SCORR_N_BITS, by binary exponentiation
    unrolled at compile time (n = 4: two products)."""
    power = 1.0
    for bit in ti.static(range(SCORR_N_BITS)):
        if ti.static((n >> bit) & 1):
            power *= base
        if ti.static(n >> (bit + 1)):
            base *= base
    return power


@ti.data_oriented
class PBFSolver:
    """The particle state (fields sized by SimConfig's capacities) and the substep's kernels; the
    World drives it (`fluidsim.world`)."""

    def __init__(self, cfg: SimConfig) -> None:
        n_max = cfg.max_particles
        self.shapes = ShapeTable(cfg.max_tools, cfg.mesh_voxels)
        self.ball = FloatingBall(n_max, self.shapes, cfg.domain_lo, cfg.domain_hi)
        # Slot n_max is the sentinel that pads the neighbour lists: it sits far outside the world
        # at rest, with lambda 0, so every kernel term it enters is exactly zero.
        self.sentinel = n_max
        self.serial_short = serial_short_loops()
        self.grid = NeighborGrid(n_max, cfg.max_neighbors, cfg.domain_lo, cfg.domain_hi, cfg.kernel_radius,
                                 cfg.cells_per_kernel_radius, sentinel=self.sentinel)
        self.grid.set_pad_width(CPU_PAD_WIDTH if initialized_arch() == "cpu" else 1)
        slots = n_max + 1
        self.x = ti.Vector.field(3, ti.f32, shape=slots)       # positions at substep start
        # Particles are kept in grid-cell order for memory locality (`sort_particles`); order[slot]
        # is the particle's stable id, the index the World's API reports it under.
        self.order = ti.field(ti.i32, shape=n_max)
        self.order_scratch = ti.field(ti.i32, shape=n_max)
        # Predicted positions, two buffers (row 0 and 1) swapped between solver iterations by a
        # runtime index, so each stage compiles once.
        self.pred = ti.Vector.field(3, ti.f32, shape=(2, slots))
        self.v = ti.Vector.field(3, ti.f32, shape=slots)
        self.v_new = ti.Vector.field(3, ti.f32, shape=n_max)
        self.lam = ti.field(ti.f32, shape=slots)
        self.lam_total = ti.field(ti.f32, shape=slots)          # accumulated multiplier (warm_start)
        self.density = ti.field(ti.f32, shape=n_max)           # number density, last iteration
        self.omega = ti.Vector.field(3, ti.f32, shape=slots)
        self.omega_norm = ti.field(ti.f32, shape=slots)        # |omega|, gathered by the confinement
        self._far = np.asarray(cfg.domain_hi, np.float32) + 1e4   # m; v, lambda and omega stay 0 there
        # Gradient of the solid-boundary density at each particle (all solids; the ball's share).
        self.boundary_grad = ti.Vector.field(3, ti.f32, shape=n_max)
        self.boundary_grad_ball = ti.Vector.field(3, ti.f32, shape=n_max)
        self.capacity = n_max
        # Runtime scalars (0-d fields): a new config changes values, not the compiled kernels (but
        # for SimConfig.scorr_n, a compile-time exponent).
        self.k = {name: ti.field(ti.f32, shape=()) for name in self.CONSTANTS}
        self.boundary = Boundary(n_max, self.shapes, self.ball, self.k, cfg.domain_lo, cfg.domain_hi)
        self.configure(cfg)
        # The kernels of every substep, through the short launch path on the CPU (fluidsim.launch).
        cpu = initialized_arch() == "cpu"
        self._predict_and_find_neighbours = FastKernel(self.predict_and_find_neighbours, cpu)
        self._apply_warm_start = FastKernel(self.apply_warm_start, cpu)
        self._solver_iteration = FastKernel(self.solver_iteration, cpu)
        self._vorticity_and_xsph_viscosity = FastKernel(self.vorticity_and_xsph_viscosity, cpu)
        self._sort_particles = FastKernel(self.sort_particles, cpu)
        self.wcsph = WCSPHStages(self)  # SimConfig.solver = "wcsph": the same fields, its own stages
        # One attribute for `substep`: every attribute read on a data-oriented object goes through
        # Taichi's __getattribute__, a Python call per read.
        self._substep_kernels = (self._predict_and_find_neighbours, self._apply_warm_start,
                                 self._solver_iteration, self._vorticity_and_xsph_viscosity)

    CONSTANTS = ("h", "rest_density", "epsilon", "scorr_k", "scorr_w_dq", "clearance", "friction",
                 "restitution", "xsph", "vorticity", "cohesion", "spacing", "unilateral", "poly6", "spiky",
                 "boundary_scale", "overrelaxation", "warm_start", "spiky_density", "rest_density_spiky",
                 "spiky_planes", "sound_speed2", "viscosity_alpha_c", "bulk_viscosity")
    """The runtime constants in `self.k` (0-d f32 fields), in the order `_write_constants` takes."""

    @ti.kernel
    def _write_constants(self, values: ti.types.ndarray(dtype=ti.f32, ndim=1),
                         far: ti.types.ndarray(dtype=ti.f32, ndim=1)):
        """All runtime constants and the sentinel's parking place in one kernel (from Python, the
        first write to each 0-d field would compile an accessor of its own in a new process)."""
        for t in ti.static(range(len(self.CONSTANTS))):
            self.k[self.CONSTANTS[t]][None] = values[t]
        p = vec3(far[0], far[1], far[2])
        self.x[self.sentinel] = p
        for row in ti.static(range(2)):
            self.pred[row, self.sentinel] = p
        self.boundary.skip_far_tools[None] = 1

    def configure(self, cfg: SimConfig) -> None:
        d = cfg.derived()
        h = d.kernel_radius
        values = dict(h=h, rest_density=d.rest_density, epsilon=d.epsilon, scorr_k=d.scorr_strength,
                      scorr_w_dq=d.scorr_w_dq, clearance=cfg.collision_distance,
                      friction=1.0 - math.exp(-cfg.friction_rate * cfg.substep_dt),  # per substep
                      restitution=cfg.restitution, xsph=cfg.xsph_viscosity,
                      vorticity=cfg.vorticity_epsilon, cohesion=cfg.cohesion, spacing=cfg.spacing,
                      unilateral=float(cfg.unilateral_density), poly6=315.0 / (64.0 * math.pi * h ** 9),
                      spiky=-45.0 / (math.pi * h ** 6), boundary_scale=d.boundary_scale,
                      overrelaxation=cfg.overrelaxation, warm_start=cfg.warm_start,
                      spiky_density=15.0 / (math.pi * h ** 6), rest_density_spiky=d.rest_density_spiky,
                      spiky_planes=d.spiky_planes, sound_speed2=cfg.sound_speed ** 2,
                      viscosity_alpha_c=cfg.artificial_viscosity * cfg.sound_speed,
                      bulk_viscosity=cfg.bulk_viscosity)
        assert set(values) == set(self.CONSTANTS)
        self._write_constants(np.array([values[name] for name in self.CONSTANTS], np.float32), self._far)

    # --- SPH kernels ---------------------------------------------------------------------------
    @ti.func
    def kernel_constants(self):
        """h (m), h^2 and the poly6 and spiky normalisations that kernel_pair takes."""
        h = self.k["h"][None]
        return h, h * h, self.k["poly6"][None], self.k["spiky"][None]

    @ti.func
    def kernel_pair(self, r, h, h2, c6, cs):
        """Poly6 W(r) (1/m^3) and spiky grad W(r) (1/m^4) for an offset r = p_i - p_j (m), exactly
        zero beyond h. Branch-free, so the neighbour loops that call it vectorise."""
        r2 = dot(r, r)
        t = ti.max(h2 - r2, 0.0)
        inv_r = ti.rsqrt(ti.max(r2, 1e-18))
        u = ti.max(h - r2 * inv_r, 0.0)
        return c6 * t * t * t, (cs * u * u * inv_r) * r

    # --- the stages of one substep, in Algorithm 1's order -----------------------------------------
    @ti.func
    def apply_forces_and_predict(self, n: ti.i32, dt: ti.f32, gx: ti.f32, gy: ti.f32, gz: ti.f32,
                                 serial: ti.template()):
        """v_i += dt g; x*_i = x_i + dt v_i, with collision response (`Boundary.project`, which also
        records the far-tool bound the later stages use) into pred row 0."""
        ti.loop_config(serialize=serial)
        for i in range(n):
            v = self.v[i] + dt * vec3(gx, gy, gz)
            self.v[i] = v
            self.pred[0, i] = self.boundary.project(i, self.x[i] + dt * v, True)

    @ti.func
    def find_neighbours(self, n: ti.i32, h: ti.f32, serial: ti.template()):
        """Each particle's list of the particles within h of it at x* (pred row 0)."""
        self.grid.build_lists(self.pred, n, h, serial)

    @ti.func
    def calculate_lambda(self, n: ti.i32, src: ti.i32, serial: ti.template()):
        """lambda_i = -C_i / (sum_k |grad_k C_i|^2 + eps)  (Macklin and Mueller, Eqs. 1-11), the
        density including the solids' ghost fluid (`Boundary.density`), at pred row `src`."""
        h, h2, c6, cs = self.kernel_constants()
        rho0 = self.k["rest_density"][None]
        eps = self.k["epsilon"][None]
        unilateral = self.k["unilateral"][None]
        omega = self.k["overrelaxation"][None]
        accumulate = self.k["warm_start"][None] > 0.0
        ti.loop_config(serialize=serial)
        for i in range(n):
            pi = self.pred[src, i]
            rho = c6 * h2 * h2 * h2  # self contribution W(0)
            grad_i = vec3(0.0, 0.0, 0.0)
            sum_sq = 0.0
            for s in range(self.grid.length(i)):
                w, g = self.kernel_pair(pi - self.pred[src, self.grid.ids[i, s]], h, h2, c6, cs)
                rho += w
                grad_i += g
                sum_sq += dot(g, g)
            rho_b, grad_b, grad_ball = self.boundary.density(i, pi, False)
            rho += rho_b
            grad_i += grad_b  # ghosts do not move: they add to grad_i only
            self.boundary_grad[i] = grad_b
            self.boundary_grad_ball[i] = grad_ball
            c = rho / rho0 - 1.0
            if unilateral > 0.5:
                c = ti.max(c, 0.0)
            self.density[i] = rho
            d_lam = -c * rho0 * rho0 / (sum_sq + dot(grad_i, grad_i) + eps * rho0 * rho0)
            if accumulate:  # warm start: the multiplier as applied, summed over the substep
                self.lam_total[i] += omega * d_lam
            self.lam[i] = d_lam

    @ti.func
    def corrected_position(self, i, src: ti.i32, lam_i, grad_b, grad_ball, scale, sk, inv_w_dq, h, h2, c6, cs,
                           scorr_n: ti.template()):
        """x*_i + dp_i from pred row `src`, with collision response (`Boundary.project`):
        dp_i = scale (sum_j (lambda_i + lambda_j + s_corr) grad W_ij + lambda_i grad_b), where the
        ghost fluid mirrors the particle (lambda_ghost = lambda_i, gradient grad_b) and
        s_corr = -sk (W / W(dq))^scorr_n (scorr_n = 0: none). The floating ball takes the ghost
        term's reaction, at the same scale. The per-substep constants come in as arguments, read
        once outside the particle loop."""
        pi = self.pred[src, i]
        dp = vec3(0.0, 0.0, 0.0)
        for s in range(self.grid.length(i)):
            j = self.grid.ids[i, s]
            w, g = self.kernel_pair(pi - self.pred[src, j], h, h2, c6, cs)
            coefficient = lam_i + self.lam[j]
            if ti.static(scorr_n > 0):
                coefficient -= sk * static_power(w * inv_w_dq, scorr_n)
            dp += coefficient * g
        dp += lam_i * grad_b
        if self.ball.active[None]:
            self.ball.push[i] += (lam_i * scale) * grad_ball
        step = dp * scale
        return self.boundary.project(i, pi + step, False, length(step))

    @ti.func
    def apply_delta_p_and_collide(self, n: ti.i32, src: ti.i32, last: ti.i32, dt: ti.f32,
                                  scorr_n: ti.template(), serial: ti.template()):
        """dp_i = omega/rho0 sum_j (lambda_i + lambda_j + s_corr) grad W_ij (Eqs. 13-14, with the
        over-relaxation omega = SimConfig.overrelaxation) and collision response
        (`corrected_position`), x*_i += dp_i from pred row `src` into row 1 - src. In the
        `last` iteration also `update_velocity_and_position` (it needs the particle's own position
        only, so it shares this loop instead of a parallel pass of its own: one thread-pool dispatch
        less).

        The pair terms are recomputed from the same positions calculate_lambda saw (cheaper,
        vectorised, than storing and reloading them)."""
        h, h2, c6, cs = self.kernel_constants()
        rho0 = self.k["rest_density"][None]
        sk, inv_w_dq = self.k["scorr_k"][None], 1.0 / self.k["scorr_w_dq"][None]
        scale = self.k["overrelaxation"][None] / rho0
        ti.loop_config(serialize=serial)
        for i in range(n):
            p = self.corrected_position(i, src, self.lam[i], self.boundary_grad[i], self.boundary_grad_ball[i],
                                        scale, sk, inv_w_dq, h, h2, c6, cs, scorr_n)
            self.pred[1 - src, i] = p
            if last:
                self.update_velocity_and_position(i, p, dt)

    @ti.kernel
    def apply_warm_start(self, n: ti.i32, serial: ti.template()):
        """Warm start: x*_i += 1/rho0 sum_j (L_i + L_j) grad W_ij (+ the ghosts' term and the ball's
        reaction, `corrected_position` without s_corr) with L = beta x the multipliers the last
        substep accumulated (lam_total: its iterations' over-relaxed lambdas, the pressure that
        held the water up), from pred row 0 into row 1. lam_total then holds L for this substep's
        iterations to add to, so they correct only what changed since."""
        h, h2, c6, cs = self.kernel_constants()
        beta = self.k["warm_start"][None]
        inv_rho0 = 1.0 / self.k["rest_density"][None]
        ti.loop_config(serialize=serial)
        for i in range(n):
            carried = beta * self.lam_total[i]
            self.lam[i] = carried
            self.lam_total[i] = carried
        ti.loop_config(serialize=serial)
        for i in range(n):
            rho_b, grad_b, grad_ball = self.boundary.density(i, self.pred[0, i], False)
            self.pred[1, i] = self.corrected_position(i, 0, self.lam[i], grad_b, grad_ball, inv_rho0, 0.0, 1.0,
                                                      h, h2, c6, cs, 0)

    @ti.func
    def update_velocity_and_position(self, i, p, dt):
        """Friction and restitution against tools at particle i's final position p
        (`Boundary.tool_friction`), then v_i = (x*_i - x_i) / dt and x_i = x*_i. (Algorithm 1 sets
        x_i = x*_i after the vorticity and viscosity stage; here it is set before, so that stage's
        cohesion term reads the new positions; its other terms read pred and v.)"""
        x = self.x[i]
        p = self.boundary.tool_friction(i, x, p)
        self.v[i] = (p - x) / dt
        self.x[i] = p

    @ti.func
    def compute_vorticity_and_xsph(self, n: ti.i32, last: ti.i32, serial: ti.template()):
        """omega_i = sum_j (v_j - v_i) x grad_{p_j} W_ij / rho0 (1/s), and the XSPH-smoothed velocity
        v_i + c sum_j (v_j - v_i) W_ij / rho0 into v_new (the same pair terms and neighbour
        velocities: `apply_confinement_and_cohesion` then needs no velocity of a neighbour). Pair
        terms at the positions of the last density iteration (pred row `last`)."""
        h, h2, c6, cs = self.kernel_constants()
        rho0 = self.k["rest_density"][None]
        c_visc = self.k["xsph"][None]
        ti.loop_config(serialize=serial)
        for i in range(n):
            pi = self.pred[last, i]
            vi = self.v[i]
            w = vec3(0.0, 0.0, 0.0)
            dv = vec3(0.0, 0.0, 0.0)
            for s in range(self.grid.length(i)):
                j = self.grid.ids[i, s]
                wij, g = self.kernel_pair(pi - self.pred[last, j], h, h2, c6, cs)
                rel = self.v[j] - vi
                # grad_{p_j} W_ij = -grad W(r_ij)
                w -= cross(rel, g)
                dv += rel * wij
            self.omega[i] = w / rho0
            self.omega_norm[i] = length(self.omega[i])
            self.v_new[i] = vi + (c_visc / rho0) * dv  # 1/rho0 once, not per pair

    @ti.func
    def confinement_and_cohesion_sums(self, i, last, h, h2, c6, cs, with_cohesion: ti.template()):
        """Over i's neighbours: eta = sum_j |omega_j| grad W_ij (the confinement's location vector)
        and the cohesion pull (zero unless `with_cohesion`). Branch-free, so the loop vectorises."""
        rho0, spacing = self.k["rest_density"][None], self.k["spacing"][None]
        pi, xi = self.pred[last, i], self.x[i]
        eta = vec3(0.0, 0.0, 0.0)
        pull = vec3(0.0, 0.0, 0.0)
        for s in range(self.grid.length(i)):
            j = self.grid.ids[i, s]
            w, g = self.kernel_pair(pi - self.pred[last, j], h, h2, c6, cs)
            eta += self.omega_norm[j] * g
            if ti.static(with_cohesion):
                r = xi - self.x[j]
                dist = length(r)
                inv = ti.select(dist > 1e-9, 1.0 / ti.max(dist, 1e-9), 0.0)
                pull -= ((dist - spacing) * inv * (w / rho0)) * r
        return eta, pull

    @ti.func
    def apply_confinement_and_cohesion(self, n: ti.i32, last: ti.i32, dt: ti.f32, cohesive: ti.template(),
                                       serial: ti.template()):
        """Vorticity confinement dt eps (N x omega_i), N = eta / |eta| (Eqs. 15-16), and, when
        `cohesive`, cohesion added to v_new (which holds the XSPH velocity, see
        compute_vorticity_and_xsph), then v <- v_new.

        Pair weights at the positions of the last density iteration (pred row `last`), as in
        compute_vorticity_and_xsph.
        """
        h, h2, c6, cs = self.kernel_constants()
        eps_vort = self.k["vorticity"][None]
        coh = self.k["cohesion"][None]
        ti.loop_config(serialize=serial)
        for i in range(n):
            eta, pull = self.confinement_and_cohesion_sums(i, last, h, h2, c6, cs, cohesive)
            vi = self.v_new[i] + (dt * coh / h) * pull
            eta_norm = length(eta)
            if eps_vort > 0 and eta_norm > 1e-12:
                vi += dt * eps_vort * cross(eta / eta_norm, self.omega[i])
            self.v_new[i] = vi
        ti.loop_config(serialize=self.serial_short)  # a copy (see backend.serial_short_loops)
        for i in range(n):
            self.v[i] = self.v_new[i]

    # --- the kernels of a substep: one launch per group of stages (each launch has a fixed cost) --
    @ti.kernel
    def predict_and_find_neighbours(self, n: ti.i32, dt: ti.f32, gx: ti.f32, gy: ti.f32, gz: ti.f32,
                                    h: ti.f32, serial: ti.template()):
        """The ball's own prediction, then stages 1 and 2. (`serial`, like every kernel of a
        substep: all its loops on one thread, see `substep`.)"""
        self.ball.predict(dt, vec3(gx, gy, gz))
        self.apply_forces_and_predict(n, dt, gx, gy, gz, serial)
        self.find_neighbours(n, h, serial)

    @ti.kernel
    def solver_iteration(self, n: ti.i32, src: ti.i32, last: ti.i32, dt: ti.f32, scorr_n: ti.template(),
                         serial: ti.template()):
        """One density iteration from pred row `src` (stage 3; stage 4 with `last`). (`scorr_n`:
        s_corr's exponent, compiled in: a config with another one compiles its own.)"""
        self.calculate_lambda(n, src, serial)
        self.apply_delta_p_and_collide(n, src, last, dt, scorr_n, serial)

    @ti.kernel
    def vorticity_and_xsph_viscosity(self, n: ti.i32, last: ti.i32, dt: ti.f32, particle_mass: ti.f32,
                                     cohesive: ti.template(), serial: ti.template()):
        """The ball's impulse from the fluid, then stage 5 at pred row `last`. (`cohesive`: compiled
        with the cohesion term; a world without cohesion never compiles that variant, one neighbour
        loop less to compile at its first step.)"""
        self.ball.apply_fluid_impulse(n, particle_mass, dt)
        self.compute_vorticity_and_xsph(n, last, serial)
        self.apply_confinement_and_cohesion(n, last, dt, cohesive, serial)

    # --- storage -------------------------------------------------------------------------------
    @ti.kernel
    def sort_particles(self, n: ti.i32):
        """Permute particle state into the cell order of the last neighbour build (a spatial sort:
        neighbours then sit close in memory). Changes storage only, never the physics' inputs."""
        ti.loop_config(serialize=self.serial_short)  # copies (see backend.serial_short_loops)
        for t in range(n):
            j = self.grid.sorted_ids[t]
            self.pred[1, t] = self.x[j]
            self.v_new[t] = self.v[j]
            self.order_scratch[t] = self.order[j]
            self.lam[t] = self.lam_total[j]
        ti.loop_config(serialize=self.serial_short)
        for t in range(n):
            self.x[t] = self.pred[1, t]
            self.v[t] = self.v_new[t]
            self.order[t] = self.order_scratch[t]
            self.lam_total[t] = self.lam[t]

    @ti.kernel
    def write_particles(self, start: ti.i32, pos: ti.types.ndarray(dtype=ti.f32, ndim=2),
                        vel: ti.types.ndarray(dtype=ti.f32, ndim=2)):
        """Particles start.. start+M take positions and velocities (M, 3) and ids equal to their slots
        (one kernel: in a new process, a first from_numpy per field would compile one of its own)."""
        for m in range(pos.shape[0]):
            i = start + m
            self.x[i] = vec3(pos[m, 0], pos[m, 1], pos[m, 2])
            self.v[i] = vec3(vel[m, 0], vel[m, 1], vel[m, 2])
            self.order[i] = i
            self.lam_total[i] = 0.0

    def sort_storage(self, n: int) -> None:
        """Put the first n particles' state in the cell order of the last neighbour build
        (`sort_particles`, through the short launch path)."""
        self._sort_particles(n)

    def substep(self, n: int, cfg: SimConfig) -> None:
        """One PBF substep of cfg.substep_dt for the first n particles (tool poses already set);
        with SimConfig.solver "wcsph", a WCSPH step instead (`fluidsim.wcsph`).

        Macklin and Mueller 2013, Algorithm 1, in three kernel launches (four with warm start):
        `predict_and_find_neighbours` (apply forces and predict position, with collision response;
        find neighbours), with SimConfig.warm_start `apply_warm_start`, `solver_iteration`
        cfg.iterations times (calculate lambda; calculate delta p with s_corr, collision response,
        update x*; in the last one also update velocity and position),
        `vorticity_and_xsph_viscosity` (vorticity confinement and XSPH viscosity).
        Where ours differs: solids are ghost fluid in the density (`fluidsim.boundary`); friction
        against tools before the velocity update; x = x* before, not after, the vorticity and
        viscosity stage; the floating ball's two-way coupling; an optional cohesion term with the
        vorticity confinement. The predicted positions alternate between two buffers (pred rows 0
        and 1) from one iteration to the next.
        """
        if cfg.solver == "wcsph":
            self.wcsph.substep(n, cfg)
            return
        dt = cfg.substep_dt
        (predict_and_find_neighbours, apply_warm_start, solver_iteration,
         vorticity_and_xsph_viscosity) = self._substep_kernels
        serial = self.serial_short and n <= cfg.serial_max_particles
        predict_and_find_neighbours(n, dt, *cfg.gravity, cfg.kernel_radius, serial)
        src = 0
        if cfg.warm_start > 0:
            apply_warm_start(n, serial)
            src = 1
        for it in range(cfg.iterations):
            solver_iteration(n, src, int(it == cfg.iterations - 1), dt, cfg.scorr_n, serial)
            src = 1 - src
        # pair terms at the positions the last iteration's lambda saw (its input row, 1 - src)
        vorticity_and_xsph_viscosity(n, 1 - src, dt, cfg.particle_mass, cfg.cohesion > 0, serial)
