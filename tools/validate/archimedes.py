"""Archimedes: a ball floating in a tank sinks until the water it displaces weighs what it does,
so its submerged volume fraction equals its density ratio to the water.

Scene (world frame y-up, metres, floor y = 0): the tank is the world box, 0.3 m x 0.35 m x 0.3 m
(rounded down to whole spacings), water on a lattice `layers` (8) spacings deep, settled for
0.5 s; the ball (fluidsim's two-way coupled sphere) is then placed with its lowest point at the
surface, released at rest, left 3 s, and measured over a further 1 s (10 samples 0.1 s apart).

Submerged fraction: against the level the water's volume fills. N particles at the measured mean
density (each of volume 1/rest number density) spread over the tank's floor area, plus the ball's
submerged cap (the level solved by bracketing): the fraction is the cap's volume over the ball's. The
ball's speed at the end shows it is at rest, not passing through its depth.
"""
from __future__ import annotations

import math

import numpy as np

from .common import check_range, figure, save, tank_world

RATIOS = (0.2, 0.35, 0.5, 0.65, 0.8, 0.9)
"""Density ratios of the study (ball over water)."""
RADII = (0.03, 0.045)
"""Ball radii (m) of the study: 1.65 and 2.5 spacings at the default spacing."""
BOX, HEIGHT = 0.3, 0.35


def submerged_fraction(world, n: int, center_y: float, radius: float, area: float) -> float:
    """Submerged volume fraction of the ball whose centre is at height center_y (m), in water of n
    particles over a tank floor of `area` (m^2) at y = 0 (see the module docstring): the level L
    solves area L = water + cap(L), found by bracketing (the left side minus the right grows
    with L, by at least area - pi r^2 > 0)."""
    from scipy.optimize import brentq

    water = n / (world.derived.rest_density * float(world.particle_densities().mean()))
    bottom = center_y - radius

    def cap(level):
        d = min(max(level - bottom, 0.0), 2 * radius)
        return math.pi * d * d * (3 * radius - d) / 3

    ball = 4.0 / 3.0 * math.pi * radius ** 3
    level = brentq(lambda y: area * y - water - cap(y), 0.0, (water + ball) / area + 1e-9, xtol=1e-10)
    return cap(level) / ball


def run(ratio: float, radius: float, spacing: float | None = None, layers: int = 8,
        overrides: dict | None = None) -> dict:
    """One floating ball; lengths in m, times in s."""
    from fluidsim import SimConfig

    s = SimConfig(**(overrides or {})).spacing if spacing is None else float(spacing)
    check_range("archimedes", "density ratio", ratio, 0.1, 0.95, "below 0.1 the ball barely touches the water "
                "(less than a spacing submerged); above 0.95 it may rest on the floor")
    check_range("archimedes", "radius / spacing", radius / s, 1.0, 4.0, "a ball under one spacing is not resolved by "
                "the water; above 4 spacings it does not fit the default 8-layer tank")
    check_range("archimedes", "water depth / ball diameter", layers * s / (2 * radius), 1.0, 10.0,
                "the ball must be able to float clear of the floor")
    cols = int(BOX / s + 1e-6)
    box = cols * s
    world = tank_world((box, HEIGHT, box), s, overrides, cols * cols * layers)
    n = world.add_fluid_block((0.0, 0.0, 0.0), (box + 1e-7, layers * s + 1e-7, box + 1e-7))
    for _ in range(50):
        world.step()
    top = float(world.particle_positions()[:, 1].max()) + s / 2
    world.add_ball(radius, ratio, (box / 2, top + radius, box / 2))
    fracs = []
    for k in range(1, 401):   # 3 s to come to rest, then a sample every 0.1 s for 1 s
        world.step()
        if k > 300 and k % 10 == 0:
            fracs.append(submerged_fraction(world, n, float(world.ball_position()[1]), radius, box * box))
    return dict(ratio=ratio, radius=radius, spacing=s, particles=n, particles_kept=world.num_particles == n,
                fraction=float(np.mean(fracs)), fraction_spread=float(np.std(fracs)),
                speed=float(np.linalg.norm(world.ball_velocity())))


def study(ratios=RATIOS, radii=RADII, spacing: float | None = None, overrides: dict | None = None) -> list[dict]:
    return [run(r, rad, spacing, overrides=overrides) for rad in radii for r in ratios]


def summary(results: list[dict]) -> dict:
    errs = [abs(r["fraction"] - r["ratio"]) for r in results]
    return dict(archimedes_max_abs_err=float(max(errs)), archimedes_mean_abs_err=float(np.mean(errs)),
                archimedes_max_speed=float(max(r["speed"] for r in results)),
                archimedes_particles_kept=all(r["particles_kept"] for r in results))


def describe(results: list[dict]) -> str:
    rows = ", ".join(f"r={r['radius']:.3f} rho={r['ratio']:.2f}: {r['fraction']:.3f}" for r in results)
    s = summary(results)
    return (f"archimedes: submerged fraction max |err| {s['archimedes_max_abs_err']:.3f}, mean "
            f"{s['archimedes_mean_abs_err']:.3f}, ball speed at most {s['archimedes_max_speed']:.3f} m/s ({rows})")


def plot(results: list[dict], path) -> None:
    fig, ax = figure(1, (5, 4.5))
    for radius, marker in zip(sorted({r["radius"] for r in results}), "os^"):
        rows = [r for r in results if r["radius"] == radius]
        ax.errorbar([r["ratio"] for r in rows], [r["fraction"] for r in rows], yerr=[r["fraction_spread"] for r in rows],
                    fmt=marker, label=f"radius {radius * 100:.1f} cm")
    ax.plot([0, 1], [0, 1], "k:", label="Archimedes")
    ax.set(xlabel="density ratio ball / water", ylabel="submerged volume fraction", xlim=(0, 1), ylim=(0, 1),
           title="floating ball")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save(fig, path)
