"""The paper's Table 1 from run directories: `python -m tfn.table RUN_ROOT [--out DIR]`.

Every per-seed summary under RUN_ROOT (tfn.train's summary.json with its evaluations) is grouped
into a cell by (task, row, protocol). The row is the config's method with its variant: a run
directory named `<task>_<method>-<variant>_<protocol>` (or its `seed_<k>` subfolders) is the
row `<method>-<variant>`, as the shipped configs name them; otherwise the summary's method. Each
cell holds the paper's statistic over its seeds (tfn.stats). Writes `table.md` (rows are
methods, columns are tasks and the average of the normalized success over the tasks a row has)
and `table.json`: a list of cells with `task`, `method`, `protocol`, `seeds`, `episodes`,
`normalized_success`, `stderr`, `mean_over_epochs` and the rest of the statistic.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys

import numpy as np

from .stats import protocol_statistic

_SEED_DIR = re.compile(r"^seed_\d+$")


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


def find_runs(root: str) -> list[dict]:
    """The per-seed summaries (with evaluations) under `root`; aggregate summaries are skipped."""
    runs = []
    for folder, _, files in sorted(os.walk(root)):
        if "summary.json" not in files:
            continue
        path = os.path.join(folder, "summary.json")
        try:
            with open(path) as f:
                summary = json.load(f)
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not a readable summary ({exc})") from None
        if isinstance(summary, dict) and "evaluations" in summary and "runs" not in summary:
            summary.setdefault("run_dir", folder)
            runs.append(summary)
    return runs


def table_cells(runs: list[dict]) -> list[dict]:
    groups: dict[tuple, list[dict]] = {}
    for r in runs:
        groups.setdefault((r["task"], row_name(r), r["protocol"]), []).append(r)
    cells = []
    for (task, method, protocol), members in sorted(groups.items()):
        members.sort(key=lambda r: r.get("train_seed", 0))
        cells.append({"task": task, "method": method, "protocol": protocol, **protocol_statistic(members)})
    return cells


def markdown(cells: list[dict]) -> str:
    tasks = sorted({c["task"] for c in cells})
    rows = sorted({c["method"] for c in cells})
    by = {(c["method"], c["task"]): c for c in cells}
    lines = ["| method | " + " | ".join(tasks) + " | average |", "|---" * (len(tasks) + 2) + "|"]
    for row in rows:
        values, shown = [], []
        for task in tasks:
            c = by.get((row, task))
            if c is None or c["normalized_success"] is None:
                shown.append("-")
                continue
            values.append(c["normalized_success"])
            shown.append(f"{c['normalized_success']:.3f} ± {c['stderr']:.3f} ({len(c['seeds'])} seeds, "
                         f"{c['episodes']} ep.)")
        average = f"{np.mean(values):.3f}" if values else "-"
        lines.append(f"| {row} | " + " | ".join(shown) + f" | {average} |")
    protocols = sorted({c["protocol"] for c in cells})
    lines.append("")
    lines.append(f"Normalized success at the best epoch of the mean curve over seeds ± its standard error "
                 f"(protocol: {', '.join(protocols)}).")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tfn.table", description=__doc__.splitlines()[0])
    parser.add_argument("root", help="a folder of run directories (tfn.train run_dir)")
    parser.add_argument("--out", default=None, help="where to write table.md and table.json (default: root)")
    args = parser.parse_args(argv)
    if not os.path.isdir(args.root):
        parser.error(f"{args.root}: no such folder")
    try:
        cells = table_cells(find_runs(args.root))
    except ValueError as exc:
        parser.error(str(exc))
    if not cells:
        parser.error(f"{args.root}: no run summaries (summary.json with evaluations) below it")
    out = args.out or args.root
    os.makedirs(out, exist_ok=True)
    text = markdown(cells)
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write(text)
    with open(os.path.join(out, "table.json"), "w") as f:
        json.dump(cells, f, indent=1)
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
