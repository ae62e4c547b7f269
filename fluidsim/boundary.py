"""How fluid particles see solids (the tools, the floating ball, the floor and the world box's walls).

Two models, both per particle and in Taichi, for the stages of `fluidsim.pbf` and `fluidsim.wcsph`:

- **Ghost-fluid density** (`density`): a solid contributes to a nearby particle's density as a
  half-space of ghost fluid at rest spacing behind its surface would (`ghost_density`), so the
  density constraint pushes particles off walls smoothly and a particle at a wall is not taken for
  one at the free surface. The ball's share is kept apart: the ball takes its reaction.
- **Collision projection** (`project`, `tool_friction`): predicted positions are pushed out of every
  tool and the ball to the clearance (SimConfig.collision_distance) and kept inside the world box;
  at a substep's end, friction and restitution act on the motion relative to each tool.

Both evaluate every tool's SDF at every particle, which dominates their cost; a slack skips the
tools where a Lipschitz bound on their distance proves them out of reach, per particle and tool (analytic SDFs are
1-Lipschitz; a mesh's trilinear grid at most `MESH_LIPSCHITZ`). A skipped tool would have
contributed nothing, so skipping changes no result. Distances in metres, world frame.

Tool-against-tool tests for motion validity (host side, numpy) are `fluidsim.collision`.
"""

import taichi as ti

from .ball import FloatingBall
from .sdf import BIG, ShapeTable, dot, length, vec3
from .shapes import KIND_MESH

MESH_LIPSCHITZ = 3.0
"""A bound on |grad d| of a MeshSDF lookup: trilinear interpolation of a 1-Lipschitz field's samples
changes by at most 1 per unit along each axis (sqrt(3) in all), and outside the grid the distance to
the grid box (1-Lipschitz) is added to the clamped lookup."""


@ti.data_oriented
class Boundary:
    """The solids as the fluid's particles see them. `k` is the solver's dict of runtime constants
    (0-d f32 fields: h, spacing, poly6, boundary_scale, clearance, restitution, and friction: the
    fraction of the tangential relative motion removed per substep, from SimConfig.friction_rate), shared
    with it; n_max is the particle capacity (the fields' size, never compiled into a kernel)."""

    def __init__(self, n_max: int, shapes: ShapeTable, ball: FloatingBall, k: dict, domain_lo, domain_hi) -> None:
        self.shapes = shapes
        self.ball = ball
        self.k = k
        self.lo = ti.Vector(list(domain_lo))
        self.hi = ti.Vector(list(domain_hi))
        # Skipping far tools: at prediction, how far each particle may move from `sdf_anchor` before
        # tool k's terms can reach it (`sdf_slack[i, k]`, m): the tool's distance less the reach of
        # the terms, divided by its Lipschitz bound (1 analytic, MESH_LIPSCHITZ mesh). While a
        # particle stays within that slack of its anchor (tools do not move within a substep) tool
        # k's density, push and friction on it are exactly zero and are not evaluated. Per tool, so
        # that a particle beside one tool (the water box's wall) still skips the others (the ladle).
        self.sdf_anchor = ti.Vector.field(3, ti.f32, shape=n_max)
        self.sdf_slack = ti.field(ti.f32, shape=(n_max, shapes.max_tools))
        # A lower bound (m) on how far the particle may move from where `density` last saw the tools
        # before any can push it, with each mesh's distance scaled by MESH_LIPSCHITZ (`tool_gap`):
        # lets the correction's collisions skip tools they cannot reach.
        self.tool_gap = ti.field(ti.f32, shape=n_max)
        self.skip_far_tools = ti.field(ti.i32, shape=())   # 0: evaluate every tool (for tests)

    # --- solids as ghost fluid ------------------------------------------------------------------
    @ti.func
    def ghost_density(self, dist, spiky: ti.template()):
        """Density (and its derivative along the outward normal) that a half-space of ghost fluid
        behind a solid surface at distance `dist` gives: lattice planes at (k + 1/2) spacing behind
        the surface, each plane integrated analytically. Poly6 density (PBF): P(z) = pi c6 (h^2 -
        z^2)^4 / (4 s^2). With `spiky` (the spiky kernel's density, `fluidsim.wcsph`): P(z) =
        30 / (h^6 s^2) (h u^4 / 4 - u^5 / 5), u = h - z. Each is scaled so that planes at every
        spacing sum to that kernel's lattice rest density."""
        h = self.k["h"][None]
        s = self.k["spacing"][None]
        c = self.k["poly6"][None] * 3.14159265 / (s * s) * self.k["boundary_scale"][None]
        if ti.static(spiky):
            c = self.k["spiky_planes"][None]
        rho, drho = 0.0, 0.0
        for k in range(3):  # a runtime loop: one copy of the code at each of the callers
            z = ti.max(dist, 0.0) + (k + 0.5) * s
            if z < h:
                if ti.static(spiky):
                    u = h - z
                    u3 = u * u * u
                    rho += c * u3 * u * (0.25 * h - 0.2 * u)
                    drho += -c * u3 * z
                else:
                    a = h * h - z * z
                    rho += 0.25 * c * a * a * a * a
                    drho += -2.0 * c * z * a * a * a
        return rho, drho

    @ti.func
    def density(self, i, p, spiky: ti.template()):
        """Ghost density (1/m^3) at particle i's position p from every tool, the ball, the floor and
        the box walls, with its gradient (all solids, and the ball's share kept apart for the two-way
        coupling). Records a bound on the tools' distances in `tool_gap`. `spiky`: of the spiky
        kernel's density (`ghost_density`)."""
        h = self.k["h"][None]
        rho = 0.0
        grad = vec3(0.0, 0.0, 0.0)
        grad_ball = vec3(0.0, 0.0, 0.0)
        offset2 = self.anchor_offset2(i, p)
        gap = BIG
        clearance = self.k["clearance"][None]
        for k in range(self.shapes.count[None]):
            slack = self.sdf_slack[i, k]
            if slack > 0 and offset2 < slack * slack:
                # skipped: its distance is at least clearance + L (slack - offset) (see sdf_slack)
                gap = ti.min(gap, slack - ti.sqrt(offset2) + clearance)
            else:
                d, nrm = self.shapes.sdf_normal(k, p)
                # a mesh's distance may fall MESH_LIPSCHITZ times faster than p moves: its gap counts so
                mesh = self.shapes.kind[k] == KIND_MESH
                gap = ti.min(gap, (d - clearance) / MESH_LIPSCHITZ + clearance if mesh else d)
                if d < h:
                    r, dr = self.ghost_density(d, spiky)
                    rho += r
                    grad += dr * nrm
        self.tool_gap[i] = gap
        if self.ball.active[None]:
            off = p - self.ball.center[None]
            dist = length(off)
            d = dist - self.ball.radius[None]
            if d < h and dist > 1e-9:
                r, dr = self.ghost_density(d, spiky)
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
                    r, dr = self.ghost_density(d, spiky)
                    rho += r
                    grad[a] += dr if lower else -dr
        return rho, grad, grad_ball

    # --- collisions ------------------------------------------------------------------------------
    @ti.func
    def anchor_offset2(self, i, p):
        """Squared distance (m^2) of p from particle i's anchor (see sdf_slack)."""
        d = p - self.sdf_anchor[i]
        return dot(d, d)

    @ti.func
    def tool_distance(self, i, k, p, offset2, far):
        """Signed distance (m) and outward normal of tool k at p, and whether it is a mesh; BIG when
        `far` or when p is within tool k's slack of its anchor (`offset2`: anchor_offset2), which
        proves the tool out of reach."""
        mesh = self.shapes.kind[k] == KIND_MESH
        d, nrm = BIG, vec3(0.0, 1.0, 0.0)
        slack = self.sdf_slack[i, k]
        if not (far or (slack > 0 and offset2 < slack * slack)):
            d, nrm = self.shapes.sdf_normal(k, p)
        return d, nrm, mesh

    @ti.func
    def project(self, i, p, record: ti.template(), moved=BIG):
        """Push predicted position p of particle i out of every tool and the ball, into the box.
        With `record` (at prediction) also set the particle's far-tool slack and anchor. `moved` (m):
        how far p is from where `density` last evaluated the tools (`tool_gap`, with each mesh's
        distance scaled by MESH_LIPSCHITZ); if that gap less the move still exceeds the clearance
        (with 1 um for rounding) no tool can push p and none is evaluated."""
        clearance = self.k["clearance"][None]
        far = False
        offset2 = BIG  # at prediction every tool is evaluated (no slack applies yet)
        if ti.static(not record):
            offset2 = self.anchor_offset2(i, p)
            far = self.skip_far_tools[None] == 1 and self.tool_gap[i] - moved > clearance + 1e-6
        pushed = False
        # the farthest reach of a tool term: the ghost density (h) or the friction band
        reach = ti.max(self.k["h"][None], clearance + 0.25 * self.k["spacing"][None])
        for k in range(self.shapes.count[None]):
            d, nrm, mesh = self.tool_distance(i, k, p, offset2, far)
            if ti.static(record):
                # how far p may move before tool k can reach it (a mesh's distance may fall faster)
                self.sdf_slack[i, k] = (d - reach) / MESH_LIPSCHITZ if mesh else d - reach
            if d < clearance:
                p += (clearance - d) * nrm
                pushed = True
        if ti.static(record):
            self.sdf_anchor[i] = p
            if pushed or self.skip_far_tools[None] == 0:  # the slacks were measured before a push
                for k in range(self.shapes.count[None]):
                    self.sdf_slack[i, k] = -1.0
        dp = self.ball.contact(p, clearance)
        p += dp
        if self.ball.active[None]:
            self.ball.push[i] += dp
        return ti.max(ti.min(p, self.hi - clearance), self.lo + clearance)

    @ti.func
    def tool_friction(self, i, x, p):
        """Particle i's final position p after friction and restitution against every tool within
        the friction band (clearance + spacing/4) of it, acting on its motion p - x over the substep
        relative to the tool's own displacement; clamped into the world box, as `project` does
        (friction moves p with the tool, down too)."""
        clearance = self.k["clearance"][None]
        band = clearance + 0.25 * self.k["spacing"][None]
        mu, e = self.k["friction"][None], self.k["restitution"][None]
        offset2 = self.anchor_offset2(i, p)
        for k in range(self.shapes.count[None]):
            d, nrm, _ = self.tool_distance(i, k, p, offset2, False)
            if d < band:
                tool_disp = self.shapes.displacement(k, p)
                rel = (p - x) - tool_disp
                rel_n = dot(rel, nrm)
                rel_t = rel - rel_n * nrm
                if rel_n < 0:
                    rel_n = -e * rel_n
                p = x + tool_disp + rel_n * nrm + (1.0 - mu) * rel_t
        return ti.max(ti.min(p, self.hi - clearance), self.lo + clearance)
