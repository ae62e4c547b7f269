"""How a policy's closed-loop episodes differ from the demonstrator's, from the same seeds.

    python -m tfn.trace --checkpoint PATH [--episodes N] [--seed S] [--set KEY=VALUE ...]
                        [--out FILE.jsonl] [--json]

`tfn.evaluate` says how often a policy succeeds; this says where its episodes go. For each seed
(default: the run's held-out evaluation seeds) the checkpoint's policy drives one episode and the
task's scripted demonstrator another from the same start, in the run's env. Each episode is
summed up by: success, return and best reward; the pivot's reach (its largest and smallest world
x, y, z over the episode, metres) and final position; the tool's largest rotation from its start
pose (degrees) and the first step at which that rotation passes ROTATION_ONSET_DEG (the start of
a pour or a scoop). Per seed, `final_pivot_gap_m` is the distance between the two episodes' final
pivots. `--out FILE.jsonl` writes every step (who, seed, step, commanded action, executed action,
pivot, rotation vector from the start pose, reward) for a closer look. `--json` ends with one JSON
line. `tfn.action_fit` is the open-loop counterpart: the policy asked on the demonstrator's states.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
from typing import Callable

import numpy as np
import torch

from fluidsim.configtools import parse_overrides

from .cli import add_rollout_arguments, run_and_report
from .evaluate import eval_seeds, open_run_env, policy_for_env
from .geometry import so3_log
from .perf import tune_malloc
from .rollout import run_episodes

ROTATION_ONSET_DEG = 10.0
"""A rotation from the start pose past this (degrees) counts as the tool's manoeuvre begun: above
the few degrees a policy drifts by while translating, below a pour's or a scoop's tens. (Where a
6D task starts the tool tilted, as PourWater-6D does, undoing that tilt can pass it first.)"""


DRIVERS = ("policy", "demonstrator")
"""Who drives the two episodes of each seed, in the order they run and are reported."""


def rotation_from(start: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Rotation vector (rad, world frame) of rot @ start^T: the turn from the 3x3 `start` to `rot`."""
    rel = torch.as_tensor(np.asarray(rot, np.float64) @ np.asarray(start, np.float64).T)
    return so3_log(rel[None])[0].numpy()


class StepRecorder:
    """An env wrapper that keeps one record per step of the current episode: the action, the
    executed action and the state after the step. The pose comes from the observation's
    `tool_pose` and `pivot` (docs/interfaces.md)."""

    def __init__(self, env):
        self.env, self.records, self._start = env, [], None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.records, self._start = [], np.asarray(obs["tool_pose"], np.float64)[:3, :3]
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        executed = info.get("action_executed")
        self.records.append({
            "step": len(self.records) + 1, "action": np.asarray(action, np.float64).tolist(),
            "executed": None if executed is None else np.asarray(executed, np.float64).tolist(),
            "pivot": np.asarray(obs["pivot"], np.float64).tolist(),
            "rotation": rotation_from(self._start, np.asarray(obs["tool_pose"])[:3, :3]).tolist(),
            "reward": float(reward), "success": bool(info.get("success", False))})
        return obs, reward, terminated, truncated, info

    def __getattr__(self, name):
        if name == "env":        # not yet set (copy, unpickling): no recursion through __getattr__
            raise AttributeError(name)
        return getattr(self.env, name)


def run_traced(env: StepRecorder, act: Callable, seed: int, max_steps: int = 0) -> list[dict]:
    """One episode of `act(obs, info) -> action` from `seed` (`run_episodes`); -> its records."""
    run_episodes(env, act, [seed], max_steps)
    return env.records


def summarize(records: list[dict]) -> dict:
    """An episode's records -> success, steps, return, best reward, pivot reach and final
    position (m), largest rotation from the start (deg) and the step it first passes
    ROTATION_ONSET_DEG (None if never)."""
    if not records:
        raise ValueError("an episode with no steps has nothing to summarize")
    pivot = np.array([r["pivot"] for r in records])
    angle = np.degrees(np.linalg.norm(np.array([r["rotation"] for r in records]), axis=1))
    onset = np.flatnonzero(angle > ROTATION_ONSET_DEG)
    rewards = [r["reward"] for r in records]
    return {"success": records[-1]["success"], "steps": len(records), "return": float(np.sum(rewards)),
            "best_reward": float(np.max(rewards)), "pivot_max": pivot.max(0).tolist(),
            "pivot_min": pivot.min(0).tolist(), "final_pivot": pivot[-1].tolist(),
            "max_rotation_deg": float(angle.max()),
            "rotation_onset_step": int(records[onset[0]]["step"]) if len(onset) else None}


def trace(checkpoint_path: str, episodes: int | None = None, seed: int | None = None,
          task_overrides: dict | None = None, out: str | None = None,
          progress: Callable[[], object] | None = None) -> dict:
    """See the module docstring; -> the summary `--json` prints. `progress()` is called after each
    episode (two per seed)."""
    payload, cfg, env, overrides = open_run_env(checkpoint_path, task_overrides)
    try:
        demonstrator = getattr(env.unwrapped, "demonstrator", None)
        if not callable(demonstrator):
            raise ValueError(f"the env {type(env.unwrapped).__name__} has no demonstrator() to compare with")
        policy = policy_for_env(payload, env)
        seeds = eval_seeds(cfg, episodes, seed)
        recorder = StepRecorder(env)
        rows = []
        with open(out, "w") if out else contextlib.nullcontext() as sink:
            for s in seeds:
                row = {"seed": s}
                for who, act in zip(DRIVERS, (lambda obs, info: policy.act(obs), demonstrator())):
                    records = run_traced(recorder, act, s, cfg.eval.max_steps)
                    row[who] = summarize(records)
                    if progress is not None:
                        progress()
                    for r in records if sink else ():
                        sink.write(json.dumps({"who": who, "seed": s, **r}) + "\n")
                gap = np.subtract(row["policy"]["final_pivot"], row["demonstrator"]["final_pivot"])
                row["final_pivot_gap_m"] = float(np.linalg.norm(gap))
                rows.append(row)
    finally:
        env.close()
    return {"checkpoint": payload["path"], "task": payload["task"], "method": payload.get("method"),
            "task_overrides": overrides, "rotation_onset_deg": ROTATION_ONSET_DEG, "episodes": rows,
            "success": {who: float(np.mean([r[who]["success"] for r in rows])) for who in DRIVERS},
            **({"steps_file": out} if out else {})}


def _xyz(v) -> str:
    return "/".join(f"{c:6.3f}" for c in v)


def format_table(result: dict) -> str:
    """The summary as a text table, two rows (policy, demonstrator) per seed."""
    lines = [f"{result['method']} on {result['task']}: policy success {result['success']['policy']:.2f}, "
             f"demonstrator {result['success']['demonstrator']:.2f}",
             f"{'seed':>7} {'who':>12} {'ok':>3} {'best_r':>7} {'pivot max x/y/z (m)':>21} "
             f"{'final pivot x/y/z (m)':>21} {'rot_max':>7} {'onset':>5}"]
    for row in result["episodes"]:
        for who in DRIVERS:
            e = row[who]
            onset = "-" if e["rotation_onset_step"] is None else str(e["rotation_onset_step"])
            lines.append(f"{row['seed']:>7} {who:>12} {'yes' if e['success'] else 'no':>3} {e['best_reward']:7.3f} "
                         f"{_xyz(e['pivot_max']):>21} {_xyz(e['final_pivot']):>21} {e['max_rotation_deg']:7.1f} {onset:>5}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tfn.trace", description=__doc__.splitlines()[0])
    add_rollout_arguments(parser)
    parser.add_argument("--out", default=None, help="write every step as JSON lines here")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    tune_malloc()
    return run_and_report(parser, lambda progress: trace(args.checkpoint, args.episodes, args.seed,
                                                      parse_overrides(args.set), args.out, progress),
                          format_table, args.json, "trace", "episode")


if __name__ == "__main__":
    sys.exit(main())
