"""A dynamic floating ball: a rigid sphere with two-way coupling to the fluid (SDF-contact route).

Fluid particles are projected out of the sphere (radius + collision distance); the displacement
each particle receives from it is its momentum gain, and the ball takes the opposite impulse, so
buoyancy and drag come from the same pressure that holds the water. Gravity acts on the ball;
kinematic tools, the floor and the world box push it out and cancel its approaching velocity
relative to them (so a ladle can carry it). The sphere does not spin (frictionless contact).
Units: metres, seconds, kilograms; world frame.
"""

import math

import numpy as np
import taichi as ti

from .sdf import ShapeTable, dot, length, vec3


@ti.data_oriented
class FloatingBall:
    def __init__(self, max_particles: int, shapes: ShapeTable, domain_lo, domain_hi) -> None:
        self.shapes = shapes
        self.active = ti.field(ti.i32, shape=())
        self.radius = ti.field(ti.f32, shape=())
        self.mass = ti.field(ti.f32, shape=())
        self.center = ti.Vector.field(3, ti.f32, shape=())
        self.velocity = ti.Vector.field(3, ti.f32, shape=())
        self.push = ti.Vector.field(3, ti.f32, shape=max_particles)  # per-particle push this substep
        # Curvature correction of the ghost-fluid density behind the ball's surface, tabulated over
        # the distance from the surface d in [0, h]: (ghost density of a ball) / (of a half-space).
        self.table_size = 64
        self.curvature = ti.field(ti.f32, shape=self.table_size)
        self.table_h = ti.field(ti.f32, shape=())
        self.lo = ti.Vector(list(domain_lo))
        self.hi = ti.Vector(list(domain_hi))

    def set(self, active: bool, radius: float = 0.0, mass: float = 0.0, center=(0, 0, 0), velocity=(0, 0, 0),
            kernel_radius: float = 0.033, kernel: str = "poly6"):
        """The ball's state; `kernel`: the density kernel its ghost fluid's curvature table is for
        ("poly6": PBF's, "spiky": WCSPH's)."""
        table = (curvature_table(radius, kernel_radius, self.table_size, kernel) if active
                 else np.ones(self.table_size, np.float32))
        state = np.array([radius, mass, kernel_radius, *center, *velocity], np.float32)
        self._write_state(int(active), state, table, int(active))

    @ti.kernel
    def _write_state(self, active: ti.i32, state: ti.types.ndarray(dtype=ti.f32, ndim=1),
                     table: ti.types.ndarray(dtype=ti.f32, ndim=1), with_table: ti.i32):
        """Ball state (radius, mass, kernel radius, centre, velocity) and, with_table, its curvature
        table in one kernel (from Python, each first write to a field compiles an accessor of its own)."""
        self.active[None] = active
        self.radius[None] = state[0]
        self.mass[None] = state[1]
        self.center[None] = vec3(state[3], state[4], state[5])
        self.velocity[None] = vec3(state[6], state[7], state[8])
        if with_table:
            self.table_h[None] = state[2]
            for t in range(self.table_size):
                self.curvature[t] = table[t]

    @ti.func
    def curvature_factor(self, d):
        """Ghost density of the ball relative to a flat wall at distance d from its surface, and its d-slope."""
        u = ti.min(ti.max(d, 0.0) / self.table_h[None], 1.0) * (self.table_size - 1)
        i0 = ti.min(ti.cast(ti.floor(u), ti.i32), self.table_size - 2)
        f = u - i0
        value = (1.0 - f) * self.curvature[i0] + f * self.curvature[i0 + 1]
        slope = (self.curvature[i0 + 1] - self.curvature[i0]) * (self.table_size - 1) / self.table_h[None]
        return value, slope

    @ti.func
    def contact(self, p, clearance):
        """Push of world point p out of the ball to `clearance` beyond its surface (zero if clear)."""
        dp = vec3(0.0, 0.0, 0.0)
        if self.active[None]:
            r = p - self.center[None]
            dist = length(r)
            reach = self.radius[None] + clearance
            if dist < reach:
                n = vec3(0.0, 1.0, 0.0)
                if dist > 1e-9:
                    n = r / dist
                dp = (reach - dist) * n
        return dp

    @ti.func
    def resolve_solids(self, dt):
        """Keep the ball out of tools, the floor and the world box (run serially, one thread)."""
        c = self.center[None]
        v = self.velocity[None]
        rad = self.radius[None]
        for k in range(self.shapes.count[None]):
            d, n = self.shapes.sdf_normal(k, c)
            if d < rad:
                c += (rad - d) * n
                v_tool = self.shapes.displacement(k, c) / dt
                vn = dot(v - v_tool, n)
                if vn < 0:
                    v -= vn * n
        for a in ti.static(range(3)):
            if c[a] < self.lo[a] + rad:
                c[a] = self.lo[a] + rad
                v[a] = ti.max(v[a], 0.0)
            if c[a] > self.hi[a] - rad:
                c[a] = self.hi[a] - rad
                v[a] = ti.min(v[a], 0.0)
        self.center[None] = c
        self.velocity[None] = v

    @ti.func
    def predict(self, dt, gravity):
        """Gravity, advance the centre, then keep it out of solids (a serial stage)."""
        if self.active[None]:
            self.velocity[None] += dt * gravity
            self.center[None] += dt * self.velocity[None]
            self.resolve_solids(dt)

    @ti.func
    def apply_fluid_impulse(self, n, particle_mass, dt):
        """Sum the particles' pushes in a fixed order (bit-reproducible) and take the opposite impulse."""
        if self.active[None]:
            total = vec3(0.0, 0.0, 0.0)
            for i in range(n):  # inside `if`: a serial loop
                total += self.push[i]
                self.push[i] = vec3(0.0, 0.0, 0.0)
            dv = -particle_mass * total / (dt * self.mass[None])
            self.velocity[None] += dv
            self.center[None] += dv * dt  # solids are resolved in the next `predict`


def curvature_table(radius: float, h: float, size: int, kernel: str = "poly6") -> np.ndarray:
    """(ghost density of a ball of `radius`) / (of a half-space) at distances d = 0..h from the surface.

    Both are continuum integrals of the kernel ("poly6" or "spiky") over the solid: for a point at
    distance D from the ball's centre, the kernel shell of radius rho overlaps the ball in a cap of
    area 2 pi rho^2 (1 - cos theta), cos theta = (D^2 + rho^2 - R^2) / (2 D rho).
    """
    if kernel not in ("poly6", "spiky"):
        raise ValueError(f"curvature_table: kernel must be 'poly6' or 'spiky', got {kernel!r}")
    rho = np.linspace(0.0, h, 401)[1:]
    # the kernel up to its constant
    w = (h * h - rho * rho) ** 3 if kernel == "poly6" else (h - rho) ** 3
    out = np.ones(size, np.float32)
    for i, d in enumerate(np.linspace(0.0, h, size)):
        dist = radius + d
        cos_sphere = np.clip((dist ** 2 + rho ** 2 - radius ** 2) / (2 * dist * rho), -1, 1)
        cos_plane = np.clip(d / rho, -1, 1)
        sphere = np.sum(w * rho ** 2 * (1 - cos_sphere))
        plane = np.sum(w * rho ** 2 * (1 - cos_plane))
        out[i] = sphere / plane if plane > 0 else 1.0
    return out
