"""Closed-loop evaluation through the task API: `env.reset(seed=s)`, `env.step(a)`, `info["success"]`.

The env is made by a factory "module:function" (default `tasks:make`) called as
`factory(task_name, **task_overrides)`. An episode ends when the env says terminated or truncated
(or after `max_steps` when given); its success is `info["success"]` of the last step.
"""
from __future__ import annotations

import importlib
from typing import Callable, Sequence

import numpy as np


def resolve(path: str):
    """"package.module:attr" -> the object."""
    if ":" not in path:
        raise ValueError(f"expected 'module:function', got {path!r}")
    module, attr = path.split(":", 1)
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise ImportError(f"cannot load {path!r}: {e}") from e


def spec_field(spec_info, key: str):
    """Read a field of env.unwrapped.spec_info whether it is a dict or an object."""
    if isinstance(spec_info, dict):
        return spec_info[key]
    return getattr(spec_info, key)


def make_env(factory: str, task: str, overrides: dict | None = None, **extra):
    return resolve(factory)(task, **dict(overrides or {}), **extra)


def run_episodes(env, act: Callable, seeds: Sequence[int], max_steps: int = 0,
                 on_frame: Callable | None = None, progress: bool = False) -> list[dict]:
    """Roll out `act(obs, info) -> action` from each seed; -> [{seed, success, steps, return}]."""
    results = []
    iterator = seeds
    if progress:
        from tqdm import tqdm
        iterator = tqdm(seeds, desc="eval", leave=False)
    for seed in iterator:
        obs, info = env.reset(seed=int(seed))
        total, steps, success = 0.0, 0, bool(info.get("success", False))
        if on_frame is not None:
            on_frame(env.render())
        while True:
            obs, reward, terminated, truncated, info = env.step(act(obs, info))
            total += float(reward)
            steps += 1
            success = bool(info.get("success", False))
            if on_frame is not None:
                on_frame(env.render())
            if terminated or truncated or (max_steps and steps >= max_steps):
                break
        results.append({"seed": int(seed), "success": success, "steps": steps, "return": total})
    return results


def success_rate(results: list[dict]) -> float:
    return float(np.mean([r["success"] for r in results])) if results else 0.0
