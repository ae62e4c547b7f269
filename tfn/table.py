"""The paper's Table 1 from run directories: `python -m tfn.table PATH [PATH ...] [--out DIR] [--name table]`.

Each PATH is a folder (every per-seed summary.json below it: tfn.train's, with its evaluations) or
one summary file. Summaries are grouped into a cell by (task, row, protocol). The row is the
config's method with its variant: a run directory named `<task>_<method>-<variant>_<protocol>` (or
its `seed_<k>` subfolders) is the row `<method>-<variant>`, as the shipped configs name them;
otherwise the summary's method. A cell's runs must come from one recipe (same config but for the
seed, with the precision each run resolved, a key a run's config lacks counting at its default; for
bare summaries, the same epochs, demonstrations and evaluation seeds): mixing two is refused. Each
cell holds the paper's statistic over its seeds (tfn.stats), its precision and the CPUs its runs
trained on.

Writes, in the paper's layout (rows are methods in Table 1's order, columns ScoopBall-4D,
ScoopBall-6D, PourWater-3D, PourWater-6D and the average over the four):
- `<name>.md`: per protocol, the best-epoch table and the table of the mean over epochs; every
  cell shows its seeds and episodes; a cell not run is "-", the average of a row that lacks a
  task says over how many tasks it is, and that of a row whose four cells have standard errors
  shows its own (the cells' in quadrature, over four), so two rows' averages can be compared;
- `<name>.json`: a list of cells with `task`, `method`, `protocol`, `seeds`, `episodes`,
  `normalized_success`, `stderr`, `mean_over_epochs`, `precision`, `cpus` and the rest of the
  statistic;
- `<name>_curves.png` (the normalized mean success curve over seeds per task, a band of one
  standard error) and `<name>_bars.png` (the cells as bars with their standard errors).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys

import numpy as np
import yaml

from .config import EXECUTION_KEYS, Config, config_to_dict
from .stats import protocol_statistic

_SEED_DIR = re.compile(r"^seed_\d+$")
TASKS = ("ScoopBall-4D", "ScoopBall-6D", "PourWater-3D", "PourWater-6D")     # Table 1's columns
ROWS = {                                                                     # Table 1's rows, in order
    "directvector": "PCL Direct Vector (MSE)", "directvector-pm": "PCL Direct Vector (PM)",
    "densetransformation": "PCL Dense Transformation (MSE)",
    "densetransformation-pm": "PCL Dense Transformation (PM)",
    "directvector-d": "D Direct Vector", "directvector-ds": "D+S Direct Vector",
    "directvector-rgb": "RGB Direct Vector", "directvector-rgbs": "RGB+S Direct Vector",
    "directvector-rgbd": "RGBD Direct Vector", "directvector-rgbds": "RGBD+S Direct Vector",
    "toolflownet-noskip": "ToolFlowNet, No Skip Conn.", "toolflownet-mseaftersvd": "ToolFlowNet, MSE after SVD",
    "toolflownet-pmbeforesvd": "ToolFlowNet, PM before SVD",
    "toolflownet-noconsistency": "ToolFlowNet, No Consistency",
    "toolflownet": "ToolFlowNet (PM + consistency)",
}
_FIRST_ABLATION = list(ROWS).index("toolflownet-noskip")
RECIPE_KEYS = ("epochs", "num_demos", "eval_seeds")        # what a bare summary says of its recipe
NOT_RECIPE = {"run_dir", "train.seed", "protocol_seeds", *EXECUTION_KEYS}


def row_name(summary: dict) -> str:
    """The table row of a run: the method and variant its run directory is named after."""
    folder = os.path.normpath(summary.get("run_dir", ""))
    name = os.path.basename(folder)
    if _SEED_DIR.match(name):
        name = os.path.basename(os.path.dirname(folder))
    parts = name.split("_")
    if len(parts) == 3 and parts[1].split("-")[0] == summary.get("method"):
        return parts[1]
    return str(summary.get("method"))


def _row_order(row: str) -> tuple:
    """Table 1's order; other rows after the baselines, before the ablations."""
    if row in ROWS:
        i = list(ROWS).index(row)
        return (i if i < _FIRST_ABLATION else i + 1000, row)
    return (_FIRST_ABLATION, row)


def _read_summary(path: str):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable summary ({exc})") from None


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


_DEFAULTS = _flat(config_to_dict(Config()))          # every config key at its default


def _recipe(summary: dict, folder: str | None) -> dict:
    """What must be equal across the seeds of a cell: the run's config but for its seed and folder
    (config.yaml beside the summary), else what the summary records of it. The precision is the
    one the run resolved (its summary's `precision`), not the one it asked for: `auto` is fp32 on
    one CPU and bf16 on another, and `fp32` asked for on the second matches `auto` on the first."""
    recipe = {k: summary.get(k) for k in RECIPE_KEYS}
    path = os.path.join(folder, "config.yaml") if folder else None
    if path and os.path.isfile(path):
        with open(path) as f:
            config = yaml.safe_load(f)
        if isinstance(config, dict):
            # a key the run's config lacks is an option added after the run, at its default:
            # options are added with defaults that keep the former behaviour
            recipe = {k: v for k, v in {**_DEFAULTS, **_flat(config)}.items() if k not in NOT_RECIPE}
    if summary.get("precision") is not None:
        recipe["policy.precision"] = summary["precision"]
    return recipe


def find_runs(paths) -> list[dict]:
    """The per-seed summaries (with evaluations) in `paths` (folders walked, or summary files);
    aggregate summaries (tfn.train --all-seeds) are skipped."""
    runs = []
    for root in [paths] if isinstance(paths, str) else paths:
        if os.path.isfile(root):
            found = [(os.path.dirname(root), root, False)]
        else:
            found = [(folder, os.path.join(folder, "summary.json"), True)
                     for folder, _, files in sorted(os.walk(root)) if "summary.json" in files]
        for folder, path, in_run_dir in found:
            summary = _read_summary(path)
            if isinstance(summary, dict) and "evaluations" in summary and "runs" not in summary:
                if in_run_dir:
                    summary.setdefault("run_dir", folder)
                summary["_recipe"] = _recipe(summary, folder if in_run_dir else None)
                summary["_path"] = path
                runs.append(summary)
    return runs


def _check_one_recipe(members: list[dict], cell: str) -> None:
    first = members[0]["_recipe"]
    for r in members[1:]:
        keys = sorted(k for k in set(first) | set(r["_recipe"]) if first.get(k) != r["_recipe"].get(k))
        if keys:
            raise ValueError(f"cell {cell}: {members[0]['_path']} and {r['_path']} were made by different "
                             f"recipes (differ in {keys}); put them in separate tables")


def table_cells(runs: list[dict]) -> list[dict]:
    groups: dict[tuple, list[dict]] = {}
    for r in runs:
        groups.setdefault((r["task"], row_name(r), r["protocol"]), []).append(r)
    cells = []
    for (task, method, protocol), members in sorted(groups.items()):
        members.sort(key=lambda r: r.get("train_seed", 0))
        seeds = [r.get("train_seed") for r in members]
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"cell {task} / {method} / {protocol}: seed {seeds} twice "
                             f"({', '.join(r['_path'] for r in members)})")
        _check_one_recipe(members, f"{task} / {method} / {protocol}")
        clean = [{k: v for k, v in r.items() if not k.startswith("_")} for r in members]
        cells.append({"task": task, "method": method, "protocol": protocol, **protocol_statistic(clean),
                      "precision": members[0]["_recipe"].get("policy.precision"),
                      "cpus": sorted({str(r["cpu"]) for r in members if r.get("cpu")})})
    return cells


def _columns(cells: list[dict]) -> list[str]:
    return list(TASKS) + sorted({c["task"] for c in cells} - set(TASKS))


def _rows(cells: list[dict]) -> list[str]:
    return sorted({c["method"] for c in cells}, key=_row_order)


def _table(cells: list[dict], value: str, spread: str | None) -> list[str]:
    tasks, by = _columns(cells), {(c["method"], c["task"]): c for c in cells}
    lines = ["| method | row | " + " | ".join(tasks) + " | average |", "|---" * (len(tasks) + 3) + "|"]
    for row in _rows(cells):
        values, errors, shown = [], [], []
        for task in tasks:
            c = by.get((row, task))
            if c is None or c[value] is None:
                shown.append("-")
                continue
            values.append(c[value])
            errors.append(c[spread] if spread else None)
            n = len(c["seeds"])
            err = f" ± {c[spread]:.3f}" if spread and c[spread] is not None else ""
            shown.append(f"{c[value]:.3f}{err} ({n} seed{'s' * (n != 1)}, {c['episodes']} ep.)")
        if not values:
            average = "-"
        elif len(values) != len(TASKS):
            average = f"{np.mean(values):.3f} ({len(values)} of {len(TASKS)} tasks)"
        elif spread and None not in errors:
            # the cells are separate training runs, so their errors are independent: the mean of
            # four has the standard error sqrt(sum of squares) / 4
            average = f"{np.mean(values):.3f} ± {math.sqrt(sum(e * e for e in errors)) / len(errors):.3f}"
        else:
            average = f"{np.mean(values):.3f}"
        lines.append(f"| {row} | {ROWS.get(row, row)} | " + " | ".join(shown) + f" | {average} |")
    return lines


def markdown(cells: list[dict]) -> str:
    lines = []
    for protocol in sorted({c["protocol"] for c in cells}):
        mine = [c for c in cells if c["protocol"] == protocol]
        lines += [f"## Protocol `{protocol}`", "",
                  "Normalized success at the best epoch of the mean success curve over seeds ± its standard "
                  "error over seeds (the paper's Table 1 statistic):", ""]
        lines += _table(mine, "normalized_success", "stderr")
        lines += ["", "Normalized success averaged over the evaluation epochs (the paper's alternative "
                  "metric):", ""]
        lines += _table(mine, "mean_over_epochs", None)
        lines.append("")
    return "\n".join(lines)


def plot(cells: list[dict], out_prefix: str) -> list[str]:
    """`<out_prefix>_curves.png` and `<out_prefix>_bars.png`; -> the paths written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t in _columns(cells) if any(c["task"] == t for c in cells)]
    rows = _rows(cells)
    colors = {row: plt.cm.tab10(i % 10) for i, row in enumerate(rows)}
    by = {(c["method"], c["task"], c["protocol"]): c for c in cells}
    protocols = sorted({c["protocol"] for c in cells})
    fig, axes = plt.subplots(len(protocols), len(tasks), figsize=(4.2 * len(tasks), 3.4 * len(protocols)),
                             squeeze=False)
    for i, protocol in enumerate(protocols):
        for j, task in enumerate(tasks):
            ax = axes[i][j]
            for row in rows:
                c = by.get((row, task, protocol))
                if c is None or not c["demonstrator_success"]:
                    continue
                demo = c["demonstrator_success"]
                mean = np.array(c["success_curve"]) / demo
                err = np.array(c.get("stderr_curve") or [0.0] * len(mean)) / demo
                ax.plot(c["eval_epochs"], mean, marker="o", ms=3, color=colors[row], label=row)
                ax.fill_between(c["eval_epochs"], mean - err, mean + err, color=colors[row], alpha=0.2, lw=0)
            ax.set_title(f"{task} ({protocol})", fontsize=9)
            ax.set_xlabel("epoch")
            ax.set_ylabel("normalized success")
            ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="best")
    fig.tight_layout()
    paths = [f"{out_prefix}_curves.png", f"{out_prefix}_bars.png"]
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(len(protocols), 1, squeeze=False,
                             figsize=(max(6.0, len(tasks) * (1.0 + 0.25 * len(rows))), 3.6 * len(protocols)))
    width = 0.8 / max(1, len(rows))
    for i, protocol in enumerate(protocols):
        ax = axes[i][0]
        for k, row in enumerate(rows):
            xs, ys, es = [], [], []
            for j, task in enumerate(tasks):
                c = by.get((row, task, protocol))
                if c is not None and c["normalized_success"] is not None:
                    xs.append(j + (k - (len(rows) - 1) / 2) * width)
                    ys.append(c["normalized_success"])
                    es.append(c["stderr"] or 0.0)          # one seed: no error bar
            ax.bar(xs, ys, width, yerr=es if any(es) else None, capsize=2, color=colors[row], label=row)
        ax.set_xticks(range(len(tasks)), tasks)
        ax.set_ylabel("normalized success (best epoch)")
        ax.set_title(f"protocol {protocol}", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tfn.table", description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", metavar="PATH",
                        help="folders of run directories (tfn.train run_dir) or summary.json files")
    parser.add_argument("--out", default=None, help="where to write the table (default: the first PATH's folder)")
    parser.add_argument("--name", default="table", help="base name of the files written (default: table)")
    parser.add_argument("--no-plots", action="store_true", help="write the Markdown and JSON only")
    args = parser.parse_args(argv)
    for path in args.paths:
        if not os.path.exists(path):
            parser.error(f"{path}: no such folder or file")
    try:
        cells = table_cells(find_runs(args.paths))
    except ValueError as exc:
        parser.error(str(exc))
    if not cells:
        parser.error(f"{', '.join(args.paths)}: no run summaries (summary.json with evaluations) there")
    first = args.paths[0]
    out = args.out or (first if os.path.isdir(first) else os.path.dirname(first) or ".")
    os.makedirs(out, exist_ok=True)
    prefix = os.path.join(out, args.name)
    text = markdown(cells)
    with open(f"{prefix}.md", "w") as f:
        f.write(text)
    with open(f"{prefix}.json", "w") as f:
        json.dump(cells, f, indent=1)
        f.write("\n")
    if not args.no_plots:
        plot(cells, prefix)
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
