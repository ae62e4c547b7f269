"""Weakly compressible SPH in conservative form: `SimConfig.solver = "wcsph"`.

PBF (`fluidsim.pbf`) turns each substep's position correction into velocity, and under gravity
that correction feeds a motion that never dies out: water at rest keeps moving at a few cm/s
(docs/validation/README.md). This solver is an explicit alternative whose pressure force is the
gradient of an energy, so that viscosity can only take energy out and still water comes to rest:

- Density: the spiky kernel W(r) = 15/(pi h^6) (h - r)^3, with the solids as ghost fluid of the
  same kernel (`Boundary.ghost_density` with `spiky`). Its gradient is the force's, as the energy
  argument needs; PBF pairs a poly6 density with the spiky gradient.
- Pressure: p_i = rho0 c^2 max(rho_i/rho0 - 1, 0) (no tension, as PBF's unilateral constraint),
  plus a bulk-viscous -rho0 zeta div(v)_i where the water is compressed.
- Force per unit mass: a_i = g - sum_j (s_i + s_j) grad W_ij - s_i grad rho_ghost,i + Monaghan's
  artificial viscosity, with s = p / (m n^2) (n: number density). The ghost term carries s_i once:
  the ghost density is a field of x_i alone, so its share of the energy's gradient is s_i grad
  rho_ghost (pressure mirroring, 2 s_i, is not a gradient and keeps particles at a wall moving).
- Step: symplectic Euler, v += dt a, then x* = x + dt v through the same collision response,
  friction and velocity update v = (x* - x) / dt as PBF (`Boundary.project`,
  `PBFSolver.update_velocity_and_position`), so tools, the world box and the floating ball act
  on it as on PBF's water. The ball takes the ghost term's reaction.

One substep is one explicit step, so the substep must resolve sound: SimConfig checks
substep_dt x c / spacing <= WCSPH_CFL (about 30 substeps per 0.01 s inner step at the defaults).
No XSPH or vorticity confinement (the artificial viscosity is this solver's).

The state (positions, velocities, neighbour lists, the ball) is the PBFSolver's: a World runs
either solver on the same fields, chosen per step by its SimConfig. Number density is stored in
PBF's units (divided by the spiky rest density, times the poly6 one), so `World.particle_densities`
reads rho/rho0 for both.
"""

import taichi as ti

from .backend import initialized_arch
from .config import SimConfig
from .launch import FastKernel
from .sdf import dot, length, vec3


@ti.data_oriented
class WCSPHStages:
    """The two kernels of a WCSPH substep on a PBFSolver's fields (`solver`), and `substep`."""

    def __init__(self, solver) -> None:
        self.s = solver
        cpu = initialized_arch() == "cpu"
        self._density_and_pressure = FastKernel(self.density_and_pressure, cpu)
        self._advance = FastKernel(self.advance, cpu)

    @ti.kernel
    def density_and_pressure(self, n: ti.i32, dt: ti.f32, gx: ti.f32, gy: ti.f32, gz: ti.f32, h_list: ti.f32,
                             serial: ti.template()):
        """The ball's prediction; each particle's collision response at x (tools move between
        substeps) into pred row 0, with the far-tool slacks recorded; neighbour lists there;
        number density n_i (self, neighbours, ghosts), velocity divergence, and s_i = p_i / (m n_i^2)
        (m^5/s^2, into `lam`) with the bulk-viscous pressure where n_i > n0."""
        s = self.s
        s.ball.predict(dt, vec3(gx, gy, gz))
        ti.loop_config(serialize=serial)
        for i in range(n):
            s.pred[0, i] = s.boundary.project(i, s.x[i], True)
        s.grid.build_lists(s.pred, n, h_list, serial)
        h = s.k["h"][None]
        c = s.k["spiky_density"][None]
        cs = s.k["spiky"][None]
        n0 = s.k["rest_density_spiky"][None]
        to_pbf_units = s.k["rest_density"][None] / n0
        c2, zeta = s.k["sound_speed2"][None], s.k["bulk_viscosity"][None]
        ti.loop_config(serialize=serial)
        for i in range(n):
            pi = s.pred[0, i]
            vi = s.v[i]
            rho = c * h * h * h  # W(0)
            div = 0.0
            for t in range(s.grid.length(i)):
                j = s.grid.ids[i, t]
                r = pi - s.pred[0, j]
                u = ti.max(h - length(r), 0.0)
                rho += c * u * u * u
                inv_r = ti.rsqrt(ti.max(dot(r, r), 1e-18))
                div += dot(s.v[j] - vi, (cs * u * u * inv_r) * r)
            rho_b, grad_b, grad_ball = s.boundary.density(i, pi, True)
            rho += rho_b
            s.boundary_grad[i] = grad_b
            s.boundary_grad_ball[i] = grad_ball
            s.density[i] = rho * to_pbf_units
            compressed = rho > n0  # div: sum_j (v_j - v_i) . grad W_ij = n0 div(v), so zeta div is n0 zeta div(v)
            pressure = c2 * n0 * ti.max(rho / n0 - 1.0, 0.0) - ti.select(compressed, zeta * div, 0.0)
            s.lam[i] = pressure / (rho * rho)

    @ti.kernel
    def advance(self, n: ti.i32, dt: ti.f32, gx: ti.f32, gy: ti.f32, gz: ti.f32, particle_mass: ti.f32,
                serial: ti.template()):
        """a_i (module docstring) and v += dt a into v_new; then x* = x + dt v through the
        collision response, friction and v = (x* - x) / dt (a loop of its own: the first reads the
        neighbours' velocities); the ball takes the fluid's impulse."""
        s = self.s
        h = s.k["h"][None]
        h2 = h * h
        cs = s.k["spiky"][None]
        alpha_c = s.k["viscosity_alpha_c"][None]
        to_spiky = s.k["rest_density_spiky"][None] / s.k["rest_density"][None]
        ball = s.ball.active[None]
        ti.loop_config(serialize=serial)
        for i in range(n):
            pi = s.pred[0, i]
            vi = s.v[i]
            si = s.lam[i]
            ni = s.density[i] * to_spiky
            a = vec3(gx, gy, gz) - si * s.boundary_grad[i]
            for t in range(s.grid.length(i)):
                j = s.grid.ids[i, t]
                r = pi - s.pred[0, j]
                r2 = dot(r, r)
                inv_r = ti.rsqrt(ti.max(r2, 1e-18))
                u = ti.max(h - r2 * inv_r, 0.0)
                g = (cs * u * u * inv_r) * r  # grad_i W_ij, toward j
                # Monaghan: Pi_ij m = -alpha c h (v_ij . r_ij) / ((r^2 + 0.01 h^2) n_bar) on approach
                mu = h * ti.min(dot(vi - s.v[j], r), 0.0) / (r2 + 0.01 * h2)
                n_bar = 0.5 * (ni + s.density[j] * to_spiky)
                a += (alpha_c * mu / n_bar - (si + s.lam[j])) * g
            s.v_new[i] = vi + dt * a
            if ball:  # the ghost term's reaction on the ball, as the displacement it gives the particle
                s.ball.push[i] += (-dt * dt * si) * s.boundary_grad_ball[i]
        ti.loop_config(serialize=serial)
        for i in range(n):
            step = dt * s.v_new[i]
            p = s.boundary.project(i, s.pred[0, i] + step, False, length(step))
            s.update_velocity_and_position(i, p, dt)
        s.ball.apply_fluid_impulse(n, particle_mass, dt)

    def substep(self, n: int, cfg: SimConfig) -> None:
        """One WCSPH step of cfg.substep_dt for the first n particles (tool poses already set)."""
        serial = self.s.serial_short and n <= cfg.serial_max_particles
        dt = cfg.substep_dt
        self._density_and_pressure(n, dt, *cfg.gravity, cfg.kernel_radius, serial)
        self._advance(n, dt, *cfg.gravity, cfg.particle_mass, serial)
