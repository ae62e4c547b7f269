"""`SimConfig`: every tunable of the PBF simulator, with its unit, and the constants derived from it.

Defaults match the water of SoftGym's FleX scenes (rest spacing 0.55 x 0.033 m, inner step 0.01 s,
2 substeps, 4 solver iterations). Derived constants - rest density, the relaxation epsilon and the
s_corr strength - come from a lattice sum of the kernel at the rest spacing (`derived()`), so they
follow the spacing and kernel radius instead of being typed in.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, fields

import numpy as np

from .configtools import build


WCSPH_CFL = 0.4
"""Largest substep_dt x sound_speed / spacing the WCSPH solver accepts (an acoustic Courant
number; 0.34 at its defaults with 32 substeps)."""

SOLVERS = ("pbf", "wcsph")

KERNEL_RADIUS_FACTOR_MAX = 3.5
"""Largest kernel_radius_factor the ghost-fluid density is exact for: it sums the lattice planes at
(k + 1/2) spacings behind a surface for k = 0, 1, 2 (fluidsim.boundary), all planes within h while
h <= 3.5 spacings."""


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings. Lengths in metres, times in seconds, world frame y-up, floor at y = 0."""

    arch: str = field(default_factory=lambda: os.environ.get("FLUIDSIM_ARCH", "cpu"))
    """Taichi backend: "cpu" (default), "cuda" or "gpu". Env var FLUIDSIM_ARCH sets the default."""
    spacing: float = 0.01815
    """Rest distance between particles (m); FleX radius 0.033 x 0.55."""
    kernel_radius_factor: float = 1.0 / 0.55
    """Kernel support h divided by the spacing (h = 0.033 m at the defaults, FleX's radius); in
    (1, 3.5]. Above 1 so that the rest lattice has neighbours within h (the lattice gradient sum,
    which scales epsilon and s_corr, is zero otherwise); at most 3.5 because the ghost-fluid density
    (`Boundary.ghost_density`) sums the three lattice planes at 0.5, 1.5 and 2.5 spacings behind a
    surface, which is every plane within h only while the fourth, at 3.5 spacings, is beyond it."""
    dt: float = 0.01
    """Inner step (s): one `World.step()`; tool poses are set once per inner step."""
    substeps: int = 2
    """PBF substeps per inner step; tool poses are interpolated across them."""
    iterations: int = 4
    """Density-constraint iterations per substep."""
    gravity: tuple[float, float, float] = (0.0, -9.8, 0.0)
    """Gravity (m/s^2), world frame."""
    overrelaxation: float = 1.2
    """Jacobi over-relaxation factor of each iteration's position correction, in (0, 2) (1: plain
    PBF). With 4 iterations plain PBF leaves water at rest 0.74% denser than rho0 (compressed by
    its weight); 1.2 leaves 0.40% at no cost, as 8 plain iterations would (1.3: 0.35%, more
    jitter; 1.6 is unstable). docs/validation/README.md has the study."""
    relaxation: float = 0.01
    """Constraint-force-mixing epsilon as a fraction of the rest-lattice sum |grad C|^2 (no unit)."""
    scorr_k: float = 0.001
    """Tensile-instability term strength as a fraction of the rest-lattice lambda scale (no unit)."""
    scorr_n: int = 4
    """Exponent of the s_corr term, 1 to 15 (Macklin and Mueller 2013 use 4). Compiled into the
    correction kernel (its power unrolled into a few products instead of a pow call in the
    innermost loop), so a config with another exponent compiles that kernel once more."""
    scorr_dq: float = 0.3
    """Reference distance of s_corr as a fraction of h (Macklin and Mueller: 0.1-0.3)."""
    xsph_viscosity: float = 0.01
    """XSPH velocity smoothing c (no unit): v_i += c sum_j (v_j - v_i) W_ij / rho0."""
    vorticity_epsilon: float = 0.01
    """Vorticity-confinement strength (m/s): acceleration eps (N x omega) with omega in 1/s; 0 disables."""
    cohesion: float = 0.0
    """Optional cohesion spring rate (1/s^2) pulling neighbours toward the rest spacing; 0 disables."""
    unilateral_density: bool = True
    """Clamp the density constraint to C >= 0 (only push apart): no clumping at free surfaces."""
    warm_start: float = 0.0
    """Fraction beta in [0, 1] of each particle's density multiplier, summed over the last
    substep's iterations, that the next substep applies before its own (`PBFSolver.
    apply_warm_start`); 0 is plain PBF, where every substep rebuilds the pressure from the
    compression. 0.5 with overrelaxation 1.0 cuts the motion of water at rest by about a third
    at the same density and dam break; above ~0.6 the water overshoots and jitters more
    (docs/validation/README.md)."""
    solver: str = "pbf"
    """The fluid solver: "pbf" (Position Based Fluids, `fluidsim.pbf`; the tasks') or "wcsph"
    (weakly compressible SPH in conservative form, `fluidsim.wcsph`: one explicit step per
    substep, so it needs about 30 substeps per inner step; see sound_speed). Choose it before the
    scene is built: `World.add_ball` tabulates the ball's ghost fluid for the solver's kernel."""
    sound_speed: float = 20.0
    """WCSPH only: the numerical sound speed c (m/s) of p = rho0 c^2 max(rho/rho0 - 1, 0). Water
    d deep is compressed by about g d / c^2 at its floor (0.5% for 0.2 m at 20 m/s); the substep
    must satisfy substep_dt <= WCSPH_CFL x spacing / c."""
    artificial_viscosity: float = 0.03
    """WCSPH only: Monaghan's artificial viscosity alpha (no unit), on approaching pairs."""
    bulk_viscosity: float = 0.3
    """WCSPH only: kinematic bulk viscosity zeta (m^2/s), a pressure -rho0 zeta div(v) where the
    water is compressed: it damps the acoustic modes that a 20 m/s sound speed gives a tank of
    water (water's own, at 1500 m/s, are far smaller), not the flow, which is divergence-free."""
    collision_distance_factor: float = 0.5
    """Particles are kept this many spacings away from solid surfaces."""
    friction_rate: float = 0.0
    """Rate (1/s) at which a particle's tangential velocity relative to a tool decays while it is
    within the contact band: each substep keeps exp(-friction_rate x substep dt) of it, so a
    contact's friction per second is the same at any substep count. 0 (free slip), like the world
    box's walls: water's viscous boundary layer (about sqrt(nu t), 1 mm after a second) is far
    thinner than a particle, so the particles beside a wall slide. A dam break in a tool tank runs
    10% behind the frictionless one at T ~ 3 already at 2/s (docs/validation/README.md)."""
    restitution: float = 0.0
    """Fraction of the normal velocity kept when a particle hits a solid (0..1)."""
    water_density: float = 1000.0
    """Physical density of the fluid (kg/m^3): sets particle mass = density x spacing^3."""
    domain_lo: tuple[float, float, float] = (-0.6, 0.0, -0.6)
    """Lower corner of the world box (m). y must be 0: the floor."""
    domain_hi: tuple[float, float, float] = (1.4, 1.4, 0.6)
    """Upper corner of the world box (m). No particle or ball ever leaves it."""
    max_particles: int = 12000
    """Capacity of the particle fields; a scene may use any count up to it (runtime value)."""
    max_neighbors: int = 96
    """Capacity of each particle's neighbour list (FleX used 96); overflow raises. On the CPU keep it
    at most 96: the neighbour loops' vector code is tuned for list capacities below 128
    (`fluidsim.neighbors`; capacities are multiples of 32); more works, slower."""
    cells_per_kernel_radius: int = 1
    """Neighbour-grid cells per kernel radius. 1: cells of side h, which the list build's groups of
    one cell's particles suit best (`fluidsim.neighbors`); 2 checks fewer candidates per group,
    (5/6)^3 ~ 58% of them, but in 25 shorter cell ranges instead of 9, and groups of ~1 particle."""
    serial_max_particles: int = 700
    """On the CPU, scenes of at most this many particles run every loop of a substep on one thread:
    a parallel loop costs tens of microseconds of thread wake-ups, a substep has a dozen, and below
    about this count one core finishes a loop in less time (docs/performance.md). 0: always in
    parallel. Results do not depend on it (every loop writes per-particle slots)."""
    max_tools: int = 4
    """Capacity of the kinematic tool table."""
    mesh_voxels: int = 72 ** 3
    """Capacity (cells) of the voxel storage shared by all mesh SDFs."""

    def __post_init__(self) -> None:
        for name in ("spacing", "kernel_radius_factor", "dt", "water_density", "scorr_dq"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"SimConfig.{name} must be a positive finite number, got {value!r}")
        for name in ("substeps", "iterations", "max_particles", "max_neighbors", "max_tools", "cells_per_kernel_radius",
                     "mesh_voxels", "scorr_n"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value > 0):
                raise ValueError(f"SimConfig.{name} must be a positive integer, got {value!r}")
        if not (isinstance(self.serial_max_particles, int) and self.serial_max_particles >= 0):
            raise ValueError(f"SimConfig.serial_max_particles must be a non-negative integer, "
                             f"got {self.serial_max_particles!r}")
        if not (1.0 < self.kernel_radius_factor <= KERNEL_RADIUS_FACTOR_MAX):
            raise ValueError(f"SimConfig.kernel_radius_factor must lie in (1, {KERNEL_RADIUS_FACTOR_MAX}], got "
                             f"{self.kernel_radius_factor!r}: at 1 or less the rest lattice has no neighbour "
                             f"within h; above {KERNEL_RADIUS_FACTOR_MAX} the ghost-fluid wall density's three "
                             "lattice planes (at 0.5, 1.5, 2.5 spacings) miss planes within h")
        if self.scorr_n > 15:
            raise ValueError(f"SimConfig.scorr_n must be at most 15, got {self.scorr_n}")
        for name in ("relaxation", "scorr_k", "xsph_viscosity", "vorticity_epsilon", "cohesion",
                     "collision_distance_factor", "friction_rate"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"SimConfig.{name} must be a non-negative finite number, got {value!r}")
        if not (isinstance(self.overrelaxation, (int, float)) and 0.0 < self.overrelaxation < 2.0):
            raise ValueError(f"SimConfig.overrelaxation must lie in (0, 2), got {self.overrelaxation!r}")
        if not (isinstance(self.warm_start, (int, float)) and 0.0 <= self.warm_start <= 1.0):
            raise ValueError(f"SimConfig.warm_start must lie in [0, 1], got {self.warm_start!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"SimConfig.solver must be one of {', '.join(SOLVERS)}; got {self.solver!r}")
        if not (isinstance(self.sound_speed, (int, float)) and math.isfinite(self.sound_speed) and self.sound_speed > 0):
            raise ValueError(f"SimConfig.sound_speed must be a positive finite number, got {self.sound_speed!r}")
        for name in ("artificial_viscosity", "bulk_viscosity"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"SimConfig.{name} must be a non-negative finite number, got {value!r}")
        if self.solver == "wcsph":
            courant = self.dt / self.substeps * self.sound_speed / self.spacing
            if courant > WCSPH_CFL:
                need = math.ceil(self.dt * self.sound_speed / (WCSPH_CFL * self.spacing))
                raise ValueError(f"SimConfig: solver 'wcsph' takes one explicit step per substep, and "
                                 f"substep_dt x sound_speed / spacing = {courant:.3g} exceeds its limit "
                                 f"{WCSPH_CFL} (sound crosses more of a spacing per step than is stable): "
                                 f"set substeps >= {need} for dt = {self.dt} s, sound_speed = {self.sound_speed} "
                                 f"m/s and spacing = {self.spacing} m")
        if not (0.0 <= self.restitution <= 1.0):
            raise ValueError(f"SimConfig.restitution must lie in [0, 1], got {self.restitution!r}")
        if self.arch not in ("cpu", "cuda", "gpu", "vulkan", "metal"):
            raise ValueError(f"SimConfig.arch must be one of cpu, cuda, gpu, vulkan, metal; got {self.arch!r}")
        lo, hi = np.asarray(self.domain_lo, float), np.asarray(self.domain_hi, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise ValueError("SimConfig.domain_lo and domain_hi must be 3 finite numbers each")
        if lo[1] != 0.0:
            raise ValueError(f"SimConfig.domain_lo[1] must be 0 (the floor), got {lo[1]}")
        if np.any(hi - lo < 4 * self.kernel_radius):
            raise ValueError(f"SimConfig domain {tuple(lo)}..{tuple(hi)} is smaller than 4 kernel radii")

    @classmethod
    def from_dict(cls, values: dict, where: str = "SimConfig.") -> "SimConfig":
        """Build from a mapping (YAML) by the project's configuration mechanism
        (fluidsim.configtools.build): an unknown key raises and lists the valid ones, values are
        checked against the field types (lists become tuples); `where` prefixes the keys in errors."""
        return build(cls, values, where)

    def replace(self, **changes) -> "SimConfig":
        """A copy with some fields changed (the same checks as from_dict and the constructor)."""
        return build(type(self), {**{f.name: getattr(self, f.name) for f in fields(self)}, **changes}, "SimConfig.")

    EXECUTION_ONLY = ("arch", "serial_max_particles")
    """Fields that choose where and how the kernels run, not what they compute."""

    OPTIONAL_PHYSICS = {"warm_start": 0.0, "solver": "pbf", "sound_speed": 20.0, "artificial_viscosity": 0.03,
                        "bulk_viscosity": 0.3}
    """Solver options added after datasets began to record every field, each with the value at
    which the solver computes what it did before the option existed."""

    def physics_dict(self) -> dict:
        """Every field but EXECUTION_ONLY, tuples as lists (JSON): what a dataset records of the
        simulator it was made with, so that one made with other physics (another default, too) is
        told apart. An OPTIONAL_PHYSICS field at its former value is left out, so a dataset made
        before the option existed still matches a simulator that leaves it off."""
        values = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in self.EXECUTION_ONLY}
        return {name: list(v) if isinstance(v, tuple) else v for name, v in values.items()
                if not (name in self.OPTIONAL_PHYSICS and v == self.OPTIONAL_PHYSICS[name])}

    # --- derived quantities -------------------------------------------------------------------
    @property
    def kernel_radius(self) -> float:
        """Kernel support h (m)."""
        return self.spacing * self.kernel_radius_factor

    @property
    def substep_dt(self) -> float:
        return self.dt / self.substeps

    @property
    def particle_mass(self) -> float:
        """Mass of one particle (kg): a cube of fluid of side `spacing`."""
        return self.water_density * self.spacing ** 3

    @property
    def collision_distance(self) -> float:
        """Distance (m) particles keep from solid surfaces."""
        return self.collision_distance_factor * self.spacing

    def derived(self) -> "DerivedConstants":
        return DerivedConstants.from_config(self)


def poly6(r2: np.ndarray, h: float) -> np.ndarray:
    """Poly6 kernel W(r) = 315/(64 pi h^9) (h^2 - r^2)^3 for r < h (1/m^3); numpy reference."""
    out = np.where(r2 < h * h, (h * h - r2) ** 3, 0.0)
    return 315.0 / (64.0 * math.pi * h ** 9) * out


def spiky(r: np.ndarray, h: float) -> np.ndarray:
    """Spiky kernel W(r) = 15/(pi h^6) (h - r)^3 for r < h (1/m^3); numpy reference."""
    return np.where(r < h, 15.0 / (math.pi * h ** 6) * np.maximum(h - r, 0.0) ** 3, 0.0)


def spiky_grad_norm(r: np.ndarray, h: float) -> np.ndarray:
    """|grad W_spiky(r)| = 45/(pi h^6) (h - r)^2 for 0 < r < h (1/m^4); numpy reference."""
    return np.where((r > 0) & (r < h), 45.0 / (math.pi * h ** 6) * (h - r) ** 2, 0.0)


@dataclass(frozen=True)
class DerivedConstants:
    """Constants that follow from the spacing and kernel radius (computed by a lattice sum).

    rest_density: sum_j W(x_j) over a cubic lattice at the rest spacing, self included (1/m^3;
        the solver works with number density, so the constraint is C = rho / rest_density - 1).
    lattice_grad_sq: sum_k |grad_k C|^2 for a particle inside that lattice (1/m^2): the scale of
        the PBF denominator. epsilon = relaxation x it; s_corr strength = scorr_k / it (m^2).
    boundary_scale: the poly6 ghost planes' scale (`Boundary.ghost_density`, no unit).
    rest_density_spiky, spiky_planes: the spiky kernel's lattice rest density (1/m^3) and its
        ghost planes' constant (1/m^8), for the WCSPH solver (`fluidsim.wcsph`).
    """

    kernel_radius: float
    rest_density: float
    lattice_grad_sq: float
    epsilon: float
    scorr_strength: float
    scorr_w_dq: float
    boundary_scale: float
    rest_density_spiky: float
    spiky_planes: float

    @classmethod
    def from_config(cls, cfg: SimConfig) -> "DerivedConstants":
        h, s = cfg.kernel_radius, cfg.spacing
        n = int(math.ceil(h / s)) + 1
        grid = np.arange(-n, n + 1) * s
        offsets = np.stack(np.meshgrid(grid, grid, grid, indexing="ij"), -1).reshape(-1, 3)
        r2 = np.sum(offsets ** 2, axis=1)
        r = np.sqrt(r2)
        rest_density = float(np.sum(poly6(r2, h)))
        grad = spiky_grad_norm(r, h)[:, None] * np.divide(offsets, r[:, None], out=np.zeros_like(offsets),
                                                          where=r[:, None] > 0)
        grad_i = grad.sum(axis=0)  # ~0 by symmetry
        lattice_grad_sq = float((np.sum(grad ** 2) + np.sum(grad_i ** 2)) / rest_density ** 2)
        w_dq = float(poly6(np.array((cfg.scorr_dq * h) ** 2), h))
        # Solid boundaries act as ghost fluid: lattice planes integrated analytically. Scale them
        # so that planes at every spacing sum to the lattice rest density (consistency at walls).
        z = np.arange(-n, n + 1) * s
        planes = np.where(np.abs(z) < h, math.pi * 315.0 / (64.0 * math.pi * h ** 9) * (h * h - z * z) ** 4
                          / (4.0 * s * s), 0.0)
        boundary_scale = rest_density / float(planes.sum())
        # The same for the spiky kernel's density (the WCSPH solver's): its lattice sum, and the
        # constant of its plane integral 30 / (h^6 s^2) (h u^4 / 4 - u^5 / 5), u = h - |z|, scaled
        # so that planes at every spacing sum to that rest density.
        rest_density_spiky = float(np.sum(spiky(r, h)))
        u = np.maximum(h - np.abs(z), 0.0)
        spiky_planes = 30.0 / (h ** 6 * s * s)
        spiky_planes *= rest_density_spiky / float(np.sum(spiky_planes * (h * u ** 4 / 4 - u ** 5 / 5)))
        return cls(kernel_radius=h, rest_density=rest_density, lattice_grad_sq=lattice_grad_sq,
                   epsilon=cfg.relaxation * lattice_grad_sq,
                   scorr_strength=cfg.scorr_k / lattice_grad_sq, scorr_w_dq=w_dq,
                   boundary_scale=boundary_scale, rest_density_spiky=rest_density_spiky,
                   spiky_planes=spiky_planes)
