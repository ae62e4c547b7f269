"""Demonstration datasets: run a task's scripted expert and keep its successful episodes.

`generate_dataset(task, N, out_dir, seed)` tries seeds seed, seed + 1, ... until N episodes are
kept. Each kept episode holds, per env step t, the observation that the action was chosen from
(cloud, classes, tool pose, pivot, state) with the executed action of that step (the label) and
the commanded one; failed seeds are recorded in the manifest and counted. A task whose config asks
for images (`observation.images: true`) also records its camera's RGB, depth and per-class
segmentation per step (tasks.dataset.IMAGE_ARRAYS). Writes are those of
`tasks.dataset.DatasetWriter` (atomic, one file per episode, manifest last), so a killed run
resumes cleanly: the seeds already recorded are skipped.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np


def image_fields(env, obs: dict) -> dict:
    """The image fields of the dataset format (tasks.dataset.IMAGE_STEP_KEYS) of one observation
    with images: `rgb`, `depth` (metres) and `seg_class`, the object ids of `seg` mapped to class
    indices by the env's observer (its object per class)."""
    from .dataset import class_segmentation

    seg_class = obs.get("seg_class")
    if seg_class is None:
        seg_class = class_segmentation(obs["seg"], env.unwrapped.observer.spec.objects)
    return {"rgb": obs["rgb"], "depth": obs["depth"], "seg_class": seg_class}


def observation_image_size(env) -> tuple[int, int] | None:
    """(height, width) of the env's observation images, None when it has none."""
    space = getattr(env.observation_space, "spaces", {})
    return tuple(int(n) for n in space["rgb"].shape[:2]) if "rgb" in space else None


def record_episode(env, seed: int, on_frame=None, stop_on_success: bool = False) -> tuple[list[dict], dict]:
    """One demonstrator rollout from `seed`; -> (per-step dicts of the dataset format, last info).

    stop_on_success: end the rollout at its first step whose info says success (for success
    rates of tasks whose success, once reached, stays: the outcome is the full episode's)."""
    images = observation_image_size(env) is not None
    demo = env.unwrapped.demonstrator()
    obs, info = env.reset(seed=int(seed))
    if on_frame is not None:
        on_frame(env.unwrapped.frame())
    steps, done = [], False
    while not done:
        action = demo(obs, info)
        next_obs, reward, terminated, truncated, info = env.step(action)
        steps.append({"points": obs["points"], "classes": obs["classes"], "tool_pose": obs["tool_pose"],
                      "pivot": obs["pivot"], "state": obs["state"], "action": info["action_executed"],
                      "action_commanded": info["action_commanded"], "reward": reward,
                      **(image_fields(env, obs) if images else {})})
        obs, done = next_obs, terminated or truncated or (stop_on_success and bool(info["success"]))
        if on_frame is not None:
            on_frame(env.unwrapped.frame())
    return steps, info


def _versions() -> dict:
    import gymnasium
    import taichi
    return {"taichi": taichi.__version__, "gymnasium": gymnasium.__version__}


def generate_dataset(task_name: str, num_episodes: int, out_dir: str, seed: int = 0, progress: bool = True,
                     max_attempts: int | None = None, **task_overrides) -> str:
    """See the module docstring. max_attempts: stop after this many seeds (default 3 N + 10)."""
    import tasks
    from tqdm import tqdm

    from .dataset import DatasetWriter

    if int(num_episodes) < 0:
        raise ValueError(f"num_episodes must be >= 0, got {num_episodes}")
    env = tasks.make(task_name, **task_overrides)
    spec = env.unwrapped.spec_info
    writer = DatasetWriter(out_dir, task_name, spec["class_names"], spec["action_dims"],
                           task_config=env.unwrapped.config, versions=_versions(),
                           images=observation_image_size(env))
    limit = int(max_attempts) if max_attempts is not None else 3 * int(num_episodes) + 10
    bar = tqdm(total=int(num_episodes), initial=min(writer.num_episodes, int(num_episodes)),
               desc=f"{task_name} demos", disable=not progress, file=sys.stderr)
    s = int(seed)
    try:
        while writer.num_episodes < int(num_episodes):
            if s - int(seed) >= limit:
                raise RuntimeError(f"{task_name}: only {writer.num_episodes} of {num_episodes} demonstrations "
                                   f"succeeded in {limit} seeds from {seed}; see {out_dir}/manifest.json")
            if s not in writer.seeds_done:
                t0 = time.time()
                steps, info = record_episode(env, s)
                if info["success"]:
                    writer.add_episode(s, steps, success=True)
                    bar.update(1)
                else:
                    writer.add_failure(s)
                c = writer.manifest["counts"]
                bar.set_postfix(failed=c["failed"], s_per_ep=f"{time.time() - t0:.1f}")
            s += 1
    finally:
        bar.close()
        env.close()
    return os.path.abspath(out_dir)
