"""The learning rate over a training run, as a pure function of the optimizer step.

`constant` keeps `train.lr` throughout (the paper: Adam at 1e-4 for 500 epochs). `cosine` decays
it along half a cosine from `train.lr` to zero over the run, the schedule of most recent
behavioural-cloning code (Diffusion Policy among them): a short run can start higher and still
end with small steps. Both can start with `train.warmup_steps` steps of a linear ramp from
lr / warmup_steps up to lr. The rate depends on the step count alone, with no state of its own, so
a resumed run follows the same rates as an uninterrupted one.
"""
from __future__ import annotations

import math

SCHEDULES = ("constant", "cosine")


def learning_rate(base_lr: float, step: int, total_steps: int, schedule: str = "constant",
                  warmup_steps: int = 0) -> float:
    """The rate of optimizer step `step` (0-based) of a run of `total_steps` steps.

    Warm-up: steps 0 .. warmup_steps - 1 take base_lr * (step + 1) / warmup_steps. Cosine: the
    steps after the warm-up take base_lr * (1 + cos(pi p)) / 2, with p = (step - warmup_steps) /
    (total_steps - warmup_steps) going from 0 toward 1, so the last step still moves (p < 1)."""
    if schedule not in SCHEDULES:
        raise ValueError(f"unknown learning-rate schedule {schedule!r}: one of {list(SCHEDULES)}")
    if not 0 <= step < total_steps:
        raise ValueError(f"step {step} outside the run's {total_steps} steps")
    if step < warmup_steps:
        return base_lr * (step + 1) / warmup_steps
    if schedule == "constant":
        return base_lr
    progress = (step - warmup_steps) / max(total_steps - warmup_steps, 1)
    return base_lr * 0.5 * (1.0 + math.cos(math.pi * progress))
