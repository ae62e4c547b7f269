"""`World`: build a scene (fluid, kinematic SDF tools, one floating ball), step it, query it.

Build-then-step: `clear()`, add tools, fluid and a ball, then call `step()` once per inner step
(cfg.dt), setting tool poses before each step with `set_tool_pose`. Fields are allocated once per
capacity set and shared by every World of that capacity in the process, so a new scene never
recompiles kernels nor grows memory; one World at a time holds its scene in them (see `World`).
World frame, y-up, metres.
"""
from __future__ import annotations

import math

import numpy as np

from . import collision
from .backend import init_taichi
from .config import SimConfig
from .shapes import BoxContainer, Shape
from .transforms import apply_delta, check_pose, delta_between

_SOLVERS: dict[tuple, object] = {}


def _solver_for(cfg: SimConfig):
    """One PBFSolver (its fields and compiled kernels) per capacity set, reused across Worlds."""
    from .pbf import PBFSolver

    key = (cfg.max_particles, cfg.max_neighbors, cfg.max_tools, cfg.mesh_voxels,
           tuple(cfg.domain_lo), tuple(cfg.domain_hi), round(cfg.kernel_radius, 9), cfg.cells_per_kernel_radius)
    solver = _SOLVERS.get(key)
    if solver is None:
        solver = _SOLVERS[key] = PBFSolver(cfg)
    else:
        solver.configure(cfg)
    return solver


class World:
    """A PBF fluid with kinematic tools and a floating ball. See the module docstring.

    Worlds of one capacity share their fields. The scene's state (particles, tools, ball) lives in
    Taichi fields allocated once per capacity set: SimConfig's max_particles, max_neighbors,
    max_tools, mesh_voxels, domain_lo, domain_hi, kernel radius and cells_per_kernel_radius. Every
    World of that capacity in the process uses the same fields, and only one holds its scene in
    them at a time: the one created, or that called clear(), last. Every other World of that
    capacity then raises on each method that reads or changes its scene (the add_* methods,
    set_tool_pose, step and every query):

        RuntimeError: this World's fields now hold another World's scene (Worlds of one capacity
        share them, and so do two envs in one process): call clear() and rebuild this one, give
        the other World another SimConfig.max_particles, or run each env in its own process (e.g.
        gymnasium's AsyncVectorEnv)

    clear() takes the fields back, emptied: the scene must be built again. Worlds that differ in
    any capacity field have fields of their own and run side by side. The fields are shared
    because a World with fields of its own would compile every solver kernel again (Taichi
    compiles a data-oriented object's kernels per instance) and Taichi does not free fields, so
    each new World would cost a first step's compile time and grow memory.
    """

    def __init__(self, cfg: SimConfig | None = None, **overrides) -> None:
        cfg = cfg or SimConfig()
        if overrides:
            cfg = cfg.replace(**overrides)
        self.cfg = cfg
        self.derived = cfg.derived()
        init_taichi(cfg.arch)
        self.solver = _solver_for(cfg)
        self._lo = np.asarray(cfg.domain_lo, float)
        self._hi = np.asarray(cfg.domain_hi, float)
        self.clear()

    # --- building a scene --------------------------------------------------------------------
    def clear(self) -> None:
        """Remove every particle, tool and the ball; keep fields and compiled kernels.

        Worlds of one capacity share their fields: the World that called clear() last owns them,
        and an older World raises until it calls clear() itself.
        """
        self.solver.owner = self
        self.solver.configure(self.cfg)
        self.num_particles = 0
        self.tools: list[Shape] = []
        self._poses: list[np.ndarray] = []        # pose at the end of the last step
        self._targets: list[np.ndarray] = []      # pose requested for the end of the next step
        self.solver.shapes.clear()
        self.solver.ball.set(False)
        self.ball_radius = 0.0
        self.ball_density_ratio = 0.0
        self.time = 0.0
        self.steps = 0
        self._uploaded_poses = False

    def add_tool(self, shape: Shape, pose=None) -> int:
        """Add a kinematic SDF tool at `pose` (4x4, default identity); return its index."""
        self._check_owner()
        if not isinstance(shape, Shape):
            raise TypeError(f"add_tool expects a fluidsim shape, got {type(shape).__name__}")
        if len(self.tools) >= self.cfg.max_tools:
            raise ValueError(f"cannot add tool {len(self.tools)}: SimConfig.max_tools={self.cfg.max_tools}")
        pose = check_pose(np.eye(4) if pose is None else pose, f"pose of tool {len(self.tools)}")
        self.tools.append(shape)
        self._poses.append(pose.copy())
        self._targets.append(pose.copy())
        self.solver.shapes.load(self.tools)
        self._upload_poses(self._poses, self._poses)
        return len(self.tools) - 1

    def add_particles(self, positions, velocities=None) -> int:
        """Append fluid particles at (M, 3) world positions (m), with optional velocities (m/s)."""
        self._check_owner()
        pos = np.asarray(positions, dtype=np.float32)
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise ValueError(f"positions must have shape (M, 3), got {pos.shape}")
        vel = np.zeros_like(pos) if velocities is None else np.asarray(velocities, dtype=np.float32)
        if vel.shape != pos.shape:
            raise ValueError(f"velocities shape {vel.shape} differs from positions {pos.shape}")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
            raise ValueError("particle positions or velocities contain NaN or infinite values")
        if np.any(pos < self._lo) or np.any(pos > self._hi):
            raise ValueError(f"particles outside the world box {tuple(self._lo)}..{tuple(self._hi)}")
        m = len(pos)
        if self.num_particles + m > self.cfg.max_particles:
            raise ValueError(f"{self.num_particles + m} particles exceed SimConfig.max_particles="
                             f"{self.cfg.max_particles}")
        if m:
            self.solver.write_particles(self.num_particles, np.ascontiguousarray(pos), np.ascontiguousarray(vel))
        self.num_particles += m
        return m

    def add_fluid_block(self, lo, hi, spacing: float | None = None, jitter: float = 0.0,
                        rng: np.random.Generator | None = None) -> int:
        """Fill the box lo..hi (m) with particles on a cubic lattice; return how many were added.

        jitter: uniform perturbation as a fraction of the spacing (needs `rng`).
        """
        self._check_owner()
        s = self.cfg.spacing if spacing is None else spacing
        if isinstance(s, bool) or not isinstance(s, (int, float, np.floating, np.integer)) \
                or not (math.isfinite(s) and s > 0):
            raise ValueError(f"add_fluid_block: spacing must be a positive finite number of metres, got {spacing!r}")
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"add_fluid_block: lo and hi must be 3 finite numbers each, got {lo!r}, {hi!r}")
        if np.any(hi <= lo):
            raise ValueError(f"add_fluid_block: hi {tuple(hi)} must exceed lo {tuple(lo)} on every axis")
        # the lattice's size before it is built: a tiny spacing must not allocate gigabytes
        extent = np.floor((hi - lo) / s + 1e-6)
        room = self.cfg.max_particles - self.num_particles
        if float(np.prod(np.maximum(1.0, extent))) > room:
            raise ValueError(f"add_fluid_block: a lattice of spacing {s} m over {tuple(lo)}..{tuple(hi)} has "
                             f"{float(np.prod(np.maximum(1.0, extent))):.3g} particles, more than the "
                             f"{room} left of SimConfig.max_particles={self.cfg.max_particles}")
        counts = np.maximum(1, extent.astype(int))
        axes = [lo[a] + (np.arange(counts[a]) + 0.5) * s for a in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        if jitter > 0:
            if rng is None:
                raise ValueError("add_fluid_block: jitter needs a numpy Generator `rng`")
            pts = pts + rng.uniform(-jitter * s, jitter * s, pts.shape)
        return self.add_particles(pts)

    def add_ball(self, radius: float, density_ratio: float, center) -> None:
        """Add the dynamic ball: radius (m), density relative to the fluid, centre (world, m)."""
        self._check_owner()
        if not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"ball radius must be positive, got {radius}")
        if not (math.isfinite(density_ratio) and density_ratio > 0):
            raise ValueError(f"ball density_ratio must be positive, got {density_ratio}")
        c = np.asarray(center, float)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"ball center must be 3 finite numbers, got {center!r}")
        mass = density_ratio * self.cfg.water_density * 4.0 / 3.0 * math.pi * radius ** 3
        self.solver.ball.set(True, radius, mass, c, kernel_radius=self.cfg.kernel_radius,
                             kernel="spiky" if self.cfg.solver == "wcsph" else "poly6")
        self.ball_radius, self.ball_density_ratio = float(radius), float(density_ratio)

    # --- stepping ------------------------------------------------------------------------------
    def set_tool_pose(self, index: int, pose) -> None:
        """Pose (4x4) tool `index` reaches at the end of the next `step()` (interpolated per substep)."""
        self._check_tool(index)
        self._targets[index] = check_pose(pose, f"pose of tool {index}").copy()

    def step(self) -> None:
        """Advance one inner step of cfg.dt: cfg.substeps PBF substeps."""
        self._check_owner()
        cfg, s = self.cfg, self.solver
        n_sub = cfg.substeps
        if self.num_particles and self.steps % 4 == 0 and self.steps > 0:
            s.sort_storage(self.num_particles)  # the last neighbour build's cell order
        start = [p.copy() for p in self._poses]
        # each tool's motion about its pivot over the step, applied a fraction per substep
        # (`interpolate_pose`, with the delta computed once); a tool that stays put keeps its pose
        deltas = [None if np.array_equal(a, b) else delta_between(a, b, shape.pivot_local)
                  for a, b, shape in zip(start, self._targets, self.tools)]
        prev = start
        for k in range(n_sub):
            alpha = (k + 1) / n_sub
            cur = [a if d is None else apply_delta(a, shape.pivot_local, alpha * d)
                   for a, d, shape in zip(start, deltas, self.tools)]
            self._upload_poses(prev, cur)
            s.substep(self.num_particles, cfg)
            prev = cur
        self._poses = [t.copy() for t in self._targets]
        self.time += cfg.dt
        self.steps += 1
        if s.grid.overflow[None]:
            worst = s.grid.max_seen[None]
            s.grid.overflow[None] = 0
            raise RuntimeError(f"neighbour list overflow at step {self.steps}: a particle had {worst} neighbours "
                               f"within h, more than SimConfig.max_neighbors={cfg.max_neighbors}; raise it "
                               "(the fluid is far more compressed than water should be)")

    def _upload_poses(self, prev, cur) -> None:
        if self.tools:
            self.solver.shapes.set_poses(np.asarray(prev), np.asarray(cur))

    # --- queries -----------------------------------------------------------------------------
    def _by_id(self, field) -> np.ndarray:
        """Per-particle values in id order (storage is in cell order, see PBFSolver.sort_particles)."""
        self._check_owner()
        n = self.num_particles
        values = field.to_numpy()[:n]
        out = np.empty_like(values)
        out[self.solver.order.to_numpy()[:n]] = values
        return out

    def particle_positions(self) -> np.ndarray:
        """(N, 3) float32 world positions (m), particle i always at row i."""
        return self._by_id(self.solver.x)

    def particle_velocities(self) -> np.ndarray:
        """(N, 3) float32 velocities (m/s)."""
        return self._by_id(self.solver.v)

    def particle_densities(self) -> np.ndarray:
        """(N,) number density of each particle divided by the rest density, at the last iteration."""
        return self._by_id(self.solver.density) / self.derived.rest_density

    def tool_pose(self, index: int) -> np.ndarray:
        self._check_tool(index)
        return self._poses[index].copy()

    def ball_position(self) -> np.ndarray:
        self._check_owner()
        return self.solver.ball.center.to_numpy().astype(np.float64)

    def ball_velocity(self) -> np.ndarray:
        self._check_owner()
        return self.solver.ball.velocity.to_numpy().astype(np.float64)

    @property
    def has_ball(self) -> bool:
        self._check_owner()
        return bool(self.solver.ball.active[None])

    def tool_sdf(self, index: int, points) -> np.ndarray:
        """Signed distance (m, negative inside) of world points (M, 3) to tool `index` at its current
        pose, from the same Taichi SDF the solver and renderer use."""
        self._check_tool(index)
        pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        out = np.zeros(len(pts), np.float32)
        if len(pts):
            self._upload_poses(self._poses, self._poses)
            self.solver.shapes.eval_sdf(index, pts, out)
        return out

    def particles_inside(self, index: int, positions: np.ndarray | None = None) -> np.ndarray:
        """(N,) bool: particles inside container `index`'s inner volume (above its floor, below its rim)."""
        self._check_tool(index)
        shape = self.tools[index]
        if not isinstance(shape, BoxContainer):
            raise TypeError(f"tool {index} is a {type(shape).__name__}, not a BoxContainer")
        pos = self.particle_positions() if positions is None else positions
        pose = self._poses[index]
        local = (np.asarray(pos, float) - pose[:3, 3]) @ pose[:3, :3]
        return shape.inside_cavity(local)

    def pose_is_valid(self, index: int, pose, others=None, floor: bool = True, margin: float = 0.0) -> bool:
        """Whether tool `index` at `pose` stays clear of the other tools (or `others`) and the floor."""
        self._check_tool(index)
        pose = check_pose(pose, f"proposed pose of tool {index}")
        shape = self.tools[index]
        if floor and collision.lowest_point(shape, pose) < -1e-9 - margin:
            return False
        for j in range(len(self.tools)) if others is None else others:
            if j != index and collision.shapes_intersect(shape, pose, self.tools[j], self._poses[j], margin):
                return False
        return True

    def _check_owner(self) -> None:
        if getattr(self.solver, "owner", None) is not self:
            raise RuntimeError("this World's fields now hold another World's scene (Worlds of one capacity "
                               "share them, and so do two envs in one process): call clear() and rebuild "
                               "this one, give the other World another SimConfig.max_particles, or run "
                               "each env in its own process (e.g. gymnasium's AsyncVectorEnv)")

    def _check_tool(self, index: int) -> None:
        self._check_owner()
        if not (isinstance(index, (int, np.integer)) and 0 <= index < len(self.tools)):
            raise IndexError(f"no tool {index}: the world has {len(self.tools)} tool(s)")
