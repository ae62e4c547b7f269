"""Simulator throughput: a moving, tilting container of water at 2k, 5k and 10k particles.

Reports particle-substeps per second, seconds per env step (8 inner steps), the fixed cost of an
env step (the scene with ~100 particles: launches; it runs its loops on one thread, see
SimConfig.serial_max_particles), the Taichi thread count used, the time of a new world's first
step in a fresh process (cold: empty Taichi cache; warm: cache filled) and a per-stage profile at
5k particles. Part of `python -m tools.bench sim [--json]`.

`--set KEY=VALUE` (repeatable) times a SimConfig with those overrides against the defaults in the
same run, the two scenes built in turn at each size, and reports the ratio of their times: the
same-run comparison a solver option's cost needs on a noisy machine.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

SIZES = (2000, 5000, 10000)
_FIRST_STEP_SNIPPET = (
    "import time; t=time.perf_counter(); from fluidsim import World, BoxContainer, make_pose; "
    "w=World(); w.add_tool(BoxContainer(0.1,0.1,0.2,0.02), make_pose()); "
    "w.add_fluid_block((-0.05,0.02,-0.05),(0.05,0.1,0.05)); w.step(); print(time.perf_counter()-t)"
)


def add_arguments(parser) -> None:
    parser.add_argument("--steps", type=int, default=12, help="env steps timed per size (in blocks of 2)")
    parser.add_argument("--no-compile", action="store_true", help="skip the cold/warm first-step runs")
    parser.add_argument("--set", dest="overrides", action="append", type=sim_override, default=[],
                        metavar="KEY=VALUE",
                        help="a SimConfig override timed against the defaults in the same run (repeatable)")


def sim_override(item: str) -> tuple[str, object]:
    """"warm_start=0.5" -> ("warm_start", 0.5), the value read as YAML. SimConfig checks the overrides
    together once all are parsed (`check_arguments`): some hold only in combination (solver
    "wcsph" needs more substeps)."""
    import argparse

    from fluidsim.configtools import ConfigError, parse_overrides

    try:
        ((key, value),) = parse_overrides([item]).items()
        if isinstance(value, dict):
            raise ConfigError(f"{key!r} is not a SimConfig field (a dotted key names a nested section)")
    except (ConfigError, TypeError, ValueError) as err:
        raise argparse.ArgumentTypeError(f"{item!r}: {err}") from None
    return key, value


def check_arguments(parser, args) -> None:
    """Refuse, before anything is timed, overrides that SimConfig refuses (an unknown key, a bad
    value, a combination that does not hold), with SimConfig's reason."""
    from fluidsim import SimConfig
    from fluidsim.configtools import ConfigError

    overrides = dict(args.overrides)
    try:
        SimConfig().replace(**overrides)
    except (ConfigError, TypeError, ValueError) as err:
        parser.error(f"--set {overrides}: {err}")


def moving_container_scene(world, n_target: int):
    """A square cup holding about n_target particles; returns (cup index, particle count)."""
    from fluidsim import BoxContainer, make_pose

    s = world.cfg.spacing
    side = max(4, int(round((n_target / 1.6) ** (1 / 3))))
    layers = int(np.ceil(n_target / side ** 2))
    inner = side * s + 1e-4
    cup = BoxContainer(inner, inner, layers * s * 1.6 + 0.05, 0.025)
    world.clear()
    i = world.add_tool(cup, make_pose(position=(0.2, 0.0, 0.0)))
    half = side * s / 2
    n = world.add_fluid_block((0.2 - half, 0.025, -half), (0.2 + half, 0.025 + layers * s, half))
    return i, n, cup


def time_env_steps(world, cup_index, cup, env_steps: int, inner_steps: int = 8) -> tuple[float, float]:
    """Seconds per env step of the moving cup: (best, median) over blocks of 2 env steps.

    The best block is the figure to compare (this machine is shared and noisy; timeit takes the
    minimum for the same reason); the median shows the spread.
    """
    from fluidsim.transforms import apply_delta

    pose = world.tool_pose(cup_index)
    for _ in range(5):  # settle a little, warm caches
        world.step()
    blocks = []
    for k in range(max(1, env_steps // 2)):
        t = time.perf_counter()
        for j in range(2):
            step = 2 * k + j
            delta = [0.002 * (1 if (step // 3) % 2 == 0 else -1), 0.0, 0.0, 0.0, 0.0, 0.003 * (1 if step % 2 else -1)]
            for _ in range(inner_steps):
                pose = apply_delta(pose, cup.pivot_local, delta)
                world.set_tool_pose(cup_index, pose)
                world.step()
        blocks.append((time.perf_counter() - t) / 2)
    return float(np.min(blocks)), float(np.median(blocks))


def time_scene(world, n_target: int, env_steps: int) -> tuple[int, float, float]:
    """The moving cup of about n_target particles built in `world` and timed: (particles, best,
    median seconds per env step)."""
    i, n, cup = moving_container_scene(world, n_target)
    return (n, *time_env_steps(world, i, cup, env_steps))


_PROFILE_SNIPPET = """
import json, taichi as ti
from fluidsim import World
from tools.bench_sim import moving_container_scene, time_env_steps
w = World()
i, n, cup = moving_container_scene(w, 5000)
time_env_steps(w, i, cup, 2)
ti.profiler.clear_kernel_profiler_info()
time_env_steps(w, i, cup, 4)
import io, contextlib
buf = io.StringIO()
with contextlib.redirect_stdout(buf):
    ti.profiler.print_kernel_profiler_info()
print("PROFILE" + json.dumps(buf.getvalue()))
"""

# Offloaded tasks (kernel name -> task index -> stage) of the solver's kernels; the rest: "other".
_STAGES = {
    "predict_and_find_neighbours": {1: "predict+collide", 3: "neighbours"},
    # the velocity and position update runs in the last iteration's correction loop
    "solver_iteration": {1: "lambda", 3: "correction+collide"},
    "vorticity_and_xsph_viscosity": {1: "vorticity+xsph", 3: "confinement", 4: "confinement"},
}
_LINE = re.compile(r"\[\s*[\d.]+%\s+([\d.]+) s\s+\d+x.*\]\s+(\w+?)_c\d+_\d+_kernel_(\d+)_")


def stage_profile() -> dict:
    """Fraction of solver time per stage at ~5k particles, from Taichi's kernel profiler (run in a
    subprocess, since the profiler must be switched on when Taichi starts)."""
    env = dict(os.environ, FLUIDSIM_KERNEL_PROFILER="1")
    out = subprocess.run([sys.executable, "-c", _PROFILE_SNIPPET], env=env, capture_output=True, text=True,
                         check=True)
    text = json.loads(out.stdout.split("PROFILE", 1)[1].strip())
    totals: dict[str, float] = {}
    for line in text.splitlines():
        m = _LINE.search(line)
        if not m:
            continue
        seconds, kernel, task = float(m.group(1)), m.group(2), int(m.group(3))
        stage = _STAGES.get(kernel, {}).get(task, "neighbours" if kernel == "predict_and_find_neighbours" else "other")
        totals[stage] = totals.get(stage, 0.0) + seconds
    total = sum(totals.values()) or 1.0
    return {k: round(v / total, 3) for k, v in sorted(totals.items(), key=lambda kv: -kv[1])}


def first_step_seconds(cache_dir: str) -> float:
    env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=cache_dir)
    out = subprocess.run([sys.executable, "-c", _FIRST_STEP_SNIPPET], env=env, capture_output=True,
                         text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def run(args) -> dict:
    from fluidsim import SimConfig, World
    from fluidsim.backend import cpu_threads

    overrides = dict(getattr(args, "overrides", []))
    world = World()
    # Both Worlds share one solver's fields (unless an override changes a capacity): each builds
    # its scene in turn.
    changed = World(SimConfig().replace(**overrides)) if overrides else None
    results: dict = {}
    steps = 4 if args.quick else args.steps
    print(f"{'particles':>9} {'s/env step (best)':>18} {'(median)':>9} {'particle-substeps/s':>20}")
    for target in SIZES:
        k = f"{target // 1000}k"
        if changed is None:
            n, sec, median = time_scene(world, target, steps)
        else:   # A B B A: a drift of the machine's speed falls on both alike
            runs: tuple[list, list] = ([], [])
            for which in (0, 1, 1, 0):
                runs[which].append(time_scene((world, changed)[which], target, max(2, steps // 2)))
            (n, sec, median), (n_changed, sec_changed, median_changed) = (
                (r[0][0], min(t[1] for t in r), float(np.mean([t[2] for t in r]))) for r in runs)
        rate = n * 8 * world.cfg.substeps / sec
        print(f"{n:9d} {sec:18.4f} {median:9.4f} {rate:20.3g}")
        results[f"seconds_per_env_step_median_{k}"] = median
        results[f"seconds_per_env_step_{k}"] = sec
        results[f"particle_substeps_per_s_{k}"] = rate
        if target == 5000:
            results["particle_substeps_per_s"] = rate
            results["seconds_per_env_step"] = sec
            results["particles_5k"] = n
        if changed is not None:
            results[f"seconds_per_env_step_{k}_overrides"] = sec_changed
            results[f"seconds_per_env_step_median_{k}_overrides"] = median_changed
            results[f"overrides_time_ratio_{k}"] = sec_changed / sec
            print(f"{n_changed:9d} {sec_changed:18.4f} {median_changed:9.4f} {'':20} with {overrides}: "
                  f"{sec_changed / sec:.3f} x the defaults' time")
    if changed is not None:
        results["overrides"] = overrides
    # What does not scale with the particles (kernel launches, thread-pool dispatches, Python):
    # the same scene with ~100 particles.
    i, n, cup = moving_container_scene(world, 100)
    results["seconds_per_env_step_fixed"], _ = time_env_steps(world, i, cup, steps)
    print(f"fixed cost per env step (the scene with {n} particles): {results['seconds_per_env_step_fixed']:.4f} s")
    results["taichi_cpu_threads"] = cpu_threads()
    results["serial_max_particles"] = world.cfg.serial_max_particles
    results["profile_5k"] = stage_profile()
    print("profile at 5k (fraction of solver time):", json.dumps(results["profile_5k"]))
    if not args.no_compile:
        with tempfile.TemporaryDirectory() as cold:
            results["first_step_cold_s"] = first_step_seconds(cold)
            results["first_step_warm_s"] = first_step_seconds(cold)
        print(f"first step of a new process: cold cache {results['first_step_cold_s']:.2f} s, "
              f"warm cache {results['first_step_warm_s']:.2f} s")
    return results
