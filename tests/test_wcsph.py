"""The weakly compressible SPH solver (SimConfig.solver = "wcsph", `fluidsim.wcsph`) against issue 19's
goals, in the validation cases (tools.validate) at the tasks' default spacing; and its config checks.

PBF's water at rest never stops moving (tests/test_validation.py holds that under xfail); this
solver's pressure force is the gradient of an energy, so its viscosity brings the water to rest.
World frame y-up, metres, seconds.
"""
import numpy as np
import pytest

from fluidsim import SimConfig, World
from fluidsim.ball import curvature_table
from tools.validate import archimedes, dambreak, tank

WCSPH = dict(solver="wcsph", substeps=32)
"""The solver at its defaults (sound speed 20 m/s, artificial viscosity 0.03, bulk viscosity
0.3 m^2/s) with the substeps its acoustic Courant limit asks for at dt = 0.01 s (28 or more)."""


@pytest.fixture(scope="module")
def at_rest():
    """Issue 19's tank (0.3 m square, 0.2 m deep, 2816 particles), settled 2 s, watched 0.5 s more."""
    return tank.hydrostatics(fill=0.2, settle=2.0, watch=0.5, overrides=WCSPH)


def test_water_comes_to_rest_within_2_s(at_rest):
    """Issue 19's goal: the largest particle speed below 0.01 m/s from 2 s after the release on
    (measured on AMD EPYC: from 1.88 s, 0.008 m/s at 2 s). PBF never gets there (0.12-0.16 m/s).
    The time is carried by the last few particles to settle, so it moves with the viscosity
    (alpha 0.04: 2.11 s) and may with a CPU's rounding; the median speed does not (0.001 m/s)."""
    r = at_rest
    assert r["particles_kept"]
    assert r["rest_time_s"] is not None and r["rest_time_s"] <= 2.0, (r["max_speed_at_settle"], r["max_speed_end"])


def test_interior_density_within_half_a_percent_and_still(at_rest):
    """Issue 19's density goal (measured 0.37%, the compression g h / c^2 of a 20 m/s sound speed
    averaged over the depth) with a particle spread far below PBF's 1% (measured 0.14%), the median
    speed while watched a thirtieth of PBF's 0.034 m/s (measured 0.001, held below 0.003) and the
    centre of mass still within 0.1 mm."""
    r = at_rest
    assert r["density_err"] <= 0.005, r["density_mean"]
    assert r["density_spread"] < 0.003, r["density_spread"]
    assert r["speed_percentiles"]["p50"] < 0.003, r["speed_percentiles"]
    assert r["com_drift_m"] < 1e-4, r["com_drift_m"]
    assert r["profile"][-1, 1] > r["profile"][0, 1]   # denser at depth: hydrostatic compression


def test_dam_break_front_and_energy():
    """The slab dam break (2048 particles) against Martin and Moyce: measured max |error| 15.5%
    (it leads by up to 15% at T ~ 1, where PBF leads by 11.5%), mean 5.7%, and -2.8% at T ~ 3
    (PBF -4.7%). Held to max 18%, mean 7%; the late front's speed below Ritter's frictionless limit
    and above 0.95 (measured 1.15), and the water loses a share of the energy it releases (7%) but
    makes none."""
    from tools.validate.reference import RITTER_FRONT_SPEED

    r = dambreak.run(overrides=WCSPH)
    mm = r["martin_moyce_1952"]
    assert r["particles_kept"]
    assert mm["max_rel_err"] < 0.18, mm["rel_err"]
    assert mm["mean_rel_err"] < 0.07, mm["rel_err"]
    assert 0.95 < r["front_speed_late"] < RITTER_FRONT_SPEED, r["front_speed_late"]
    assert 0.0 < r["energy_lost"] < 0.25, r["energy_lost"]


def test_the_slosh_is_not_damped_away():
    """The viscosity that brings still water to rest leaves the sloshing tank its swing: after one
    linear period it keeps 14% of its energy (PBF at its defaults 18%; an artificial viscosity of
    0.1 instead of 0.03 stops it, 2.5%). Held above 8%."""
    r = tank.slosh(overrides=WCSPH)
    assert r["particles_kept"]
    assert r["energy_kept_1period"] > 0.08, r["energy_kept_1period"]


@pytest.mark.parametrize("ratio, radius", [(0.2, 0.03), (0.9, 0.045)])
def test_archimedes_at_the_range_ends(ratio, radius):
    """The floating ball under WCSPH (its ghost fluid in the spiky kernel, its reaction from the
    pressure force): submerged fraction within 0.1 of the density ratio (measured 0.188 and 0.899)
    and at rest."""
    r = archimedes.run(ratio, radius, overrides=WCSPH)
    assert r["particles_kept"]
    assert abs(r["fraction"] - ratio) < 0.1, r["fraction"]
    assert r["speed"] < 0.05, r["speed"]


def _drop(cfg: SimConfig, steps: int = 20) -> np.ndarray:
    world = World(cfg)
    world.add_fluid_block((0.1, 0.05, 0.1), (0.25, 0.2, 0.25))
    for _ in range(steps):
        world.step()
    return world.particle_positions()


def test_same_config_same_result():
    """Two runs of one scene agree to the bit (every sum runs over a neighbour list in a fixed order)."""
    cfg = SimConfig(solver="wcsph", substeps=32, domain_lo=(0.0, 0.0, 0.0), domain_hi=(0.35, 0.5, 0.35),
                    max_particles=2000)
    assert np.array_equal(_drop(cfg), _drop(cfg))


def test_config_refuses_what_the_solver_cannot_run():
    """An unknown solver, a substep too long for the sound speed (naming the substeps needed) and
    a negative viscosity are refused."""
    with pytest.raises(ValueError, match="solver must be one of pbf, wcsph"):
        SimConfig(solver="sph")
    with pytest.raises(ValueError, match=r"set substeps >= 28"):
        SimConfig(solver="wcsph", substeps=2)
    with pytest.raises(ValueError, match="bulk_viscosity must be a non-negative"):
        SimConfig(solver="wcsph", substeps=32, bulk_viscosity=-1.0)
    with pytest.raises(ValueError, match="sound_speed must be a positive"):
        SimConfig(sound_speed=0.0)
    with pytest.raises(ValueError, match="kernel must be 'poly6' or 'spiky'"):
        curvature_table(0.03, 0.033, 8, kernel="cubic")


def test_pbf_datasets_still_match():
    """A PBF config records no WCSPH field at its default (SimConfig.OPTIONAL_PHYSICS), so datasets
    made before the solver option existed still match today's simulator."""
    assert not {"solver", "sound_speed", "artificial_viscosity", "bulk_viscosity"} & set(SimConfig().physics_dict())
    assert SimConfig(**WCSPH).physics_dict()["solver"] == "wcsph"


def test_the_pouring_demonstrator_pours_with_it():
    """Moving tools act on WCSPH's water as on PBF's: PourWater-3D's scripted demonstrator, tuned on
    PBF, succeeds on seed 0 with more than 0.75 of the water in the target (measured: seeds 0-4
    all succeed, mean fraction in the target 0.883 against PBF's 0.878)."""
    import tasks

    env = tasks.make("PourWater-3D", **{"sim.solver": "wcsph", "sim.substeps": 32})
    demo = env.unwrapped.demonstrator()
    obs, info = env.reset(seed=0)
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(demo(obs, info))
        done = terminated or truncated
    assert info["success"], info
    assert info["fraction_in_target"] > 0.75, info
