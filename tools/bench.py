"""Throughput benchmarks: `python -m tools.bench {sim,render,tfn,tasks,overlap,all} [--json]`.

Each suite lives in its own module (`tools/bench_<suite>.py`) with a `run(args) -> dict` function
and an `add_arguments(parser)` function. With `--json` the last line printed is one JSON object,
which names the CPU (`lscpu`'s model name) and whether it has AVX-512.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys

SUITES = ("sim", "render", "tfn", "tasks", "overlap")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.bench", description=__doc__.splitlines()[0])
    parser.add_argument("suite", choices=SUITES + ("all",), help="which benchmark to run")
    parser.add_argument("--json", action="store_true", help="end with one JSON line of the results")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")
    args, rest = parser.parse_known_args(argv)
    suites = SUITES if args.suite == "all" else (args.suite,)
    from tfn.hardware import cpu_flags, cpu_model

    results: dict = {"cpu": cpu_model(), "avx512": "avx512f" in cpu_flags()}   # figures differ per CPU
    print(f"cpu: {results['cpu']} ({'with' if results['avx512'] else 'without'} AVX-512)")
    for name in suites:
        module = importlib.import_module(f"tools.bench_{name}")
        sub = argparse.ArgumentParser(prog=f"python -m tools.bench {name}")
        module.add_arguments(sub)
        sub_args, unknown = sub.parse_known_args(rest)
        if unknown and len(suites) == 1:
            sub.error(f"unknown arguments: {unknown}")
        check = getattr(module, "check_arguments", None)
        if check is not None:   # a suite's checks of its arguments taken together
            check(sub, sub_args)
        sub_args.quick = args.quick
        results.update(module.run(sub_args))
    if args.json:
        print(json.dumps(results, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
