"""Command line of PourWater: run the demonstrator (`--demo`) or write a dataset (`--generate N`).

    python -m tasks.pour --demo [--dof 3|6] [--seed S] [--episodes N] [--out DIR] [--overlay] [--still] [--json]
    python -m tasks.pour --generate N --dof 3 --out DIR [--seed S]

The options, videos and JSON summary are those every task shares (`tasks.cli`); PourWater's
per-episode measures are the fractions of the water in the target, left in the cup and spilled,
and its summary adds mean_fraction_in_target.
"""
from __future__ import annotations

import sys

from .cli import main as _main


def main(argv=None) -> int:
    return _main("PourWater", argv)


if __name__ == "__main__":
    sys.exit(main())
