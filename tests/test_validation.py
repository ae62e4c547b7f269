"""Physics against experiments (tools.validate): the dam break against Martin and Moyce (1952),
water at rest, Archimedes, at coarse sizes; the full study is `slow`.

Two kinds of test. Where the simulator meets issue 19's goal, the test holds it there. Where it
does not yet, the goal's own tolerance is asserted under `xfail(strict=True)` with the measured
figure in the reason, so that the test flips to a failure (XPASS) the day a fix reaches the goal,
and the marker must then go; a companion test pins today's figure with a margin so that a
regression is caught meanwhile. World frame y-up, metres, seconds, floor y = 0.
"""
import json

import numpy as np
import pytest

from tools.validate import archimedes, cli, dambreak, tank


@pytest.fixture(scope="module")
def slab():
    """The slab dam break (8 layers, column side 0.29 m = 16 spacings) at the tasks' default
    spacing, to T = 3.4: 2048 particles, about 15 s."""
    return dambreak.run()


@pytest.fixture(scope="module")
def water_at_rest():
    """The issue's case, watched for less: water 0.2 m (11 layers) deep in the 0.3 m square tank
    (0.29 m: whole spacings), settled 2 s and watched 0.5 s more (2816 particles, about 10 s).
    Shallower water would not do: the residual compression grows with depth (under 0.5% at 0.13 m)."""
    return tank.hydrostatics(fill=0.2, settle=2.0, watch=0.5)


def test_dambreak_front_today(slab):
    """Today's front against Martin and Moyce's square column (measured: max |error| 11.5% where
    the simulated front leads, at T ~ 1.2, mean 5.1%, -5% behind at T ~ 3): held to
    max 15%, mean 7%, and still behind at T ~ 3. The margins (4 and 2 points) are above the
    figures' change with one more solver iteration (about 1 point, docs/validation/README.md), so
    they fail on a real regression, not on a reordering. Against Koshizuka and Oka's experiment
    (measured 6.4%) the same 15%. No particle is lost."""
    mm, ko = slab["martin_moyce_1952"], slab["koshizuka_oka_1996"]
    assert slab["particles_kept"]
    assert mm["max_rel_err"] < 0.15, mm["rel_err"]
    assert mm["mean_rel_err"] < 0.07, mm["rel_err"]
    assert mm["rel_err_T3"] < 0.0, mm["rel_err"]
    assert ko["max_rel_err"] < 0.15, ko["rel_err"]
    assert np.all(np.diff(slab["Z"]) >= -1e-6)   # the front never recedes before it reaches the end wall


def test_dambreak_late_front_speed_today(slab):
    """The late front's speed dZ/dT over T in [2, 3.15] (measured 1.11; Martin and Moyce 1.43,
    Ritter's frictionless shallow-water limit 1.41): below Ritter's limit, which no real or
    simulated front may pass without making energy, and above 0.95, so that a solver change that
    slows it further is seen (every SimConfig setting tried gives 1.11-1.16, docs/validation)."""
    from tools.validate.reference import RITTER_FRONT_SPEED

    assert 0.95 < slab["front_speed_late"] < RITTER_FRONT_SPEED, slab["front_speed_late"]
    # energy: the water keeps most of what it releases (measured: 13% lost), and makes none
    assert 0.0 < slab["energy_lost"] < 0.25, slab["energy_lost"]


def test_late_front_runs_at_the_speed_of_water_one_particle_deep(slab):
    """The late front's lag is the particles' size: shallow water one spacing deep moves at
    sqrt(2) (1 - sqrt(s / a)) = 1.06 (a/16), and the simulated front runs just above it (measured
    1.12: the coasting tip keeps a little more), far below Martin and Moyce's 1.43. Held to within
    [1.0, 1.15] x that speed; at a/8 and a/12 the measured ratios are 1.12 and 1.04
    (docs/validation/README.md)."""
    ratio = slab["front_speed_late"] / slab["front_speed_one_layer"]
    assert abs(slab["front_speed_one_layer"] - np.sqrt(2) * 0.75) < 1e-9   # a = 16 spacings
    assert 1.0 <= ratio <= 1.15, (slab["front_speed_late"], slab["front_speed_one_layer"])


def test_the_two_measured_fronts_differ_by_more_than_the_goal():
    """Koshizuka and Oka's front against Martin and Moyce's at Martin and Moyce's times: +7.1% at
    T = 1.19 (ahead, as the simulated front), -8.8% at T = 2.65 (behind): the two experiments are
    further apart than the 5% goal asks of the simulator."""
    apart = dambreak.measurements_rel_diff()
    assert abs(apart["max_rel_err"] - 0.088) < 0.002
    assert apart["rel_err"].max() > 0.07 and apart["rel_err"].min() < -0.085


def test_late_front_speed_is_the_slope_over_the_late_window():
    """A front advancing as Z = 1 + 1.3 T has slope 1.3 whatever it did before T = 2; Martin and
    Moyce's points give ~1.43, close to Ritter's 1.41 (their late front is the ideal one)."""
    T = np.linspace(0.0, 3.4, 200)
    Z = np.where(T < 2.0, 1.0 + 3.0 * T * T, 1.0 + 1.3 * T)
    assert abs(dambreak.late_front_speed(T, Z) - 1.3) < 1e-9
    assert abs(dambreak.MEASURED_LATE_SPEED - 1.425) < 0.01
    assert np.isnan(dambreak.late_front_speed(T[:50], Z[:50]))   # the run ends before the window


@pytest.mark.xfail(strict=True, reason="issue 19 goal not met: the front's max error against Martin & Moyce is "
                                       "11.5% (leads by 9-12% at T = 0.84-1.43, lags ~5% at T = 2.8-3.1)")
def test_dambreak_front_within_5_percent_of_martin_moyce(slab):
    """Issue 19's goal: the front within 5% of Martin and Moyce at every measured T in [0.4, 3.3]
    at the tasks' default spacing (5% of Z ~ 3 is 0.15 a = 2.4 spacings: resolved)."""
    assert slab["martin_moyce_1952"]["max_rel_err"] <= 0.05, slab["martin_moyce_1952"]["rel_err"]


def test_water_at_rest_today(water_at_rest):
    """Today's water at rest: interior density within 1.5% of rest (the existing tank test's bound;
    4 iterations leave a residual compression), the particle count kept, the centre of mass
    still within 1 mm (0.05 spacing) over the last 0.5 s, and the largest speed under 0.2 m/s (a
    drop from 2 mm, not a flow)."""
    r = water_at_rest
    assert r["particles_kept"]
    assert r["density_err"] < 0.015, r["density_mean"]
    assert r["com_drift_m"] < 1e-3, r["com_drift_m"]
    assert r["max_speed_end"] < 0.2, r["max_speed_end"]
    assert r["profile"][-1, 1] > r["profile"][0, 1]   # denser at depth: hydrostatic compression, not noise


def test_rest_motion_is_a_particle_scale_noise(water_at_rest):
    """The motion's figures the issue's rest goal is read from (docs/validation/README.md): the
    median speed well below the 99th percentile, which is at most the largest (measured 0.034 /
    0.113 / 0.125 m/s), and each interior particle's density spread about the mean by about 1%
    (measured 1.03%; held within 0.3-2%: it is what the solver leaves per particle, larger than
    the mean error, and a solver change that halves or doubles it should be noticed)."""
    r = water_at_rest
    p50, p99 = r["speed_percentiles"]["p50"], r["speed_percentiles"]["p99"]
    assert 0.0 < p50 < 0.5 * p99 <= r["vmax"][r["t"] > r["settle"] + 1e-9].max() + 1e-9, (p50, p99)
    assert 0.003 < r["density_spread"] < 0.02, r["density_spread"]
    assert r["density_spread"] > r["density_err"]


def test_interior_density_within_half_a_percent(water_at_rest):
    """Issue 19's goal: mean interior density within 0.5% of rest (measured 0.39% at 2 s with the
    default over-relaxation 1.2; plain PBF at 4 iterations leaves 0.72%)."""
    assert water_at_rest["density_err"] <= 0.005, water_at_rest["density_mean"]


@pytest.mark.xfail(strict=True, reason="issue 19 goal not met by PBF: particles deep in the tank still move at up "
                                       "to 0.12-0.15 m/s after 2 s of settling (never below 0.01 m/s within 4 s)")
def test_water_comes_to_rest_within_2_s(water_at_rest):
    """Issue 19's goal: the largest particle speed below 0.01 m/s from 2 s after the release on. PBF,
    the tasks' solver, misses it; the WCSPH solver meets it (tests/test_wcsph.py)."""
    r = water_at_rest
    assert r["rest_time_s"] is not None and r["rest_time_s"] <= 2.0, (r["max_speed_at_settle"], r["max_speed_end"])


WARM_START = dict(warm_start=0.5, overrelaxation=1.0)
"""The warm start the validation study measured (docs/validation/README.md)."""


def test_warm_start_quiets_the_rest_motion_and_keeps_the_dam_break(water_at_rest, slab):
    """SimConfig.warm_start carries half of each substep's density multipliers (the pressure) into
    the next, so its iterations correct only what changed: against the defaults (measured over the
    0.5 s watched: speed 99th percentile 0.061 against 0.114 m/s, interior density spread 0.62%
    against 1.17%, mean density error 0.41% against 0.48%) the water at rest moves less, held to
    below 0.75 x the defaults' figures with the density goal kept; the dam-break front is unchanged
    (measured 11.9% / 5.2% against 11.5% / 5.1%), held to within 1.5 points of the defaults'."""
    warm = tank.hydrostatics(fill=0.2, settle=2.0, watch=0.5, overrides=WARM_START)
    plain = water_at_rest
    assert warm["particles_kept"]
    assert warm["speed_percentiles"]["p99"] < 0.75 * plain["speed_percentiles"]["p99"], \
        (warm["speed_percentiles"], plain["speed_percentiles"])
    assert warm["density_spread"] < 0.75 * plain["density_spread"], (warm["density_spread"], plain["density_spread"])
    assert warm["density_err"] <= 0.005, warm["density_mean"]
    front = dambreak.run(overrides=WARM_START)["martin_moyce_1952"]
    today = slab["martin_moyce_1952"]
    assert abs(front["max_rel_err"] - today["max_rel_err"]) < 0.015, (front["rel_err"], today["rel_err"])
    assert abs(front["mean_rel_err"] - today["mean_rel_err"]) < 0.015, (front["rel_err"], today["rel_err"])


def test_a_tool_tank_slides_like_the_world_box(slab):
    """The same dam break in a BoxContainer tool tank at the default free slip (SimConfig
    friction_rate 0) runs like the world box's frictionless ghost walls: the front at T ~ 3 within
    3 points of theirs (measured -6.3% against -5.1%; with the former default friction of 20% of
    the tangential velocity per substep it lagged by -23%)."""
    tool = dambreak.run(tank="tool")
    assert tool["particles_kept"]
    assert abs(tool["martin_moyce_1952"]["rel_err_T3"] - slab["martin_moyce_1952"]["rel_err_T3"]) < 0.03


@pytest.mark.parametrize("ratio, radius", [(0.2, 0.03), (0.9, 0.045)])
def test_archimedes_at_the_range_ends(ratio, radius):
    """A ball at the ends of the study's range (density ratios 0.2 and 0.9, radii 3 and 4.5 cm)
    floats with its submerged fraction within 0.1 of its density ratio (the physics tests' bound:
    the surface is defined to about a spacing, 0.2-0.3 of these balls' diameters; measured
    0.024 and 0.002) and at rest (speed under 0.05 m/s)."""
    r = archimedes.run(ratio, radius)
    assert r["particles_kept"]
    assert abs(r["fraction"] - ratio) < 0.1, r["fraction"]
    assert r["speed"] < 0.05, r["speed"]


def test_cli_json_repeats_the_run(slab, capsys):
    """`python -m tools.validate --cases dambreak --json` ends with one JSON line whose front error
    is the fixture's, bit for bit (same scene, same seedless lattice start: deterministic)."""
    assert cli.main(["--cases", "dambreak", "--json"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    figures = json.loads(line)
    assert figures["dambreak_front_max_rel_err"] == slab["martin_moyce_1952"]["max_rel_err"]
    assert figures["dambreak_particles_kept"] is True


_BAD = {
    # case: (call, the limit its message names)
    "dambreak_coarse": (lambda: dambreak.run(spacing=0.29 / 4), "side / spacing = 4[.0-9]* is outside the supported range \\[6, 32\\]"),
    "dambreak_long": (lambda: dambreak.run(t_max=5.0), "duration T = t sqrt\\(2g/a\\) = 5 is outside"),
    "dambreak_width": (lambda: dambreak.run(width="wide"), "width must be 'slab' or '3d'"),
    "dambreak_side": (lambda: dambreak.run(side=2.0), "side \\(m\\) = 2 is outside"),
    "hydro_deep": (lambda: tank.hydrostatics(fill=0.34), "fill depth \\(m\\) = 0.34 is outside"),
    "hydro_long": (lambda: tank.hydrostatics(settle=9.0, watch=5.0), "settle \\+ watch \\(s\\) = 14 is outside"),
    "hydro_coarse": (lambda: tank.hydrostatics(spacing=0.05), "fill depth / spacing = 4 is outside"),
    "slosh_tilt": (lambda: tank.slosh(tilt=0.1), "tilt \\(m\\) = 0.1 is outside"),
    "ball_ratio": (lambda: archimedes.run(1.5, 0.03), "density ratio = 1.5 is outside"),
    "ball_small": (lambda: archimedes.run(0.5, 0.005), "radius / spacing = 0.2755 is outside"),
    "override_owned": (lambda: dambreak.run(overrides={"spacing": 0.02}), "may not set \\['spacing'\\]"),
}


@pytest.mark.parametrize("case", list(_BAD))
def test_cases_refuse_what_they_do_not_support(case):
    """A case given a spacing, domain or duration outside what it supports raises before building
    anything, naming the limit and why."""
    call, message = _BAD[case]
    with pytest.raises(ValueError, match=message):
        call()


def test_cli_refuses_unknown_cases_and_overrides(capsys):
    """An unknown case or SimConfig key is refused before any case runs (argparse's exit 2)."""
    for argv in (["--cases", "dambrake"], ["--set", "iteratons=8"]):
        with pytest.raises(SystemExit) as exc:
            cli.main(argv)
        assert exc.value.code == 2
    assert "iteratons" in capsys.readouterr().err


@pytest.mark.slow
def test_full_study(tmp_path, capsys):
    """The whole study with its plots (about 3 minutes): every JSON figure the docs quote, no
    particle lost anywhere, the 3D column's front as close to the measurements as the slab's (the
    world box's side walls are frictionless ghost fluid: within 3 points), Archimedes within 0.05
    over every ratio and both radii, the resolution study's error no worse at the finest spacing
    than at the coarsest, the sloshing period within 20% of linear theory, and the front in a tank
    built of a tool at the tasks' friction behind the world box's by more than 10 points at T ~ 3."""
    assert cli.main(["--json", "--plots", str(tmp_path)]) == 0
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("dambreak_front_max_rel_err", "hydro_density_err", "rest_time_s", "dambreak3d_front_max_rel_err",
                "resolution_front_max_rel_err", "archimedes_max_abs_err", "slosh_period_rel_err", "com_drift_m"):
        assert key in figures, key
    assert all(figures[k] for k in figures if k.endswith("particles_kept"))
    assert abs(figures["dambreak3d_front_max_rel_err"] - figures["dambreak_front_max_rel_err"]) < 0.03
    assert figures["archimedes_max_abs_err"] < 0.05
    errs = figures["resolution_front_mean_rel_err"]
    assert errs[-1] <= errs[0], errs
    assert abs(figures["slosh_period_rel_err"]) < 0.2
    # the tank as a tool at the tasks' friction rate (44.6/s) holds the front back far more than
    # the free-slip world box (measured -23% against -5% at T ~ 3)
    assert figures["dambreak_tool_tasks_front_rel_err_T3"] < figures["dambreak_front_rel_err_T3"] - 0.1
    assert len(list(tmp_path.glob("*.png"))) == 9
