"""What runs inside the Ray tasks of an experiment: dataset generation, the demonstrator's
evaluation, a training run, a chunk of evaluation episodes. Plain functions of plain data (config
dicts), so that any node can run them."""
from __future__ import annotations

import contextlib
import fcntl
import os
import time


@contextlib.contextmanager
def dataset_lock(path: str):
    """An exclusive file lock beside the dataset folder, held while a process generates or opens
    it (tfn.train generates a missing or incomplete dataset when it opens one): two processes on
    any node that sees the folder never write it at once."""
    lock = os.path.abspath(path).rstrip(os.sep) + ".lock"
    os.makedirs(os.path.dirname(lock), exist_ok=True)
    with open(lock, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _enter(cwd: str, setup) -> None:
    """A Ray worker's preamble: the driver's folder (configs hold paths relative to it) and the
    program's registrations (tfn.rollout.register_*), which every process must make."""
    if not os.path.isdir(cwd):
        raise FileNotFoundError(f"{cwd}: the runner's folder is not on this node (the checkout, data and "
                                f"run root must be at the same paths on every node)")
    os.chdir(cwd)
    if setup is not None:
        setup()


def prepare_dataset(cfg_dict: dict, cwd: str, setup=None) -> dict:
    """Generate (or complete and verify) a dataset, holding its lock."""
    from ..config import config_from_dict
    from ..train import ensure_dataset

    _enter(cwd, setup)
    cfg = config_from_dict(cfg_dict)
    t0 = time.time()
    with dataset_lock(cfg.data.path):
        demos = ensure_dataset(cfg)
    return {"path": cfg.data.path, "episodes": demos.num_episodes, "wall_s": round(time.time() - t0, 2)}


def demonstrator_run(cfg_dict: dict, cwd: str, setup=None, dataset: dict | None = None) -> dict:
    """The demonstrator's episodes on a config's evaluation seeds (tfn.train.demonstrator_record,
    and its wall time), made once for every run that shares its dataset and evaluation: each
    run's success is divided by it. `dataset`: its prepare_dataset result (Ray starts this after it)."""
    from tasks.dataset import DemoDataset

    from ..config import config_from_dict
    from ..policies import TaskSpec
    from ..train import demonstrator_record, evaluation_seeds, rollouts

    _enter(cwd, setup)
    cfg = config_from_dict(cfg_dict)
    t0 = time.time()
    with dataset_lock(cfg.data.path):
        demos = DemoDataset(cfg.data.path, task=cfg.task)
    spec = TaskSpec(cfg.task, list(demos.class_names), list(demos.action_dims))
    seeds = evaluation_seeds(cfg)
    record = demonstrator_record(seeds, rollouts(cfg, spec, demos, None, seeds))
    return {**record, "wall_s": round(time.time() - t0, 2)}


def train_run(cfg_dict: dict, cwd: str, eval_tasks: int = 0, threads: int = 1, setup=None,
              dataset: dict | None = None, demonstrator: dict | None = None) -> dict:
    """One run (tfn.train.Workspace, resumed from its latest.pt) on `threads` CPUs, timed (with
    eval.background its evaluations run in a child process on one of them, which Ray does not
    see: the machine's second core where a run is given one); `dataset` is the result of
    its prepare_dataset task (passed so that Ray starts the run after it), `demonstrator` that of
    its demonstrator_run task (None: the run evaluates the demonstrator itself), written as the
    run's demonstrator.json unless that already holds the same seeds."""
    t_start = time.time()
    import torch

    from .. import checkpoint
    from ..config import config_from_dict
    from ..train import Workspace

    _enter(cwd, setup)
    cfg = config_from_dict(cfg_dict)
    if demonstrator is not None:
        _adopt_demonstrator(cfg, demonstrator)
    if not cfg.train.threads:   # a background evaluation (eval.background) takes one of the run's CPUs
        torch.set_num_threads(max(1, int(threads) - int(cfg.eval.background)))
    latest = os.path.join(cfg.run_dir, "latest.pt")
    resumed = int(checkpoint.load_raw(latest)["epoch"]) if os.path.isfile(latest) else None
    cls = Workspace if eval_tasks <= 1 else _spread_workspace(eval_tasks, cwd, setup)
    with dataset_lock(cfg.data.path):
        ws = cls(cfg, setup=setup)
    t_ready = time.time()
    summary = ws.run()
    t_end = time.time()
    keys = ("best_success", "best_normalized_success", "best_epoch", "mean_success", "demonstrator_success",
            "epochs", "precision")
    return {**{k: summary.get(k) for k in keys}, "resumed_from_epoch": resumed, "device": str(ws.device),
            "t_start": t_start, "t_ready": t_ready, "t_end": t_end}


def _adopt_demonstrator(cfg, demonstrator: dict) -> None:
    """Write a shared demonstrator evaluation as the run's demonstrator.json, where the run has none
    for the same evaluation seeds (a resumed run keeps its own)."""
    from ..train import evaluation_seeds, read_demonstrator, write_json

    path = os.path.join(cfg.run_dir, "demonstrator.json")
    if demonstrator["seeds"] != evaluation_seeds(cfg):
        raise ValueError(f"{cfg.run_dir}: the shared demonstrator evaluation is on seeds "
                         f"{demonstrator['seeds'][:3]}..., not this run's")
    if read_demonstrator(path, demonstrator["seeds"]) is None:
        os.makedirs(cfg.run_dir, exist_ok=True)
        write_json(path, {k: demonstrator[k] for k in ("seeds", "success", "episodes")})


def episodes_chunk(cfg_dict: dict, spec: dict, state, seeds: list[int], cwd: str, setup=None) -> tuple[list[dict], float]:
    """Evaluation episodes from `seeds` in a Ray task (tfn.background.evaluate_weights: the policy
    rebuilt from its weights on the CPU; `state` None: the demonstrator) -> (records, seconds)."""
    from ..background import evaluate_weights

    _enter(cwd, setup)
    return evaluate_weights(cfg_dict, spec, state, seeds)


class RayEvaluation:
    """An evaluation in flight as Ray tasks over contiguous seed chunks (tfn.background's
    done() / result() -> (records in seed order, seconds: its longest chunk))."""

    def __init__(self, refs: list):
        self.refs = refs

    def done(self) -> bool:
        import ray

        ready, _ = ray.wait(self.refs, num_returns=len(self.refs), timeout=0)
        return len(ready) == len(self.refs)

    def result(self) -> tuple[list[dict], float]:
        import ray

        parts = ray.get(self.refs)
        return [r for records, _ in parts for r in records], max((s for _, s in parts), default=0.0)


def _spread_workspace(num_tasks: int, cwd: str, setup):
    """A Workspace whose evaluation episodes run as `num_tasks` Ray tasks (contiguous seed chunks,
    results in seed order, so the evaluation is the one a single process makes)."""
    import ray

    from ..train import Workspace

    remote = ray.remote(num_cpus=1)(episodes_chunk)

    class SpreadWorkspace(Workspace):
        def _spread(self, state, seeds) -> RayEvaluation:
            seeds = list(seeds)
            state = None if state is None else ray.put(state)
            size = -(-len(seeds) // num_tasks)
            chunks = [seeds[i:i + size] for i in range(0, len(seeds), size)]
            return RayEvaluation([remote.remote(self.config_dict, self.spec_dict(), state, c, cwd, setup)
                                  for c in chunks])

        def rollouts(self, policy, seeds):
            state = None if policy is None else {k: v.detach().cpu() for k, v in policy.state_dict().items()}
            return self._spread(state, seeds).result()[0]

        def start_evaluation(self, state, seeds, current=True):
            return self._spread(state, seeds)

    return SpreadWorkspace
