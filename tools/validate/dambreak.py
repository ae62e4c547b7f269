"""Dam break: a square column of water collapsing in a tank, against Martin and Moyce (1952) and
Koshizuka and Oka (1996).

Scene (world frame y-up, metres, floor y = 0): the tank is the world box, 5 a long in x, 1.5 a
high, `depth` wide in z; the column fills x in [0, a], y in [0, a] and the whole width, on a
cubic lattice at the case's spacing, at rest at t = 0. Two widths: "slab" (8 lattice layers, the
quasi-2D case of the experiments' narrow channels) and "3d" (a column a x a x a, a tank as wide).
With tank="tool" the tank is instead a BoxContainer tool of the same inner size (walls 0.02 m) in
the default world box, as the tasks' cups are: the tool's floor and walls apply
SimConfig.friction_rate (0 by default: free slip, as the world box's walls), and the case
`dambreak_tool_tasks` runs it at the tasks' rate (`task_friction_rate`).

Measures, dimensionless as the references are (`tools.validate.reference`):
- the leading front Z = (max particle x + spacing/2) / a against T = t sqrt(2 g / a): half a
  spacing is the extent of the foremost particle's cube of water, so Z = 1 at t = 0;
- the late front speed dZ/dT, a least-squares slope over T in `LATE_WINDOW` (the simulated front
  at every inner step there; Martin and Moyce's points there), against Ritter's shallow-water
  limit 2/sqrt(2) ~ 1.41 (`RITTER_FRONT_SPEED`) and against the speed of shallow water one
  particle deep (`one_layer_front_speed`), the thinnest layer particles of one spacing can form;
- the energy lost: the share of the potential energy released by the end of the run that is not
  kinetic energy then (0 for an ideal fluid before the front reaches the end wall);
- the residual height at the wall H = (max y + spacing/2) / a of the particles within 1.5 spacings
  of x = 0, against tau = t sqrt(g / a).
The front's error at each measured T in `FRONT_WINDOW` is (Z_sim - Z_ref) / Z_ref, Z_sim linearly
interpolated between the inner steps (every 0.01 s); negative: the simulated front lags.
"""
from __future__ import annotations

import math

import numpy as np

from .common import check_range, figure, save, tank_world
from .reference import (FRONT_REFERENCES, FRONT_WINDOW, LATE_WINDOW, MARTIN_MOYCE_FRONT, MARTIN_MOYCE_HEIGHT,
                        RITTER_FRONT_SPEED)

DEFAULT_SIDE = 16 * 0.01815
"""Column side a (m): 16 particles at the tasks' default spacing, 0.29 m."""
SIDE_RANGE = (0.05, 0.6)
"""Column sides (m) supported: Martin and Moyce's smallest column (1.125 in) to twice the default."""
PARTICLES_PER_SIDE = (6, 32)
"""a / spacing supported: below 6 the front is resolved to a sixth of a, coarser than the errors
measured; above 32 the 3D column has 32^3 ~ 33k particles, hours on a CPU."""
T_MAX = 3.6
"""Longest run (T = t sqrt(2g/a)): the tank is 5 a long, and the front (Z ~ 4.3 at T = 3.6 in the
measurements' trend) reaches the end wall at T ~ 4."""
RESOLUTION_PARTICLES = (8, 12, 16)
"""The resolution study: particles per column side (spacings a/8, a/12, a/16 = the default)."""


def slab_layers(cfg_factor: float) -> int:
    """Lattice layers of the slab: the world box must span 4 kernel radii on every axis (SimConfig)."""
    return max(8, int(math.ceil(4 * cfg_factor + 1e-9)))


TOOL_WALL = 0.02
"""Wall thickness (m) of the tank as a tool."""


def task_friction_rate() -> float:
    """SimConfig.friction_rate (1/s) of the tasks' water against their tools (PourWater-3D's task
    config; every task's is the same)."""
    from tasks import task_config

    return float(task_config("PourWater-3D")["sim"]["friction_rate"])


def run(spacing: float | None = None, side: float = DEFAULT_SIDE, width: str = "slab", t_max: float = 3.4,
        overrides: dict | None = None, tank: str = "world") -> dict:
    """Run one dam break; return its time series and figures (see the module docstring)."""
    from fluidsim import BoxContainer, SimConfig, World, make_pose

    from .common import check_overrides

    if width not in ("slab", "3d"):
        raise ValueError(f"dambreak: width must be 'slab' or '3d', got {width!r}")
    if tank not in ("world", "tool"):
        raise ValueError(f"dambreak: tank must be 'world' (the world box) or 'tool' (a BoxContainer), got {tank!r}")
    check_range("dambreak", "side (m)", side, *SIDE_RANGE, "the measured columns are 0.057 m and 0.146 m")
    base = SimConfig(**(overrides or {}))
    s = base.spacing if spacing is None else float(spacing)
    n_side = int(round(side / s))
    check_range("dambreak", "side / spacing", side / s, *PARTICLES_PER_SIDE,
                "below 6 particles a side the front is resolved coarser than the errors measured, above 32 "
                "the 3D column is ~33k particles")
    check_range("dambreak", "duration T = t sqrt(2g/a)", t_max, 0.5, T_MAX,
                "the tank is 5 a long: the front reaches its end wall at T ~ 4 (and the data end at 3.3)")
    a = n_side * s
    layers = slab_layers(base.kernel_radius_factor) if width == "slab" else n_side
    depth = layers * s
    if tank == "world":
        world = tank_world((5 * a, 1.5 * a, depth), s, overrides, n_side * n_side * layers)
        origin = np.zeros(3)
    else:
        cfg = SimConfig(**check_overrides(overrides)).replace(spacing=s)
        room = np.asarray(cfg.domain_hi) - np.asarray(cfg.domain_lo)
        if np.any(room[[0, 2]] < np.array([5 * a, depth]) + 2 * TOOL_WALL) or room[1] < 1.5 * a + TOOL_WALL:
            raise ValueError(f"dambreak: a tool tank of 5 a x 1.5 a x {depth:.3f} m (a = {a:.3f} m) does not fit the "
                             f"world box {cfg.domain_lo}..{cfg.domain_hi}")
        world = World(cfg)
        centre = np.asarray(cfg.domain_lo) + room / 2
        world.add_tool(BoxContainer(5 * a, depth, 1.5 * a, TOOL_WALL), make_pose(position=(centre[0], 0.0, centre[2])))
        origin = np.array([centre[0] - 2.5 * a, TOOL_WALL, centre[2] - depth / 2])   # the cavity's corner
    g = -world.cfg.gravity[1]
    n = world.add_fluid_block(origin, origin + np.array([a + 1e-7, a + 1e-7, depth + 1e-7]))
    scale_T, scale_tau = math.sqrt(2 * g / a), math.sqrt(g / a)
    steps = int(math.ceil(t_max / (world.cfg.dt * scale_T)))
    t, front, height = [0.0], [1.0], [1.0]
    potential0 = g * float(world.particle_positions()[:, 1].astype(np.float64).mean())
    for _ in range(steps):
        world.step()
        x = world.particle_positions() - origin
        t.append(world.time)
        front.append((x[:, 0].max() + s / 2) / a)
        wall = x[:, 0] < 1.5 * s
        height.append((x[wall, 1].max() + s / 2) / a if wall.any() else 0.0)
    t = np.array(t)
    v = world.particle_velocities().astype(np.float64)
    released = potential0 - g * float(world.particle_positions()[:, 1].astype(np.float64).mean())
    kinetic = float(0.5 * (v * v).sum(1).mean())
    out = dict(width=width, tank=tank, spacing=s, side=a, particles=n, layers=layers, particles_kept=world.num_particles == n,
               T=t * scale_T, Z=np.array(front), tau=t * scale_tau, H=np.array(height),
               energy_lost=(released - kinetic) / released if released > 0 else math.nan)
    for name, ref in FRONT_REFERENCES.items():
        out[name] = front_errors(out["T"], out["Z"], ref)
    out["front_speed_late"] = late_front_speed(out["T"], out["Z"])
    out["front_speed_one_layer"] = one_layer_front_speed(s, a)
    ref = MARTIN_MOYCE_HEIGHT
    inside = ref[:, 0] <= out["tau"][-1]
    out["height_max_abs_err"] = float(np.max(np.abs(np.interp(ref[inside, 0], out["tau"], out["H"])
                                                    - ref[inside, 1])))
    return out


def front_errors(T: np.ndarray, Z: np.ndarray, ref: np.ndarray) -> dict:
    """Relative front errors at the reference's times within FRONT_WINDOW (and within the run)."""
    lo, hi = FRONT_WINDOW
    pick = (ref[:, 0] >= lo) & (ref[:, 0] <= min(hi, T[-1]))
    if not pick.any():
        raise ValueError(f"dambreak: the run ends at T = {T[-1]:.2f}, before the first measured time {lo}")
    rel = (np.interp(ref[pick, 0], T, Z) - ref[pick, 1]) / ref[pick, 1]
    last = int(np.argmin(np.abs(ref[pick, 0] - 3.0)))
    return dict(T=ref[pick, 0], rel_err=rel, max_rel_err=float(np.max(np.abs(rel))),
                mean_rel_err=float(np.mean(np.abs(rel))), rel_err_T3=float(rel[last]), T3=float(ref[pick, 0][last]))


def late_front_speed(T: np.ndarray, Z: np.ndarray) -> float:
    """dZ/dT: the least-squares slope of Z(T) over LATE_WINDOW (NaN with fewer than 3 samples there)."""
    lo, hi = LATE_WINDOW
    pick = (T >= lo) & (T <= hi)
    return float(np.polyfit(T[pick], Z[pick], 1)[0]) if pick.sum() >= 3 else math.nan


MEASURED_LATE_SPEED = late_front_speed(MARTIN_MOYCE_FRONT[:, 0], MARTIN_MOYCE_FRONT[:, 1])
"""Martin and Moyce's front speed dZ/dT over LATE_WINDOW (their points there, ~1.4)."""


def one_layer_front_speed(spacing: float, side: float) -> float:
    """dZ/dT of Ritter's dam-break flow where it is one spacing deep: RITTER_FRONT_SPEED x
    (1 - sqrt(spacing / side)).

    Along Ritter's solution water of depth d moves at u = 2 sqrt(g a) - 2 sqrt(g d) (the Riemann
    invariant u + 2 sqrt(g d) = 2 sqrt(g a) of the still column). The ideal front is where d -> 0;
    particles of one spacing cannot form a layer thinner than one particle, and a single layer is
    below rest density (no neighbours above it), so the unilateral density constraint no longer
    pushes it and its particles coast at about the speed the flow had where it was one particle
    deep. The simulated late front runs at 1.04-1.12 times this speed (a/12 to a/8,
    docs/validation); it tends to Ritter's only as sqrt(spacing / side) -> 0."""
    return RITTER_FRONT_SPEED * (1.0 - math.sqrt(spacing / side))


def measurements_rel_diff() -> dict:
    """How far the two measured fronts are apart: Koshizuka and Oka's front scored against Martin
    and Moyce's as a simulated one is (`front_errors`: at Martin and Moyce's times in FRONT_WINDOW,
    within Koshizuka and Oka's span; signed, (Z_KO - Z_MM) / Z_MM)."""
    ko = FRONT_REFERENCES["koshizuka_oka_1996"]
    return front_errors(ko[:, 0], ko[:, 1], MARTIN_MOYCE_FRONT)


def resolution(overrides: dict | None = None, side: float = DEFAULT_SIDE, counts=RESOLUTION_PARTICLES) -> list[dict]:
    """The slab dam break at spacings side / count for each count (coarse to fine)."""
    return [run(spacing=side / c, side=side, width="slab", overrides=overrides) for c in counts]


def summary(result: dict, prefix: str = "dambreak") -> dict:
    """The JSON figures of one run."""
    mm, ko = result["martin_moyce_1952"], result["koshizuka_oka_1996"]
    return {f"{prefix}_front_max_rel_err": mm["max_rel_err"], f"{prefix}_front_mean_rel_err": mm["mean_rel_err"],
            f"{prefix}_front_rel_err_T3": mm["rel_err_T3"], f"{prefix}_koshizuka_oka_max_rel_err": ko["max_rel_err"],
            f"{prefix}_height_max_abs_err": result["height_max_abs_err"],
            f"{prefix}_front_speed_late": result["front_speed_late"],
            f"{prefix}_front_speed_one_layer": result["front_speed_one_layer"], f"{prefix}_energy_lost": result["energy_lost"],
            f"{prefix}_particles_kept": bool(result["particles_kept"])}


def describe(result: dict) -> str:
    mm, ko = result["martin_moyce_1952"], result["koshizuka_oka_1996"]
    return (f"dam break ({result['width']}, {result['tank']} tank, a = {result['side']:.3f} m, spacing {result['spacing']:.4f} m, "
            f"{result['particles']} particles): front vs Martin & Moyce max |err| {mm['max_rel_err']:.1%}, mean "
            f"{mm['mean_rel_err']:.1%}, at T = {mm['T3']:.2f} {mm['rel_err_T3']:+.1%}; vs Koshizuka & Oka max "
            f"{ko['max_rel_err']:.1%}; late front speed dZ/dT {result['front_speed_late']:.2f} (Martin & Moyce "
            f"{MEASURED_LATE_SPEED:.2f}, Ritter {RITTER_FRONT_SPEED:.2f}, shallow water one particle deep "
            f"{result['front_speed_one_layer']:.2f}); energy lost {result['energy_lost']:.0%} of "
            f"the released; wall height max |err| {result['height_max_abs_err']:.3f} a")


def plot(results: list[dict], path, title: str) -> None:
    """Front Z(T) and wall height H(tau) of each run against the measurements."""
    from .reference import KOSHIZUKA_OKA_FRONT, MARTIN_MOYCE_FRONT

    fig, (ax1, ax2) = figure(2, (10, 4))
    for r in results:
        label = f"{r['width']}, a/{r['side'] / r['spacing']:.0f} ({r['particles']} particles)"
        ax1.plot(r["T"], r["Z"], label=label)
        ax2.plot(r["tau"], r["H"], label=label)
    ax1.plot(*MARTIN_MOYCE_FRONT.T, "ko", label="Martin & Moyce 1952")
    ax1.plot(*KOSHIZUKA_OKA_FRONT.T, "ks", mfc="none", label="Koshizuka & Oka 1996")
    ax2.plot(*MARTIN_MOYCE_HEIGHT.T, "ko", label="Martin & Moyce 1952")
    ax1.set(xlabel="T = t sqrt(2g/a)", ylabel="front Z = x/a", title=title)
    ax2.set(xlabel="tau = t sqrt(g/a)", ylabel="height at the wall H = h/a", title="residual column")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    save(fig, path)


def plot_resolution(results: list[dict], path) -> None:
    """Max and mean front error against the spacing (log-log), and the late front speed against
    the spacing beside the speed of shallow water one particle deep."""
    s = [r["spacing"] for r in results]
    fig, (ax, ax2) = figure(2, (10, 4))
    ax2.plot(s, [r["front_speed_late"] for r in results], "o-", label="simulated, dZ/dT over T in [2, 3.15]")
    fine = np.linspace(0.0, max(s), 100)
    ax2.plot(fine, [one_layer_front_speed(f, results[0]["side"]) for f in fine], "k--",
             label="shallow water one spacing deep")
    ax2.axhline(MEASURED_LATE_SPEED, color="k", ls=":", label="Martin & Moyce 1952")
    ax2.axhline(RITTER_FRONT_SPEED, color="0.5", ls="-.", label="Ritter (ideal front)")
    ax2.set(xlabel="spacing (m)", ylabel="late front speed dZ/dT", title="late front speed", xlim=(0, None))
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=7)
    ax.loglog(s, [r["martin_moyce_1952"]["max_rel_err"] for r in results], "o-", label="max |error|")
    ax.loglog(s, [r["martin_moyce_1952"]["mean_rel_err"] for r in results], "s-", label="mean |error|")
    ax.axhline(0.05, color="k", ls=":", label="goal 5%")
    ax.set(xlabel="spacing (m)", ylabel="front error vs Martin & Moyce", title="dam break (slab): resolution")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    save(fig, path)
