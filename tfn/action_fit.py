"""How well a checkpoint's actions fit the demonstrator's, one action dimension at a time.

    python -m tfn.action_fit --checkpoint PATH (--data DIR [--episodes N] | --rollouts N [--seed S])
                             [--steps A:B] [--json]

The policy acts on states the demonstrator visited, and each of its actions is compared with the
demonstrator's on the same state: the label the run trained on (`train.action_labels`: the
executed action, or the commanded one).

- `--data DIR`: the steps of a dataset, e.g. the run's own (how well it fits what it was trained
  on).
- `--rollouts N`: N fresh demonstrator episodes on the run's held-out evaluation seeds (default
  start: `eval.seed_start`). The demonstrator drives; the policy is only asked. This is
  generalisation without the drift of closed-loop rollouts.

`--steps A:B` keeps the steps A <= t < B of each episode (e.g. `0:25`, a 6D pour's start-pose
correction). Per dimension of the task's action (named dx, dy, dz, rx, ry, rz: the pivot's
translation in metres and the rotation vector in radians, per inner step, world frame):
`label_rms`, `pred_rms`, `err_rms`, `corr` (Pearson; null where either side is constant, to
CONSTANT_STD) and `gain`, the least-squares slope of the prediction on the label (null for a
constant label). A gain well below 1 with a low correlation is a policy that hedges toward zero:
it cannot tell the sign of that motion from its input. `--json` ends with one JSON line.
"""
from __future__ import annotations

import argparse
import sys
from typing import Callable, Iterator

import numpy as np

from .checkpoint import load_raw, policy_from_payload
from .cli import run_and_report
from .config import config_from_dict
from .data import ACTION_LABELS
from .policies import TaskSpec
from .rollout import run_env, spec_field

ACTION_NAMES = ("dx", "dy", "dz", "rx", "ry", "rz")
"""The 6-vector action convention (docs/interfaces.md): translation then rotation vector."""


CONSTANT_STD = 1e-9
"""A column whose standard deviation is below this (m or rad per inner step) counts as constant: a
label held at 0 by the demonstrator still carries float rounding (~1e-18)."""


def parse_steps(text: str | None) -> tuple[int, int | None]:
    """'A:B', 'A:' or ':B' -> (A, B or None); ValueError saying the form otherwise."""
    if text is None:
        return 0, None
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        lo = int(parts[0]) if parts[0].strip() else 0
        hi = int(parts[1]) if parts[1].strip() else None
    except ValueError:
        raise ValueError(f"--steps must look like A:B (0:25, 25:, :10), got {text!r}") from None
    if lo < 0 or (hi is not None and hi <= lo):
        raise ValueError(f"--steps {text!r}: need 0 <= A < B")
    return lo, hi


def fit_statistics(pred: np.ndarray, label: np.ndarray, names) -> dict:
    """Per column of (N, D) predictions and labels: {name: label_rms, pred_rms, err_rms, corr, gain}."""
    pred, label = np.asarray(pred, np.float64), np.asarray(label, np.float64)
    if pred.shape != label.shape or pred.ndim != 2 or len(pred) == 0:
        raise ValueError(f"predictions {pred.shape} and labels {label.shape} must be the same non-empty (N, D)")
    out = {}
    for j, name in enumerate(names):
        p, y = pred[:, j], label[:, j]
        dp, dy = p - p.mean(), y - y.mean()
        var_y, var_p = float(dy @ dy), float(dp @ dp)
        var_y = var_y if var_y > CONSTANT_STD ** 2 * len(y) else 0.0
        var_p = var_p if var_p > CONSTANT_STD ** 2 * len(p) else 0.0
        out[name] = {
            "label_rms": float(np.sqrt(np.mean(y * y))), "pred_rms": float(np.sqrt(np.mean(p * p))),
            "err_rms": float(np.sqrt(np.mean((p - y) ** 2))),
            "corr": float(dp @ dy / np.sqrt(var_p * var_y)) if var_p > 0 and var_y > 0 else None,
            "gain": float(dp @ dy / var_y) if var_y > 0 else None,
        }
    return out


def _dataset_pairs(path: str, spec: TaskSpec, label_key: str, episodes: int | None,
                   lo: int, hi: int | None) -> Iterator[tuple[dict, np.ndarray]]:
    from tasks.dataset import DemoDataset   # lazily: tfn imports without the tasks package

    data = DemoDataset(path)
    if data.task != spec.task:
        raise ValueError(f"{path}: a dataset of task {data.task!r}, but the checkpoint is for {spec.task!r}")
    if list(data.class_names) != list(spec.class_names) or list(data.action_dims) != list(spec.action_dims):
        raise ValueError(f"{path}: classes {data.class_names} and action dims {data.action_dims}, but the "
                         f"checkpoint's are {list(spec.class_names)} and {list(spec.action_dims)}")
    if episodes is not None and int(episodes) > data.num_episodes:
        raise ValueError(f"{path}: has {data.num_episodes} episodes, --episodes asks for {episodes}")
    n = data.num_episodes if episodes is None else int(episodes)
    for i in range(n):
        for t in range(lo, data.episode_length(i) if hi is None else min(hi, data.episode_length(i))):
            step = data.step(i, t)
            yield step, np.asarray(step[label_key], np.float64)


def _rollout_pairs(env, seeds, label_key: str, lo: int, hi: int | None) -> Iterator[tuple[dict, np.ndarray]]:
    demonstrator = getattr(env.unwrapped, "demonstrator", None)
    if not callable(demonstrator):
        raise ValueError(f"the env {type(env.unwrapped).__name__} has no demonstrator() to drive --rollouts; "
                         "use --data DIR")
    for seed in seeds:
        act = demonstrator()
        obs, info = env.reset(seed=int(seed))
        t, done = 0, False
        while not done and (hi is None or t < hi):
            commanded = np.asarray(act(obs, info), np.float64)
            next_obs, _, terminated, truncated, info = env.step(commanded)
            if t >= lo:
                label = np.asarray(info["action_executed"], np.float64) if label_key == "action" else commanded
                yield obs, label
            obs, done, t = next_obs, terminated or truncated, t + 1


def action_fit(checkpoint_path: str, data: str | None = None, episodes: int | None = None,
               rollouts: int | None = None, seed: int | None = None, steps: str | None = None,
               progress: Callable | None = None) -> dict:
    """See the module docstring; -> the summary `--json` prints. Exactly one of `data`, `rollouts`."""
    if (data is None) == (rollouts is None):
        raise ValueError("pass one source of states: --data DIR (a dataset) or --rollouts N (demonstrator episodes)")
    if rollouts is not None and int(rollouts) < 1:
        raise ValueError(f"--rollouts must be at least 1, got {rollouts}")
    if episodes is not None and int(episodes) < 1:
        raise ValueError(f"--episodes must be at least 1, got {episodes}")
    lo, hi = parse_steps(steps)
    payload = load_raw(checkpoint_path)
    cfg = config_from_dict(payload["config"])
    spec = TaskSpec(payload["task"], list(payload["class_names"]), [int(d) for d in payload["action_dims"]])
    policy, _ = policy_from_payload(payload, spec)
    label_key = ACTION_LABELS[cfg.train.action_labels]
    env, seeds = None, []
    if data is not None:
        pairs = _dataset_pairs(data, spec, label_key, episodes, lo, hi)
    else:
        env, _ = run_env(spec.task, cfg)
        info = env.unwrapped.spec_info
        env_dims = [int(d) for d in spec_field(info, "action_dims")]
        if env_dims != list(spec.action_dims):
            raise ValueError(f"the env's action dims {env_dims} are not the checkpoint's {list(spec.action_dims)}")
        start = cfg.eval.seed_start if seed is None else int(seed)
        seeds = list(range(start, start + int(rollouts)))
        pairs = _rollout_pairs(env, seeds, label_key, lo, hi)
    dims = list(spec.action_dims)
    preds, labels = [], []
    try:
        for obs, label in pairs:
            preds.append(np.asarray(policy.act(obs), np.float64))
            labels.append(label[dims] if label.shape[0] == 6 else label)
            if progress is not None:
                progress()
    finally:
        if env is not None:
            env.close()
    if not preds:
        raise ValueError(f"no steps in the window --steps {steps!r}: the episodes are shorter")
    return {"checkpoint": payload["path"], "task": spec.task, "method": payload.get("method"),
            "source": {"data": data, "episodes": episodes} if data is not None else {"rollouts_seeds": seeds},
            "steps_window": [lo, hi], "samples": len(preds), "labels": cfg.train.action_labels,
            "dims": fit_statistics(np.stack(preds), np.stack(labels), [ACTION_NAMES[d] for d in dims])}


def format_table(out: dict) -> str:
    """The summary as a text table, one row per action dimension."""
    rows = [f"{out['method']} on {out['task']}: {out['samples']} steps, {out['labels']} labels",
            f"{'dim':>4} {'label_rms':>10} {'pred_rms':>10} {'err_rms':>10} {'corr':>6} {'gain':>6}"]
    fmt = lambda v: "  -   " if v is None else f"{v:6.2f}"   # noqa: E731
    for name, s in out["dims"].items():
        rows.append(f"{name:>4} {s['label_rms']:10.2e} {s['pred_rms']:10.2e} {s['err_rms']:10.2e} "
                    f"{fmt(s['corr'])} {fmt(s['gain'])}")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tfn.action_fit", description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="checkpoint file or run directory (its best.pt)")
    parser.add_argument("--data", help="a dataset folder: fit on its steps")
    parser.add_argument("--episodes", type=int, default=None, help="with --data: its first N episodes (default all)")
    parser.add_argument("--rollouts", type=int, default=None, help="N demonstrator episodes on held-out seeds")
    parser.add_argument("--seed", type=int, default=None, help="with --rollouts: first seed (default eval.seed_start)")
    parser.add_argument("--steps", default=None, help="A:B, the steps A <= t < B of each episode")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    return run_and_report(parser, lambda progress: action_fit(args.checkpoint, args.data, args.episodes, args.rollouts,
                                                           args.seed, args.steps, progress=progress),
                          format_table, args.json, "action fit", "step")


if __name__ == "__main__":
    sys.exit(main())
