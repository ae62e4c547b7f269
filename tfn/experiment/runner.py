"""The grid of Table 1 on Ray: every (task, method, training seed) of a protocol, one run each.

    python -m tfn.experiment --tasks PourWater-3D,ScoopBall-4D --methods toolflownet,directvector \\
        --seeds 0,1,2 --protocol cpu [--root runs] [--address auto|ray://HOST:10001] [--dry-run] [--json] \\
        [key=value ...]

The config of (task, method, protocol) is `configs/<slug>_<method>_<protocol>.yaml`, the slug
being the task name's first word in lower case and its action dimension (PourWater-3D: pour3d,
ScoopBall-4D: scoop4d; --tasks takes either). Seed k of it runs in `ROOT/<slug>_<method>_<protocol>/seed_<k>` with
`train.seed=k` (tfn.train.Workspace, which resumes from the run's `latest.pt`); a run with a
finished summary.json is skipped, so rerunning the command resumes an interrupted grid and
reruns the runs that crashed. Each dataset (`data.path`) is generated once, before the runs that
train on it, under a file lock that keeps any two processes from generating it at once; the
demonstrator is evaluated once on the evaluation seeds of the runs that share a dataset and an
evaluation (`demonstrator_key`), and each of them records that as its demonstrator.json.

Ray: by default an embedded local Ray with one CPU slot per free core (a run per slot, a GPU per
run where the config's device is `cuda`, or `auto` and the cluster has GPUs); `--address`
connects to a running cluster instead (the same code path: the root, the datasets and this
checkout must be at the same paths on every node). `--eval-tasks N` spreads each evaluation's
episodes over N Ray tasks. With `eval.background` (the `cpu` protocol's setting) a run's
evaluations go on beside its training, in a child process or in those Ray tasks; the child is
not a Ray task, so on a cluster give each run a CPU for it (`--cpus-per-run 2`: one torch thread
and the child). A crashed run does not stop the grid: the runner reports it with its
error in `ROOT/grid_summary.json` and exits 1. Refused before anything runs: unknown tasks,
methods or protocols (the message lists what exists), a run directory that holds a run of
another config (naming the differing keys), evaluation seeds among the demonstrations' env seeds.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

from .grid import CONFIG_DIR, Run, datasets, demonstrator_key, plan_grid
from .work import demonstrator_run, prepare_dataset, train_run


def free_cores() -> int:
    """Cores this process may use less the ones busy now (1-minute load average), at least 1."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores - int(os.getloadavg()[0]))


def _cluster_info(address: str | None, t0: float) -> dict:
    import ray

    res = ray.cluster_resources()
    return {"address": address or "local", "num_cpus": int(res.get("CPU", 0)), "num_gpus": int(res.get("GPU", 0)),
            "init_s": round(time.time() - t0, 2)}


def start_ray(address: str | None = None, num_cpus: int | None = None, runtime_env: dict | None = None) -> dict:
    """Connect to the Ray cluster at `address`, or start an embedded one with `num_cpus` slots
    (default: free_cores()). -> {address, num_cpus, num_gpus, init_s}."""
    import ray

    env = dict(runtime_env or {})
    env["env_vars"] = {"TQDM_DISABLE": "1", **env.get("env_vars", {})}   # no progress bars in worker logs
    t0 = time.time()
    if address:
        ray.init(address=address, runtime_env=env, logging_level="ERROR")
    else:
        ray.init(num_cpus=num_cpus or free_cores(), include_dashboard=False, runtime_env=env,
                 logging_level="ERROR")
    return _cluster_info(address, t0)


def _gpus(cfg, cluster_gpus: int) -> int:
    """GPUs a run asks Ray for: one where its device resolves to CUDA on this cluster."""
    if cfg.train.device == "cuda":
        if not cluster_gpus:
            raise ValueError(f"{cfg.run_dir}: train.device is 'cuda' but the Ray cluster has no GPU "
                             f"(use 'auto' or 'cpu', or --address a cluster with GPUs)")
        return 1
    return 1 if cfg.train.device == "auto" and cluster_gpus else 0


def _error_text(exc: BaseException) -> str:
    """The original exception of a failed Ray task as `Type: message`, with its last traceback lines."""
    cause = getattr(exc, "cause", None) or exc
    text = f"{type(cause).__name__}: {cause}".strip()
    lines = str(exc).strip().splitlines()
    return text if len(lines) <= 1 else text.splitlines()[0] + "\n" + "\n".join(lines[-8:])


def run_grid(runs: list[Run], cluster: dict, eval_tasks: int = 0, cpus_per_run: int = 1, setup=None,
             log=None) -> tuple[list[dict], list[dict]]:
    """Run the unfinished runs on the connected Ray cluster: each dataset first (a task per
    data.path), then the demonstrator's evaluation (a task per `demonstrator_key`, for the runs
    that have none recorded yet), each run after both; fills every run's `result` (status
    finished, skipped or failed with its error, and the timings). A progress line per run goes to
    `log`. -> (the datasets prepared: [{path, episodes, wall_s} or {path, error}], the
    demonstrator evaluations: [{key, run_dirs, success, wall_s} or {key, run_dirs, error}])."""
    import ray

    from ..config import config_to_dict
    from ..train import evaluation_seeds, read_demonstrator

    log = log or (lambda line: print(line, file=sys.stderr, flush=True))
    cwd = os.getcwd()
    todo = [r for r in runs if r.state != "finished"]
    for r in runs:
        if r.state == "finished":
            r.result = {"status": "skipped"}
    gpus = {id(r): _gpus(r.cfg, cluster["num_gpus"]) for r in todo}
    prepare = ray.remote(num_cpus=1)(prepare_dataset)
    data_refs = {path: prepare.remote(config_to_dict(cfg), cwd, setup) for path, cfg in datasets(todo).items()}
    demonstrate = ray.remote(num_cpus=1)(demonstrator_run)
    keys = {id(r): demonstrator_key(r.cfg) for r in todo}
    demo_refs, demo_runs = {}, {}
    for r in todo:
        key = keys[id(r)]
        if key is None or read_demonstrator(os.path.join(r.cfg.run_dir, "demonstrator.json"),
                                            evaluation_seeds(r.cfg)) is not None:
            continue
        if key not in demo_refs:
            demo_refs[key] = demonstrate.remote(config_to_dict(r.cfg), cwd, setup, data_refs[r.cfg.data.path])
        demo_runs.setdefault(key, []).append(r.cfg.run_dir)
    train = ray.remote(train_run)
    pending = {}
    for r in todo:
        ref = train.options(num_cpus=cpus_per_run, num_gpus=gpus[id(r)], max_retries=0).remote(
            config_to_dict(r.cfg), cwd, eval_tasks, cpus_per_run, setup, data_refs[r.cfg.data.path],
            demo_refs.get(keys[id(r)]))
        pending[ref] = (r, time.time())
    done = len(runs) - len(todo)
    if done:
        log(f"[tfn.experiment] {done}/{len(runs)} runs already finished (skipped)")
    while pending:
        [ref], _ = ray.wait(list(pending), num_returns=1)
        r, t_submit = pending.pop(ref)
        t_got = time.time()
        try:
            out = ray.get(ref)
        except Exception as exc:                          # a crashed run: reported, the grid goes on
            r.result = {"status": "failed", "error": _error_text(exc), "wall_s": round(t_got - t_submit, 2)}
        else:
            r.result = {"status": "finished", **{k: v for k, v in out.items() if not k.startswith("t_")},
                        "start_latency_s": round(out["t_start"] - t_submit, 3),
                        "setup_s": round(out["t_ready"] - out["t_start"], 3),
                        "run_s": round(out["t_end"] - out["t_ready"], 3),
                        "collect_latency_s": round(t_got - out["t_end"], 3), "wall_s": round(t_got - t_submit, 2)}
        done += 1
        res = r.result
        what = (f"best success {res['best_success']} (normalized {res['best_normalized_success']}) at epoch "
                f"{res['best_epoch']}" if res["status"] == "finished" else "FAILED: " + res["error"].splitlines()[0])
        log(f"[tfn.experiment] {done}/{len(runs)} {r.name}: {what} ({res['wall_s']:.1f} s)")
    prepared = []
    for path, ref in data_refs.items():
        try:
            prepared.append(ray.get(ref))
        except Exception as exc:
            prepared.append({"path": path, "error": _error_text(exc)})
    demonstrated = []
    for key, ref in demo_refs.items():
        entry = {"key": json.loads(key), "run_dirs": demo_runs[key]}
        try:
            out = ray.get(ref)
            entry.update(success=out["success"], wall_s=out["wall_s"])
        except Exception as exc:
            entry["error"] = _error_text(exc)
        demonstrated.append(entry)
    return prepared, demonstrated


def grid_summary(runs: list[Run], cluster: dict | None, wall_s: float, **about) -> dict:
    counts: dict = {}
    for r in runs:
        status = r.result.get("status", r.state)
        counts[status] = counts.get(status, 0) + 1
    from ..provenance import code_version

    return {**about, "ray": cluster, "code": code_version(), "wall_s": round(wall_s, 2), "counts": counts,
            "runs": [{"task": r.task, "method": r.method, "protocol": r.protocol, "seed": r.seed,
                      "config": r.config_path, "run_dir": r.cfg.run_dir, "state_before": r.state, **r.result}
                     for r in runs]}


def _list(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None, setup=None) -> int:
    """The command line; `setup` (a picklable callable) is run first in every Ray task, for
    programs that register their own env factories or generators."""
    parser = argparse.ArgumentParser(prog="python -m tfn.experiment", description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", required=True, help="comma-separated task names, e.g. PourWater-3D,ScoopBall-4D")
    parser.add_argument("--methods", required=True, help="comma-separated methods as the configs name them, "
                        "e.g. toolflownet,directvector,toolflownet-noskip")
    parser.add_argument("--seeds", default=None, help="comma-separated training seeds (default: each config's "
                        "protocol_seeds)")
    parser.add_argument("--protocol", required=True, help="cpu or paper (the configs' last name part)")
    parser.add_argument("--root", default="runs", help="folder of the run directories (default: runs)")
    parser.add_argument("--configs", default=CONFIG_DIR, help="config folder (default: the shipped configs/)")
    parser.add_argument("--address", default=None, help="a Ray cluster (auto, or ray://HOST:10001); default: an "
                        "embedded local Ray")
    parser.add_argument("--num-cpus", type=int, default=None, help="slots of the local Ray (default: free cores)")
    parser.add_argument("--cpus-per-run", type=int, default=1, help="CPUs (and torch threads) per run (default 1)")
    parser.add_argument("--eval-tasks", type=int, default=0, help="spread each evaluation over this many Ray "
                        "tasks (default 0: in the run's own process)")
    parser.add_argument("--dry-run", action="store_true", help="show the plan, run nothing")
    parser.add_argument("--json", action="store_true", help="print the grid summary as the last line (JSON)")
    parser.add_argument("overrides", nargs="*", help="key=value for every config, e.g. train.epochs=1 (each run "
                        "records them: a later invocation without them is another config)")
    args = parser.parse_args(argv)
    try:
        seeds = None if args.seeds is None else [int(s) for s in _list(args.seeds)]
    except ValueError:
        parser.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    for name in ("num_cpus", "cpus_per_run"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1")
    try:
        runs = plan_grid(_list(args.tasks), _list(args.methods), seeds, args.protocol, args.root, args.configs,
                         args.overrides)
        data = datasets(runs)
    except (ValueError, OSError) as e:
        parser.error(str(e))
    about = {"protocol": args.protocol, "tasks": _list(args.tasks), "methods": _list(args.methods),
             "seeds": seeds, "root": args.root, "eval_tasks": args.eval_tasks, "overrides": args.overrides}
    if args.dry_run:
        for r in runs:
            print(f"{r.state:9s} {r.name}: {r.config_path} -> {r.cfg.run_dir}")
        for path, cfg in data.items():
            present = os.path.isfile(os.path.join(path, "manifest.json"))
            print(f"dataset   {path}: {cfg.data.num_demos} demonstrations of {cfg.task} "
                  f"({'present, checked' if present else 'generated first'})")
        summary = grid_summary(runs, None, 0.0, dry_run=True, **about)
    else:
        import ray

        t0 = time.time()
        interrupted = False
        owned = not ray.is_initialized()          # a program (or test) may have connected already
        try:
            cluster = start_ray(args.address, args.num_cpus) if owned else _cluster_info(args.address, t0)
            if args.cpus_per_run > cluster["num_cpus"]:
                parser.error(f"--cpus-per-run {args.cpus_per_run} exceeds the cluster's {cluster['num_cpus']} CPUs")
            try:
                for r in runs:
                    _gpus(r.cfg, cluster["num_gpus"])
            except ValueError as e:
                parser.error(str(e))
            try:
                about["datasets"], about["demonstrators"] = run_grid(runs, cluster, args.eval_tasks,
                                                                     args.cpus_per_run, setup)
            except KeyboardInterrupt:
                # the runs still going are stopped with Ray; their latest.pt resumes them next time
                interrupted = True
                for r in runs:
                    r.result = r.result or {"status": "interrupted"}
        finally:
            if owned and ray.is_initialized():
                ray.shutdown()
        summary = grid_summary(runs, cluster, time.time() - t0, **about)
        os.makedirs(args.root, exist_ok=True)
        from ..train import write_json
        write_json(os.path.join(args.root, "grid_summary.json"), summary, indent=1)
        if interrupted:
            print(f"[tfn.experiment] interrupted: {summary['counts']}; summary {os.path.join(args.root, 'grid_summary.json')}; "
                  "rerun the same command to resume", file=sys.stderr)
            return 130
        failed = [r for r in runs if r.result.get("status") == "failed"]
        print(f"[tfn.experiment] {summary['counts']} in {summary['wall_s']:.1f} s; summary "
              f"{os.path.join(args.root, 'grid_summary.json')}; table: python -m tfn.table {args.root}"
              + (f"; rerun the same command to retry the {len(failed)} failed" if failed else ""), file=sys.stderr)
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    return 1 if summary["counts"].get("failed") else 0


if __name__ == "__main__":
    sys.exit(main())
