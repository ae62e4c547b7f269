"""Position Based Fluids (Macklin and Mueller 2013), one kernel per stage of Algorithm 1.

Per substep: `predict` (gravity, x* = x + dt v, collisions), neighbour lists (`NeighborGrid`),
`iterations` x (`compute_lambda`, `apply_correction` with s_corr and collisions), `finalize`
(tool friction, v = (x* - x) / dt; in the last correction's loop), then `compute_vorticity` (with
the XSPH sum) and `apply_viscosity` (vorticity confinement, optional cohesion). The solver works with
number density (1/m^3): C_i = rho_i/rho0 - 1. Particle count n is a kernel argument, never a
compile-time constant. All sums run over a particle's own neighbour list in a fixed order, so
results are bit-reproducible on one backend.

Every neighbour loop computes its pair terms (`kernel_pair`) from positions rather than reading a
stored per-pair cache: with no stores in the loop and no branches, LLVM vectorises it, and the lists
are padded with a sentinel so that the vector code runs (see `fluidsim.neighbors`). (A cache filled
by compute_lambda through local arrays, the one store LLVM can prove harmless there, cost lambda
more than it saved the other loops: measured.)
"""

import math

import numpy as np
import taichi as ti

from .backend import initialized_arch, serial_short_loops
from .ball import FloatingBall
from .config import SimConfig
from .launch import FastKernel
from .neighbors import CPU_PAD_WIDTH, NeighborGrid
from .sdf import BIG, ShapeTable, cross, dot, length, vec3
from .shapes import KIND_MESH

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
        self.density = ti.field(ti.f32, shape=n_max)           # number density, last iteration
        self.omega = ti.Vector.field(3, ti.f32, shape=slots)
        self.omega_norm = ti.field(ti.f32, shape=slots)        # |omega|, gathered by viscosity
        self._far = np.asarray(cfg.domain_hi, np.float32) + 1e4   # m; v, lambda and omega stay 0 there
        # Gradient of the solid-boundary density at each particle (all solids; the ball's share).
        self.boundary_grad = ti.Vector.field(3, ti.f32, shape=n_max)
        self.boundary_grad_ball = ti.Vector.field(3, ti.f32, shape=n_max)
        # Skipping far tools: at predict, each particle's distance to the analytic tools less the
        # reach of every tool term (`sdf_slack`, m) at `sdf_anchor`. SDFs are 1-Lipschitz, so while
        # a particle stays within that slack of its anchor (tools do not move within a substep) every
        # analytic tool's density, push and friction on it are exactly zero and are not evaluated.
        self.sdf_anchor = ti.Vector.field(3, ti.f32, shape=n_max)
        self.sdf_slack = ti.field(ti.f32, shape=n_max)
        # Distance (m) to the nearest analytic tool where compute_lambda last evaluated them (-BIG
        # where it skipped them as far: no bound): lets the correction's collisions skip tools it
        # cannot reach.
        self.tool_gap = ti.field(ti.f32, shape=n_max)
        self.skip_far_tools = ti.field(ti.i32, shape=())   # 0: evaluate every tool (for tests)
        self.lo = ti.Vector(list(cfg.domain_lo))
        self.hi = ti.Vector(list(cfg.domain_hi))
        self.capacity = n_max
        # Runtime scalars (0-d fields): a new config changes values, not the compiled kernels (but
        # for SimConfig.scorr_n, a compile-time exponent).
        self.k = {name: ti.field(ti.f32, shape=()) for name in self.CONSTANTS}
        self.configure(cfg)
        # The kernels of every substep, through the short launch path on the CPU (fluidsim.launch).
        cpu = initialized_arch() == "cpu"
        self._begin_substep = FastKernel(self.begin_substep, cpu)
        self._iterate = FastKernel(self.iterate, cpu)
        self._end_substep = FastKernel(self.end_substep, cpu)
        self._sort_particles = FastKernel(self.sort_particles, cpu)
        # One attribute for `substep`: every attribute read on a data-oriented object goes through
        # Taichi's __getattribute__ (~1.5 us each here).
        self._substep_kernels = (self._begin_substep, self._iterate, self._end_substep)

    CONSTANTS = ("h", "rest_density", "epsilon", "scorr_k", "scorr_w_dq", "clearance", "friction",
                 "restitution", "xsph", "vorticity", "cohesion", "spacing", "unilateral", "poly6", "spiky",
                 "boundary_scale")
    """The runtime constants in `self.k` (0-d f32 fields), in the order `_write_constants` takes."""

    @ti.kernel
    def _write_constants(self, values: ti.types.ndarray(dtype=ti.f32, ndim=1),
                         far: ti.types.ndarray(dtype=ti.f32, ndim=1)):
        """All runtime constants and the sentinel's parking place in one kernel (from Python, the
        first write to each 0-d field compiles an accessor of its own: ~4 ms each in a new process)."""
        for t in ti.static(range(len(self.CONSTANTS))):
            self.k[self.CONSTANTS[t]][None] = values[t]
        p = vec3(far[0], far[1], far[2])
        self.x[self.sentinel] = p
        for row in ti.static(range(2)):
            self.pred[row, self.sentinel] = p
        self.skip_far_tools[None] = 1

    def configure(self, cfg: SimConfig) -> None:
        d = cfg.derived()
        h = d.kernel_radius
        values = dict(h=h, rest_density=d.rest_density, epsilon=d.epsilon, scorr_k=d.scorr_strength,
                      scorr_w_dq=d.scorr_w_dq, clearance=cfg.collision_distance,
                      friction=cfg.friction, restitution=cfg.restitution, xsph=cfg.xsph_viscosity,
                      vorticity=cfg.vorticity_epsilon, cohesion=cfg.cohesion, spacing=cfg.spacing,
                      unilateral=float(cfg.unilateral_density), poly6=315.0 / (64.0 * math.pi * h ** 9),
                      spiky=-45.0 / (math.pi * h ** 6), boundary_scale=d.boundary_scale)
        assert set(values) == set(self.CONSTANTS)
        self._write_constants(np.array([values[name] for name in self.CONSTANTS], np.float32), self._far)

    # --- solid boundaries as ghost fluid ------------------------------------------------------
    @ti.func
    def ghost_density(self, dist):
        """Density (and its derivative along the outward normal) that a half-space of ghost fluid
        behind a solid surface at distance `dist` gives: lattice planes at (k + 1/2) spacing behind
        the surface, each plane integrated analytically: P(z) = pi c6 (h^2 - z^2)^4 / (4 s^2)."""
        h = self.k["h"][None]
        s = self.k["spacing"][None]
        c = self.k["poly6"][None] * 3.14159265 / (s * s) * self.k["boundary_scale"][None]
        rho, drho = 0.0, 0.0
        for k in range(3):  # a runtime loop: one copy of the code at each of the callers
            z = ti.max(dist, 0.0) + (k + 0.5) * s
            if z < h:
                a = h * h - z * z
                rho += 0.25 * c * a * a * a * a
                drho += -2.0 * c * z * a * a * a
        return rho, drho

    @ti.func
    def boundary_density(self, i, p):
        """Ghost density at p from every tool, the ball, the floor and the box walls, with its gradient
        (all solids, and the ball's share kept apart for the two-way coupling)."""
        h = self.k["h"][None]
        rho = 0.0
        grad = vec3(0.0, 0.0, 0.0)
        grad_ball = vec3(0.0, 0.0, 0.0)
        far = self.tools_far(i, p)
        gap = -BIG if far else BIG   # far: the tools were not measured here (no bound from them)
        for k in range(self.shapes.count[None]):
            d, nrm, mesh = self.tool_distance(k, p, far)
            if not mesh:
                gap = ti.min(gap, d)
            if d < h:
                r, dr = self.ghost_density(d)
                rho += r
                grad += dr * nrm
        self.tool_gap[i] = gap
        if self.ball.active[None]:
            off = p - self.ball.center[None]
            dist = length(off)
            d = dist - self.ball.radius[None]
            if d < h and dist > 1e-9:
                r, dr = self.ghost_density(d)
                f, df = self.ball.curvature_factor(d)
                rho += f * r
                grad_ball = (f * dr + df * r) * off / dist
                grad += grad_ball
        lo, hi = self.lo, self.hi
        if ti.min((p - lo).min(), (hi - p).min()) < h:  # most particles are far from every wall
            for wall in range(6):  # the floor and the world box's walls (runtime loop: compact code)
                a = wall // 2
                lower = wall % 2 == 0
                d = p[a] - lo[a] if lower else hi[a] - p[a]
                if d < h:
                    r, dr = self.ghost_density(d)
                    rho += r
                    grad[a] += dr if lower else -dr
        return rho, grad, grad_ball

    # --- collisions ------------------------------------------------------------------------------
    @ti.func
    def tool_distance(self, k, p, far):
        """Signed distance (m) and outward normal of tool k at p, and whether it is a mesh; an
        analytic tool is not evaluated when `far` (tools_far) proves it out of reach: BIG then."""
        mesh = self.shapes.kind[k] == KIND_MESH
        d, nrm = BIG, vec3(0.0, 1.0, 0.0)
        if mesh or not far:
            d, nrm = self.shapes.sdf_normal(k, p)
        return d, nrm, mesh

    @ti.func
    def tools_far(self, i, p):
        """Whether p is provably beyond the reach of every analytic tool (see sdf_slack)."""
        slack = self.sdf_slack[i]
        d = p - self.sdf_anchor[i]
        return slack > 0 and dot(d, d) < slack * slack

    @ti.func
    def project(self, i, p, record: ti.template(), moved=BIG):
        """Push predicted position p of particle i out of every tool and the ball, into the box.
        With `record` (at predict) also set the particle's far-tool slack and anchor. `moved` (m):
        how far p is from where compute_lambda last measured the analytic tools (`tool_gap`); SDFs
        are 1-Lipschitz, so if that gap less the move still exceeds the clearance (with 1 um for
        rounding) no analytic tool can push p and none is evaluated."""
        clearance = self.k["clearance"][None]
        far = False
        if ti.static(not record):
            far = self.tools_far(i, p) or (self.skip_far_tools[None] == 1
                                           and self.tool_gap[i] - moved > clearance + 1e-6)
        slack = BIG
        pushed = False
        for k in range(self.shapes.count[None]):
            d, nrm, mesh = self.tool_distance(k, p, far)
            if not mesh:
                slack = ti.min(slack, d)
            if d < clearance:
                p += (clearance - d) * nrm
                pushed = True
        if ti.static(record):
            self.sdf_anchor[i] = p
            # the farthest reach of a tool term: the ghost density (h) or the friction band
            reach = ti.max(self.k["h"][None], clearance + 0.25 * self.k["spacing"][None])
            self.sdf_slack[i] = ti.select(pushed or self.skip_far_tools[None] == 0, -1.0, slack - reach)
        dp = self.ball.contact(p, clearance)
        p += dp
        if self.ball.active[None]:
            self.ball.push[i] += dp
        return ti.max(ti.min(p, self.hi - clearance), self.lo + clearance)

    # --- the stages of one substep -----------------------------------------------------------
    @ti.func
    def predict(self, n: ti.i32, dt: ti.f32, gx: ti.f32, gy: ti.f32, gz: ti.f32, serial: ti.template()):
        ti.loop_config(serialize=serial)
        for i in range(n):
            v = self.v[i] + dt * vec3(gx, gy, gz)
            self.v[i] = v
            self.pred[0, i] = self.project(i, self.x[i] + dt * v, True)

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

    @ti.func
    def compute_lambda(self, n: ti.i32, src: ti.i32, serial: ti.template()):
        """lambda_i = -C_i / (sum_k |grad_k C_i|^2 + eps)  (Macklin and Mueller, Eqs. 1-11)."""
        h, h2, c6, cs = self.kernel_constants()
        rho0 = self.k["rest_density"][None]
        eps = self.k["epsilon"][None]
        unilateral = self.k["unilateral"][None]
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
            rho_b, grad_b, grad_ball = self.boundary_density(i, pi)
            rho += rho_b
            grad_i += grad_b  # ghosts do not move: they add to grad_i only
            self.boundary_grad[i] = grad_b
            self.boundary_grad_ball[i] = grad_ball
            c = rho / rho0 - 1.0
            if unilateral > 0.5:
                c = ti.max(c, 0.0)
            self.density[i] = rho
            self.lam[i] = -c * rho0 * rho0 / (sum_sq + dot(grad_i, grad_i) + eps * rho0 * rho0)

    @ti.func
    def apply_correction(self, n: ti.i32, src: ti.i32, last: ti.i32, dt: ti.f32, scorr_n: ti.template(),
                         serial: ti.template()):
        """dp_i = 1/rho0 sum_j (lambda_i + lambda_j + s_corr) grad W_ij (Eqs. 13-14), then collisions;
        in the `last` iteration also `finalize` (it needs the particle's own position only, so it
        shares this loop instead of a parallel pass of its own: one thread-pool dispatch less).

        The pair terms are recomputed from the same positions compute_lambda saw (cheaper, vectorised,
        than storing and reloading them)."""
        h, h2, c6, cs = self.kernel_constants()
        rho0 = self.k["rest_density"][None]
        sk, inv_w_dq = self.k["scorr_k"][None], 1.0 / self.k["scorr_w_dq"][None]
        ti.loop_config(serialize=serial)
        for i in range(n):
            pi = self.pred[src, i]
            lam_i = self.lam[i]
            dp = vec3(0.0, 0.0, 0.0)
            for s in range(self.grid.length(i)):
                j = self.grid.ids[i, s]
                w, g = self.kernel_pair(pi - self.pred[src, j], h, h2, c6, cs)
                # s_corr = -k (W / W(dq))^n
                dp += (lam_i + self.lam[j] - sk * static_power(w * inv_w_dq, scorr_n)) * g
            # Ghost fluid mirrors the particle (lambda_ghost = lambda_i); the ball takes the reaction.
            dp += lam_i * self.boundary_grad[i]
            if self.ball.active[None]:
                self.ball.push[i] += lam_i * self.boundary_grad_ball[i] / rho0
            step = dp / rho0
            p = self.project(i, pi + step, False, length(step))
            self.pred[1 - src, i] = p
            if last:
                self.finalize(i, p, dt)

    @ti.func
    def finalize(self, i, p, dt):
        """Friction and restitution against tools at particle i's final position p, clamped into the
        world box, then its velocity from positions; x <- p."""
        clearance = self.k["clearance"][None]
        band = clearance + 0.25 * self.k["spacing"][None]
        mu, e = self.k["friction"][None], self.k["restitution"][None]
        x = self.x[i]
        far = self.tools_far(i, p)
        for k in range(self.shapes.count[None]):
            d, nrm, _ = self.tool_distance(k, p, far)
            if d < band:
                tool_disp = self.shapes.displacement(k, p)
                rel = (p - x) - tool_disp
                rel_n = dot(rel, nrm)
                rel_t = rel - rel_n * nrm
                if rel_n < 0:
                    rel_n = -e * rel_n
                p = x + tool_disp + rel_n * nrm + (1.0 - mu) * rel_t
        # friction moves p with the tool (down, too): keep it in the world box, as `project` does
        p = ti.max(ti.min(p, self.hi - clearance), self.lo + clearance)
        self.v[i] = (p - x) / dt
        self.x[i] = p

    @ti.func
    def compute_vorticity(self, n: ti.i32, last: ti.i32, serial: ti.template()):
        """omega_i = sum_j (v_j - v_i) x grad_{p_j} W_ij / rho0 (1/s), and the XSPH-smoothed velocity
        v_i + c sum_j (v_j - v_i) W_ij / rho0 into v_new (the same pair terms and neighbour velocities:
        `apply_viscosity` then needs no velocity of a neighbour). Pair terms at the positions of the
        last density iteration (pred row `last`)."""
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
    def viscosity_sums(self, i, last, h, h2, c6, cs, with_cohesion: ti.template()):
        """Over i's neighbours: sum_j |omega_j| grad W_ij and the cohesion pull (zero unless
        `with_cohesion`). Branch-free, so the loop vectorises."""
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
    def apply_viscosity(self, n: ti.i32, last: ti.i32, dt: ti.f32, cohesive: ti.template(), serial: ti.template()):
        """Vorticity confinement and, when `cohesive`, cohesion added to v_new (which holds the XSPH
        velocity, see compute_vorticity), then v <- v_new.

        Pair weights at the positions of the last density iteration (pred row `last`), as vorticity.
        """
        h, h2, c6, cs = self.kernel_constants()
        eps_vort = self.k["vorticity"][None]
        coh = self.k["cohesion"][None]
        ti.loop_config(serialize=serial)
        for i in range(n):
            eta, pull = self.viscosity_sums(i, last, h, h2, c6, cs, cohesive)
            vi = self.v_new[i] + (dt * coh / h) * pull
            eta_norm = length(eta)
            if eps_vort > 0 and eta_norm > 1e-12:
                vi += dt * eps_vort * cross(eta / eta_norm, self.omega[i])
            self.v_new[i] = vi
        ti.loop_config(serialize=self.serial_short)  # a copy (see backend.serial_short_loops)
        for i in range(n):
            self.v[i] = self.v_new[i]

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
        ti.loop_config(serialize=self.serial_short)
        for t in range(n):
            self.x[t] = self.pred[1, t]
            self.v[t] = self.v_new[t]
            self.order[t] = self.order_scratch[t]

    @ti.kernel
    def write_particles(self, start: ti.i32, pos: ti.types.ndarray(dtype=ti.f32, ndim=2),
                        vel: ti.types.ndarray(dtype=ti.f32, ndim=2)):
        """Particles start.. start+M take positions and velocities (M, 3) and ids equal to their slots
        (one kernel: a first from_numpy per field costs ~50 ms of compiling in a new process)."""
        for m in range(pos.shape[0]):
            i = start + m
            self.x[i] = vec3(pos[m, 0], pos[m, 1], pos[m, 2])
            self.v[i] = vec3(vel[m, 0], vel[m, 1], vel[m, 2])
            self.order[i] = i

    # --- the kernels: one launch per group of stages (a launch costs ~40 us on a CPU) ----------
    @ti.kernel
    def begin_substep(self, n: ti.i32, dt: ti.f32, gx: ti.f32, gy: ti.f32, gz: ti.f32, h: ti.f32,
                      serial: ti.template()):
        """(`serial`, like every kernel of a substep: all its loops on one thread, see `substep`.)"""
        self.ball.predict(dt, vec3(gx, gy, gz))
        self.predict(n, dt, gx, gy, gz, serial)
        self.grid.build_lists(self.pred, n, h, serial)

    @ti.kernel
    def iterate(self, n: ti.i32, src: ti.i32, last: ti.i32, dt: ti.f32, scorr_n: ti.template(), serial: ti.template()):
        """(`scorr_n`: s_corr's exponent, compiled in: a config with another one compiles its own.)"""
        self.compute_lambda(n, src, serial)
        self.apply_correction(n, src, last, dt, scorr_n, serial)

    @ti.kernel
    def end_substep(self, n: ti.i32, src: ti.i32, dt: ti.f32, particle_mass: ti.f32, cohesive: ti.template(),
                    serial: ti.template()):
        """(`cohesive`: compiled with the cohesion term; a world without cohesion never compiles
        that variant, one neighbour loop less to compile at its first step.)"""
        self.ball.apply_fluid_impulse(n, particle_mass, dt)
        self.compute_vorticity(n, 1 - src, serial)
        self.apply_viscosity(n, 1 - src, dt, cohesive, serial)

    def sort_storage(self, n: int) -> None:
        """Put the first n particles' state in the cell order of the last neighbour build
        (`sort_particles`, through the short launch path)."""
        self._sort_particles(n)

    def substep(self, n: int, cfg: SimConfig) -> None:
        """One PBF substep of cfg.substep_dt for the first n particles (tool poses already set)."""
        dt = cfg.substep_dt
        begin, iterate, end = self._substep_kernels
        serial = self.serial_short and n <= cfg.serial_max_particles
        begin(n, dt, *cfg.gravity, cfg.kernel_radius, serial)
        src = 0
        for it in range(cfg.iterations):
            iterate(n, src, int(it == cfg.iterations - 1), dt, cfg.scorr_n, serial)
            src = 1 - src
        end(n, src, dt, cfg.particle_mass, cfg.cohesion > 0, serial)
