"""Benchmark suite `overlap` for tools.bench: a run's training beside its evaluation
(`eval.background`, tfn.background).

Three phases at the `cpu` protocol's sizes (512 points, 16 neighbours, batch 24 on one torch
thread, as a tfn.experiment run trains): training steps on tools.bench_tfn's synthetic clouds;
closed-loop episodes of `--task` with an untrained ToolFlowNet in a child process set up as
tfn.background's (one torch thread, one simulator thread); and both at once, the parent training
until the child's episodes are done. The same seeds in every episode phase; the phases alone run
before and after the one at once (the machine's speed drifts within minutes) and their mean is
the figure alone.

Keys: `overlap_train_step_s` and `overlap_train_step_beside_s` (median training step, alone and
beside the episodes), `overlap_episodes_s` and `overlap_episodes_beside_s` (the episodes' time,
alone and beside the training), `overlap_gain`: the work done at once (training steps and
episodes, each counted at its time alone) per second of it; 2 would be two full cores, 1 none.
"""
from __future__ import annotations

import multiprocessing
import os
import time

import numpy as np

from tfn.background import child_start

SIZES = {"max_points": 512, "neighbors1": 16, "neighbors2": 16}   # configs/base/cpu.yaml


def add_arguments(parser) -> None:
    parser.add_argument("--task", default="PourWater-6D", help="the task whose episodes are evaluated")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per phase")
    parser.add_argument("--steps", type=int, default=20, help="training steps timed alone")


def _episodes(task: str, seeds: list[int]) -> float:
    """Seconds for closed-loop episodes from `seeds` (an untrained ToolFlowNet; in the child)."""
    import torch

    from tfn.policies import PolicyConfig, TaskSpec, build_policy
    from tfn.rollout import make_env, run_episodes, spec_field

    env = make_env("tasks", task)
    info = env.unwrapped.spec_info
    spec = TaskSpec(task, list(spec_field(info, "class_names")), [int(d) for d in spec_field(info, "action_dims")])
    torch.manual_seed(0)
    policy = build_policy(PolicyConfig(**SIZES), spec).eval()
    t0 = time.perf_counter()
    run_episodes(env, lambda obs, _: policy.act(obs), seeds)
    env.close()
    return time.perf_counter() - t0


def run(args) -> dict:
    import torch

    from tools.bench_tfn import _policy, _samples

    torch.set_num_threads(1)
    policy, cfg = _policy(SIZES["max_points"], SIZES["neighbors1"], "auto", False)
    data = _samples(SIZES["max_points"], 24, cfg)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-4)
    policy.train()

    def step() -> float:
        t0 = time.perf_counter()
        loss, _ = policy.compute_loss(data)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return time.perf_counter() - t0

    n_ep = 1 if args.quick else max(1, args.episodes)
    n_steps = 3 if args.quick else max(3, args.steps)
    seeds = list(range(100000, 100000 + n_ep))
    pool = multiprocessing.get_context("spawn").Pool(1, initializer=child_start, initargs=(os.getcwd(), None, 1))
    try:
        pool.apply(_episodes, (args.task, seeds[:1]))            # warm-up: imports, kernels, caches
        for _ in range(2):
            step()
        alone = [step() for _ in range(n_steps)]
        episodes_alone = [pool.apply(_episodes, (args.task, seeds))]
        t0 = time.perf_counter()
        pending = pool.apply_async(_episodes, (args.task, seeds))
        beside = []
        while not pending.ready():
            beside.append(step())
        wall = time.perf_counter() - t0
        episodes_beside = pending.get()
        episodes_alone.append(pool.apply(_episodes, (args.task, seeds)))
        alone += [step() for _ in range(n_steps)]
    finally:
        pool.terminate()
    step_alone, step_beside = float(np.median(alone)), float(np.median(beside))
    episodes_alone = float(np.mean(episodes_alone))
    gain = (len(beside) * step_alone + episodes_alone) / wall
    out = {"overlap_task": args.task, "overlap_episodes": n_ep,
           "overlap_train_step_s": round(step_alone, 4), "overlap_train_step_beside_s": round(step_beside, 4),
           "overlap_episodes_s": round(episodes_alone, 2), "overlap_episodes_beside_s": round(episodes_beside, 2),
           "overlap_gain": round(gain, 3)}
    print(f"training step {step_alone:.3f} s alone, {step_beside:.3f} s beside {n_ep} {args.task} episodes "
          f"({step_beside / step_alone:.2f}x); episodes {episodes_alone:.1f} s alone, {episodes_beside:.1f} s "
          f"beside the training ({episodes_beside / episodes_alone:.2f}x); work per second at once: {gain:.2f}x")
    return out
