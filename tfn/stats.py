"""The paper's statistic over training seeds (appendix, "Evaluation"): one number per (task, method).

Per evaluation epoch, the success (fraction of evaluation episodes) is averaged over the seeds;
the best epoch of that mean curve gives the method's figure, with the standard error over the
seeds at that same epoch; both are divided by the demonstrator's success on the same evaluation
seeds ("normalized success", which can exceed 1). The average of the normalized mean curve over
all evaluation epochs is reported beside it (the paper's alternative metric, robust to a lucky
epoch).
"""
from __future__ import annotations

import math

import numpy as np


def protocol_statistic(runs: list[dict]) -> dict:
    """`runs`: the summaries (tfn.train's summary.json) of one task and method at several seeds.
    -> {seeds, episodes, eval_epochs, success_curve, stderr_curve, best_epoch, best_success,
    best_success_stderr, demonstrator_success, normalized_success, stderr, mean_over_epochs}
    (stderr_curve: the standard error over seeds per epoch, raw; both None for one seed). Only the epochs every
    seed evaluated count; the demonstrator success must be the same for every seed (same
    evaluation seeds)."""
    if not runs:
        raise ValueError("protocol_statistic needs at least one run")
    where = [r.get("run_dir", "?") for r in runs]
    common = set.intersection(*[{int(e["epoch"]) for e in r.get("evaluations", [])} for r in runs])
    if not common:
        raise ValueError(f"the runs {where} have no evaluation epoch in common")
    epochs = sorted(common)
    per_seed = np.array([[next(float(e["success"]) for e in r["evaluations"] if int(e["epoch"]) == ep)
                          for ep in epochs] for r in runs])                      # (seeds, epochs)
    curve = per_seed.mean(0)
    # the first best epoch (ties within float rounding of the means go to the earlier epoch)
    best = int(np.flatnonzero(curve >= curve.max() - 1e-9)[0])
    n = len(runs)
    # one seed has no standard error: None, not 0
    stderr_curve = (per_seed.std(0, ddof=1) / math.sqrt(n)).tolist() if n > 1 else None
    stderr = stderr_curve[best] if n > 1 else None
    demos = {r.get("demonstrator_success") for r in runs}
    if len(demos) != 1:
        raise ValueError(f"the runs {where} report different demonstrator successes {sorted(map(str, demos))}: "
                         f"they were not evaluated on the same seeds")
    demo = demos.pop()
    norm = (lambda x: x / demo) if demo else (lambda x: None)
    episodes = sorted({int(e.get("episodes", 0)) for r in runs for e in r["evaluations"]})
    return {"seeds": [r.get("train_seed") for r in runs], "episodes": episodes[-1] if episodes else 0,
            "eval_epochs": epochs, "success_curve": curve.tolist(),
            "stderr_curve": stderr_curve, "best_epoch": epochs[best],
            "best_success": float(curve[best]), "best_success_stderr": stderr, "demonstrator_success": demo,
            "normalized_success": norm(float(curve[best])), "stderr": None if stderr is None else norm(stderr),
            "mean_over_epochs": norm(float(curve.mean()))}
