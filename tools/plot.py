"""Training plots of tfn.train run directories: success against epoch and the training losses.

    python -m tools.plot RUN_DIR [RUN_DIR ...] [--out FILE.png] [--normalized]

Reads each run's `metrics.jsonl` (one JSON object per line, written by tfn.train: `kind` "train"
with `epoch`, `time_s` and the method's loss terms, e.g. `loss`, `main`, `consistency`; `kind`
"eval" with `epoch`, `success`, `normalized_success`, `episodes`). Runs are grouped by method
(from `config.yaml` / `summary.json`); each group is drawn as the mean over its runs (training
seeds) with a band of one standard error (std / sqrt(n), n = runs that reached that epoch). The
PNG has one panel for success (or `--normalized` success) and one per loss term (log scale).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from collections import OrderedDict

import numpy as np

NOT_LOSSES = {"epoch", "kind", "time_s", "degenerate", "episodes", "lr"}


class PlotError(Exception):
    """Bad input: the message says what to do instead."""


def read_metrics(run_dir: str) -> list[dict]:
    """The records of `run_dir/metrics.jsonl` (PlotError naming the file if missing or broken)."""
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.isdir(run_dir):
        raise PlotError(f"{run_dir}: no such run directory (pass the run_dir of a tfn.train run)")
    if not os.path.isfile(path):
        raise PlotError(f"{path}: missing; is {run_dir} a tfn.train run directory? (it should hold "
                        "config.yaml and metrics.jsonl)")
    records = []
    with open(path) as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as e:
                raise PlotError(f"{path}:{number}: not a JSON line ({e})") from None
            if not isinstance(record, dict) or "epoch" not in record or "kind" not in record:
                raise PlotError(f"{path}:{number}: expected an object with 'epoch' and 'kind'")
            records.append(record)
    return records


def run_label(run_dir: str) -> str:
    """The run's method (and task), from summary.json or config.yaml; else the folder name."""
    for name in ("summary.json", "config.yaml"):
        path = os.path.join(run_dir, name)
        if not os.path.isfile(path):
            continue
        try:
            with open(path) as f:
                if name.endswith(".json"):
                    data = json.load(f)
                    method, task = data.get("method"), data.get("task")
                else:
                    import yaml
                    data = yaml.safe_load(f) or {}
                    method, task = (data.get("policy") or {}).get("method"), data.get("task")
        except Exception:   # an unreadable side file only costs the label
            continue
        if method:
            return f"{method} ({task})" if task else str(method)
    return os.path.basename(os.path.normpath(run_dir))


def mean_and_stderr(curves: list[dict[int, float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Curves {epoch: value} of several runs -> (epochs, mean, standard error, n runs) per epoch;
    the standard error is 0 where only one run has the epoch. None values are skipped."""
    epochs = sorted({e for c in curves for e, v in c.items() if v is not None})
    mean, err, count = [], [], []
    for e in epochs:
        vals = np.array([c[e] for c in curves if c.get(e) is not None], float)
        mean.append(vals.mean())
        err.append(vals.std(ddof=1) / np.sqrt(len(vals)) if len(vals) > 1 else 0.0)
        count.append(len(vals))
    return np.array(epochs, float), np.array(mean), np.array(err), np.array(count)


def collect(run_dirs: list[str], success_key: str = "success") -> "OrderedDict[str, dict]":
    """Group runs by label: {label: {"runs": [dirs], "success": [curve], "losses": {key: [curve]}}}."""
    groups: OrderedDict[str, dict] = OrderedDict()
    for run in run_dirs:
        records = read_metrics(run)
        if not records:
            raise PlotError(f"{os.path.join(run, 'metrics.jsonl')}: empty; the run has not finished an "
                            "epoch yet (plot it again later)")
        group = groups.setdefault(run_label(run), {"runs": [], "success": [], "losses": OrderedDict()})
        group["runs"].append(run)
        group["success"].append({int(r["epoch"]): r.get(success_key) for r in records if r["kind"] == "eval"})
        train = [r for r in records if r["kind"] == "train"]
        keys = [k for k in train[0] if k not in NOT_LOSSES and isinstance(train[0][k], (int, float))] if train else []
        for key in keys:
            group["losses"].setdefault(key, []).append({int(r["epoch"]): r.get(key) for r in train})
    return groups


def plot(run_dirs: list[str], out: str, normalized: bool = False) -> str:
    """Draw the runs' curves into the PNG `out`; -> out."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    success_key = "normalized_success" if normalized else "success"
    groups = collect(run_dirs, success_key)
    loss_keys = sorted({k for g in groups.values() for k in g["losses"]}, key=lambda k: (k != "loss", k))
    panels = 1 + len(loss_keys)
    fig, axes = plt.subplots(1, panels, figsize=(4.6 * panels, 3.8), squeeze=False)
    axes = axes[0]
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]

    def draw(ax, curves, color, label):
        epochs, mean, err, count = mean_and_stderr(curves)
        if len(epochs) == 0:
            return False
        ax.plot(epochs, mean, "-o" if len(epochs) < 30 else "-", ms=3, color=color, label=label)
        if np.any(count > 1):
            ax.fill_between(epochs, mean - err, mean + err, color=color, alpha=0.25, lw=0)
        return True

    any_success = False
    for i, (label, g) in enumerate(groups.items()):
        color = colors[i % len(colors)]
        n = len(g["runs"])
        name = f"{label}, {n} run{'s' if n > 1 else ''}"
        any_success |= draw(axes[0], g["success"], color, name)
        for ax, key in zip(axes[1:], loss_keys):
            if key in g["losses"]:
                draw(ax, g["losses"][key], color, name)
    ax = axes[0]
    ax.set_title(("normalized success" if normalized else "success") + " (mean ± s.e. over runs)")
    ax.set_xlabel("epoch")
    ax.set_ylabel(success_key)
    if any_success:
        ax.legend(fontsize=8, loc="best")
        if not normalized:
            ax.set_ylim(-0.03, 1.03)
    else:
        ax.text(0.5, 0.5, f"no '{success_key}' evaluations yet", ha="center", va="center",
                transform=ax.transAxes, color="0.4")
    for ax, key in zip(axes[1:], loss_keys):
        ax.set_title("training loss (total)" if key == "loss" else f"training loss term '{key}'")
        ax.set_xlabel("epoch")
        values = [v for g in groups.values() for c in g["losses"].get(key, []) for v in c.values() if v is not None]
        if values and min(values) > 0:
            ax.set_yscale("log")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.plot", description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR", help="tfn.train run directories (one per seed)")
    parser.add_argument("--out", default=None,
                        help="PNG to write (default RUN_DIR/training.png for one run, training.png for several)")
    parser.add_argument("--normalized", action="store_true",
                        help="plot success divided by the demonstrator's success")
    args = parser.parse_args(argv)
    out = args.out or (os.path.join(args.runs[0], "training.png") if len(args.runs) == 1 else "training.png")
    if not out.lower().endswith(".png"):
        parser.exit(2, f"error: --out {out}: give a .png file name\n")
    try:
        path = plot(args.runs, out, args.normalized)
    except PlotError as e:
        parser.exit(2, f"error: {e}\n")
    print(f"[tools.plot] wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
