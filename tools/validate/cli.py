"""`python -m tools.validate [--json] [--plots DIR] [--cases ...] [--set key=value ...]`.

Runs the validation cases, prints each one's figures, and with --json ends with one JSON line of
them all. --set passes SimConfig overrides to every case (experiments: `--set iterations=8`);
the geometry (spacing, tank, capacity) stays the case's own.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

CASES = ("dambreak", "dambreak3d", "dambreak_tool", "dambreak_tool_tasks", "resolution", "hydrostatics", "slosh",
         "archimedes")
"""The standard cases, in the order they run."""


def parse_override(text: str) -> tuple[str, object]:
    """`key=value` with value read as JSON (numbers, true/false, lists), else a string."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set expects key=value, got {text!r}")
    key, raw = text.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key.strip(), value


def _case_table():
    """Each case's runner: (spacing, overrides) -> (its printed lines, its JSON figures, its plots
    as (function, results, file name, title or None))."""
    from . import archimedes, dambreak, tank

    def dam(width, kind, prefix, png, title, friction_rate=None):
        def run(spacing, overrides):
            if friction_rate is not None:   # a function: read only when the case runs
                overrides = {"friction_rate": friction_rate(), **overrides}
            r = dambreak.run(spacing=spacing, width=width, tank=kind, overrides=overrides)
            apart = dambreak.measurements_rel_diff()["max_rel_err"]
            figures = {**dambreak.summary(r, prefix), "front_measurements_max_rel_diff": apart}
            lines = [dambreak.describe(r), f"  (the two measured fronts, Koshizuka & Oka against Martin & Moyce: up to "
                                           f"{apart:.1%} apart)"]
            return lines, figures, [(dambreak.plot, [r], png, title)]
        return run

    def resolution(spacing, overrides):
        rs = dambreak.resolution(overrides)
        mm = [r["martin_moyce_1952"] for r in rs]
        figures = {"resolution_spacing_m": [r["spacing"] for r in rs],
                   "resolution_front_max_rel_err": [e["max_rel_err"] for e in mm],
                   "resolution_front_mean_rel_err": [e["mean_rel_err"] for e in mm],
                   "resolution_front_speed_late": [r["front_speed_late"] for r in rs],
                   "resolution_front_speed_one_layer": [r["front_speed_one_layer"] for r in rs]}
        plots = [(dambreak.plot, rs, "dambreak_resolution_fronts.png", "dam break, slab, three spacings"),
                 (dambreak.plot_resolution, rs, "dambreak_resolution.png", None)]
        return ["  " + dambreak.describe(r) for r in rs], figures, plots

    def hydrostatics(spacing, overrides):
        r = tank.hydrostatics(spacing=spacing, overrides=overrides)
        return [tank.describe_hydro(r)], tank.summary(r, None), [(tank.plot_hydro, r, "hydrostatics.png", None)]

    def slosh(spacing, overrides):
        r = tank.slosh(spacing=spacing, overrides=overrides)
        return [tank.describe_slosh(r)], tank.summary(None, r), [(tank.plot_slosh, r, "slosh.png", None)]

    def floating(spacing, overrides):
        rs = archimedes.study(spacing=spacing, overrides=overrides)
        return [archimedes.describe(rs)], archimedes.summary(rs), [(archimedes.plot, rs, "archimedes.png", None)]

    return {"dambreak": dam("slab", "world", "dambreak", "dambreak_slab.png", "dam break, slab (quasi-2D)"),
            "dambreak3d": dam("3d", "world", "dambreak3d", "dambreak_3d.png", "dam break, 3D column in a tank"),
            "dambreak_tool": dam("slab", "tool", "dambreak_tool", "dambreak_tool_tank.png",
                                 "dam break, slab, tank as a tool (free slip)"),
            "dambreak_tool_tasks": dam("slab", "tool", "dambreak_tool_tasks", "dambreak_tool_tank_tasks.png",
                                       "dam break, slab, tank as a tool (the tasks' friction)",
                                       dambreak.task_friction_rate),
            "resolution": resolution, "hydrostatics": hydrostatics, "slosh": slosh, "archimedes": floating}


def run_cases(cases, overrides: dict, plots: Path | None, spacing: float | None = None) -> dict:
    """Run the named cases; return their JSON figures (and write their plots into `plots`)."""
    table = _case_table()
    out: dict = {}
    for case in cases:
        if case not in table:
            raise ValueError(f"unknown validation case {case!r}; the cases are {', '.join(CASES)}")
        start = time.perf_counter()
        lines, figures, drawings = table[case](spacing, overrides)
        print("\n".join(lines))
        out.update(figures)
        for draw, results, name, title in drawings if plots else ():
            draw(results, plots / name, *([title] if title else []))
        print(f"  ({case}: {time.perf_counter() - start:.0f} s)", flush=True)
    return out


def _finite(value):
    """JSON without NaN: a NaN figure (e.g. a period never measured) becomes null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.validate", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="end with one JSON line of every case's figures")
    parser.add_argument("--plots", type=Path, help="directory for the plots (simulation against the reference)")
    parser.add_argument("--cases", default=",".join(CASES), help=f"comma-separated subset of {','.join(CASES)}")
    parser.add_argument("--spacing", type=float, help="particle spacing (m) for every case but the resolution study")
    parser.add_argument("--set", dest="overrides", action="append", type=parse_override, default=[],
                        metavar="KEY=VALUE", help="a SimConfig override for every case (repeatable)")
    args = parser.parse_args(argv)
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        parser.error(f"unknown case(s) {unknown}; the cases are {', '.join(CASES)}")
    overrides = dict(args.overrides)
    if overrides:
        from fluidsim import SimConfig

        try:
            SimConfig().replace(**overrides)   # unknown keys and bad values, before any case runs
        except (ValueError, TypeError) as exc:
            parser.error(str(exc))
    if args.plots:
        args.plots.mkdir(parents=True, exist_ok=True)
    try:
        results = run_cases(cases, overrides, args.plots, args.spacing)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    results["overrides"] = overrides
    if args.json:
        print(json.dumps({k: _finite(v) for k, v in results.items()}, sort_keys=True))
    return 0
