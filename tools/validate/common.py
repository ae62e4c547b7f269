"""What every validation case shares: a World whose world box is the tank, checked overrides.

The tank is the world box from (0, 0, 0) to `size` (m): floor at y = 0, world frame y-up, the box's
walls act as ghost fluid (fluidsim.boundary) and hold particles half a spacing clear, as a new
user's `World(SimConfig(domain_lo=..., domain_hi=...))` would have it.
"""
from __future__ import annotations

from fluidsim import SimConfig, World

CASE_OWNED = ("spacing", "domain_lo", "domain_hi", "max_particles")
"""SimConfig fields a case sets itself (its geometry and capacity); overrides may not name them."""

CAPACITY = 12000
"""Particle capacity of every case's World unless it needs more (Worlds of one capacity and domain
share compiled kernels, so the cases compile once per tank and spacing)."""


def check_overrides(overrides: dict | None) -> dict:
    """SimConfig overrides for an experiment (e.g. {"iterations": 8}); the geometry is the case's."""
    overrides = dict(overrides or {})
    owned = sorted(set(overrides) & set(CASE_OWNED))
    if owned:
        raise ValueError(f"validation overrides may not set {owned}: each case sets its own spacing, tank "
                         "(world box) and capacity; pass the spacing as the case's argument")
    return overrides


def tank_world(size, spacing: float | None, overrides: dict | None, particles: int) -> World:
    """A World whose world box (0, 0, 0)..size (m) is the tank, at `spacing` (m; None: default)."""
    overrides = check_overrides(overrides)
    base = SimConfig(**overrides)
    cfg = base.replace(spacing=base.spacing if spacing is None else float(spacing), domain_lo=(0.0, 0.0, 0.0),
                       domain_hi=tuple(float(v) for v in size), max_particles=max(CAPACITY, int(particles)))
    return World(cfg)


def check_range(case: str, name: str, value: float, lo: float, hi: float, why: str) -> None:
    """Raise a ValueError naming the case, the argument, its supported range and why."""
    if not (lo <= value <= hi):
        raise ValueError(f"{case}: {name} = {value:.4g} is outside the supported range [{lo:.4g}, {hi:.4g}]: {why}")


def figure(ncols: int = 1, size=(5, 4)):
    """A matplotlib figure and its axes (one per column) on the file-only Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(1, ncols, figsize=size)


def save(fig, path) -> None:
    """Write the figure to `path` (PNG) and free it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
