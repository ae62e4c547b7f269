"""What the command-line tools that analyse a checkpoint share: the rollout options, the progress
bar and the report."""
from __future__ import annotations

import argparse
import json
import sys
from typing import Callable


def add_rollout_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of a command that rolls a checkpoint out in its run's env: --checkpoint,
    --episodes, --seed, --set KEY=VALUE (repeatable; `parse_overrides` reads them)."""
    parser.add_argument("--checkpoint", required=True, help="a checkpoint file or a run directory (its best.pt)")
    parser.add_argument("--episodes", type=int, default=None, help="default: the run's eval.episodes")
    parser.add_argument("--seed", type=int, default=None, help="first seed (default: the run's eval.seed_start)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a task option over the run's own, YAML value (e.g. collision=slide); repeatable")


def run_and_report(parser: argparse.ArgumentParser, compute: Callable[[Callable[[], object]], dict],
                   format_table: Callable[[dict], str], as_json: bool, desc: str, unit: str) -> int:
    """compute(progress) under a tqdm bar on stderr (`progress()` once per `unit` done), then the
    result as `format_table`'s text and, with `as_json`, one JSON line after it. A
    FileNotFoundError or ValueError exits with status 2 and its message. -> 0."""
    from tqdm import tqdm

    bar = tqdm(desc=desc, unit=unit, file=sys.stderr)
    try:
        result = compute(bar.update)
    except (FileNotFoundError, ValueError) as e:
        bar.close()
        parser.exit(2, f"error: {e}\n")
    bar.close()
    print(format_table(result))
    if as_json:
        print(json.dumps(result, sort_keys=True))
    return 0
