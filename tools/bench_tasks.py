"""`python -m tools.bench tasks`: seconds per 100-step demonstrator episode of each task.

An episode is what `python -m tasks.<task> --demo --no-video` runs per seed: `env.reset(seed)`
(scene sampling and settling) and 100 env steps of 8 inner steps each, with the demonstrator's
action and the observation (top-down render, segmented cloud, state) computed every step. The
env is built and one episode run first (kernels compiled, ladle SDF cached); then `--episodes`
seeds are timed and their median is reported, with the best and the success count.
Keys: `<task>_episode_s` (median), `<task>_episode_best_s`, `<task>_successes`,
`<task>_episodes`, `<task>_particles`, `<task>` as scoopball_4d, scoopball_6d, pourwater_3d.
Target (issue 18): scoopball_*_episode_s <= 8 on a 2-vCPU AMD EPYC.
"""
from __future__ import annotations

import statistics
import time

TASKS = ("ScoopBall-4D", "ScoopBall-6D", "PourWater-3D")
TARGET_S = 8.0


def add_arguments(parser) -> None:
    parser.add_argument("--episodes", type=int, default=3, help="timed episodes (seeds) per task")
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated task names")


def run(args) -> dict:
    import tasks
    from tasks.generate import record_episode

    names = [t for t in args.tasks.split(",") if t]
    unknown = [t for t in names if t not in tasks.TASKS]
    if unknown:
        raise SystemExit(f"unknown task(s) {unknown}; valid: {tasks.task_names()}")
    n = 1 if args.quick else max(1, args.episodes)
    out: dict = {}
    for name in names:
        key = name.lower().replace("-", "_")
        env = tasks.make(name)
        record_episode(env, 1000)                       # warm-up: compile, caches
        times, successes = [], 0
        for seed in range(n):
            t0 = time.perf_counter()
            _, info = record_episode(env, seed)
            times.append(time.perf_counter() - t0)
            successes += bool(info["success"])
        out[f"{key}_episode_s"] = round(statistics.median(times), 3)
        out[f"{key}_episode_best_s"] = round(min(times), 3)
        out[f"{key}_successes"] = successes
        out[f"{key}_episodes"] = n
        out[f"{key}_particles"] = int(env.unwrapped.world.num_particles)
        env.close()
        print(f"{name:14s} {out[f'{key}_episode_s']:.2f} s per episode (median of {n}, best "
              f"{out[f'{key}_episode_best_s']:.2f}), {successes}/{n} successes", flush=True)
    for name in names:
        key = name.lower().replace("-", "_")
        if name.startswith("ScoopBall"):
            ok = out[f"{key}_episode_s"] <= TARGET_S
            print(f"target {key}_episode_s <= {TARGET_S:g} s: {'met' if ok else 'NOT met'}")
    return out
