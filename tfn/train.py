"""Train a policy by behavioural cloning and evaluate it by closed-loop rollouts.

    python -m tfn.train --config configs/<task>_<method>_<protocol>.yaml [key=value ...] [--json]

The run directory (`run_dir=PATH`) holds `config.yaml` (resolved), `metrics.jsonl` (one line per
epoch and per evaluation), `latest.pt` (resumable state, written after every epoch), `best.pt` (the
best evaluated snapshot), `demonstrator.json` (demonstrator success on the evaluation seeds) and
`summary.json`. Rerunning the same command resumes from `latest.pt` and reaches the same result as an
uninterrupted run. If the dataset folder does not exist, the task's generator makes it first.
With `eval.background=true` the evaluations run in a child process while training goes on
(tfn.background); `latest.pt` then also holds the weights of those still in flight, which a
resumed run evaluates again.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import random
import sys
import time

import numpy as np
import torch
import yaml

from tasks.dataset import VIDEO_ONLY_OBSERVATION_KEYS, differing_keys

from . import checkpoint
from .background import BackgroundEvaluator, Finished
from .config import Config, config_from_dict, config_to_dict, load_config, without_execution_keys
from .data import FlowDataset, collate, to_device
from .hardware import cpu_model
from .provenance import code_version
from .policies import TaskSpec, build_policy
from .perf import tune_malloc
from .rollout import generator, run_env, run_episodes, spec_field, success_rate
from .schedule import learning_rate


def ensure_dataset(cfg: Config):
    """Open the config's dataset, generating (or completing) it with the task's generator.

    The generator is called as `generator(task_name, num_episodes, out_dir, seed, **task_overrides)`
    and must leave a tasks.dataset folder with at least `num_episodes` kept episodes at `out_dir`.
    """
    from tasks.dataset import DemoDataset  # lazily: tfn imports without the tasks package

    path = cfg.data.path
    have = 0
    if os.path.isfile(os.path.join(path, "manifest.json")):
        have = DemoDataset(path, task=cfg.task).num_episodes
    if have < cfg.data.num_demos:
        generate = generator(cfg.data.generator)
        print(f"[tfn.train] generating {cfg.data.num_demos} demonstrations of {cfg.task} into {path} "
              f"({have} present)", file=sys.stderr)
        generate(cfg.task, cfg.data.num_demos, path, cfg.data.generate_seed, **cfg.data.task_overrides)
    demos = DemoDataset(path, task=cfg.task)
    if demos.num_episodes < cfg.data.num_demos:
        raise ValueError(f"{path}: has {demos.num_episodes} episodes, the config asks for {cfg.data.num_demos}")
    demos.verify()
    return demos




def _check_same_env(env_config, demos, path: str) -> None:
    """A policy evaluated on other observations than it was trained on (another camera, point
    budget, water source), or in a simulator with other physics than its demonstrations had (a
    changed SimConfig default too), fails for a reason nobody sees: refuse, naming the differing
    keys."""
    from fluidsim import SimConfig   # here: an env exists by now, so the simulator is imported already

    made_config = (getattr(demos, "manifest", None) or {}).get("task_config", {})
    if not isinstance(env_config, dict):
        return
    for section, what, ignored in (("observation", "observation settings", VIDEO_ONLY_OBSERVATION_KEYS),
                                   ("sim", "simulator physics", ())):
        made, now = made_config.get(section), env_config.get(section)
        if made is None or now is None:
            continue
        made, now = json.loads(json.dumps(made)), json.loads(json.dumps(now))   # tuples vs lists
        differ = sorted(f"{section}.{k}" for k in set(made) | set(now)
                        if k not in ignored and made.get(k) != now.get(k))
        if differ:
            unrecorded = sorted(set(now) - set(made) - set(SimConfig.OPTIONAL_PHYSICS))
            why = (f"; it records no value for {len(unrecorded)} of them: a dataset made before datasets "
                   "recorded every simulator setting" if unrecorded and section == "sim" else "")
            raise ValueError(f"{path}: the demonstrations were recorded with other {what} "
                             f"({', '.join(differ)}) than the evaluation env uses{why}; regenerate the dataset "
                             f"(delete the folder, or set data.path to a new one)")


def write_atomic(path: str, data: bytes) -> None:
    """Write `data` to `path` atomically (a temporary file renamed onto it): a reader never sees a
    half-written file, whenever the writer is killed."""
    from tasks.dataset import atomic_write

    atomic_write(path, lambda f: f.write(data))


def write_json(path: str, obj, **dump_options) -> None:
    write_atomic(path, json.dumps(obj, **dump_options).encode())


def read_json(path: str):
    """The JSON at `path`; ValueError naming the file when it is not valid JSON."""
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e}); delete it to have it rewritten") from None


def resolve_device(name: str) -> torch.device:
    """"auto" -> CUDA when torch sees a GPU, else the CPU; "cuda" without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("train.device is 'cuda' but torch sees no CUDA device (use 'auto' or 'cpu')")
    return torch.device(name)


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _metrics_record(line: str) -> tuple[str, float]:
    """(kind, epoch) of a metrics.jsonl line; ("", inf) for a line that is not a record (the torn
    last line of a run killed while appending), so that resuming drops it."""
    try:
        record = json.loads(line)
        return str(record.get("kind", "")), int(record["epoch"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError):
        return "", math.inf


def with_defaults(config_dict: dict) -> dict:
    """A stored config with the defaults of keys added since it was written filled in (as a
    config written today would hold them); returned as stored when it no longer validates, so
    that the comparison names what differs."""
    try:
        return config_to_dict(config_from_dict(config_dict))
    except (ValueError, TypeError):  # ConfigError is a ValueError
        return config_dict


def check_run_dir_config(run_dir: str, config_dict: dict) -> None:
    """Refuse a run directory that holds a started run (config.yaml and latest.pt) of another
    config, naming the differing keys: resuming it would mix two experiments."""
    path = os.path.join(run_dir, "config.yaml")
    if not (os.path.isfile(path) and os.path.isfile(os.path.join(run_dir, "latest.pt"))):
        return
    try:
        with open(path) as f:
            old = yaml.safe_load(f)
    except yaml.YAMLError as e:
        raise ValueError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(old, dict):
        raise ValueError(f"{path}: not a config mapping; use another run_dir")
    old, new = without_execution_keys(with_defaults(old)), without_execution_keys(config_dict)
    if old != new:
        raise ValueError(f"{path}: this run directory holds a run with another config (differs in "
                         f"{differing_keys(old, new)}); use another run_dir")


def open_eval_env(cfg: Config, spec: TaskSpec, demos):
    """The evaluation env of `cfg`, checked against the dataset it was trained on (same classes,
    action dims and observation settings)."""
    env, _ = run_env(cfg.task, cfg)
    info = env.unwrapped.spec_info
    names, dims = list(spec_field(info, "class_names")), [int(d) for d in spec_field(info, "action_dims")]
    if names != spec.class_names or dims != spec.action_dims:
        raise ValueError(f"env {cfg.task} has classes {names} / action dims {dims}, the dataset "
                         f"{cfg.data.path} has {spec.class_names} / {spec.action_dims}")
    _check_same_env(getattr(env.unwrapped, "config", None), demos, cfg.data.path)
    return env


def rollouts(cfg: Config, spec: TaskSpec, demos, policy, seeds) -> list[dict]:
    """Closed-loop episodes from `seeds` in seed order, [{seed, success, steps, return}]: the
    policy's actions, or the env's demonstrator when `policy` is None."""
    env = open_eval_env(cfg, spec, demos)
    try:
        act = env.unwrapped.demonstrator() if policy is None else (lambda obs, info: policy.act(obs))
        return run_episodes(env, act, seeds, cfg.eval.max_steps, progress=cfg.train.progress)
    finally:
        env.close()


def evaluation_seeds(cfg: Config) -> list[int]:
    """The env seeds of a config's evaluation episodes: eval.seed_start onwards, eval.episodes of them."""
    return list(range(cfg.eval.seed_start, cfg.eval.seed_start + cfg.eval.episodes))


def demonstrator_record(seeds: list[int], results: list[dict]) -> dict:
    """What `demonstrator.json` holds: the evaluation seeds, the demonstrator's success on them
    (the normalizer of every evaluation) and its episodes."""
    return {"seeds": list(seeds), "success": success_rate(results), "episodes": results}


def read_demonstrator(path: str, seeds: list[int]) -> float | None:
    """The demonstrator's success that `path` records for exactly `seeds`; None when the file is
    absent or records other seeds."""
    if not os.path.isfile(path):
        return None
    cached = read_json(path)
    if isinstance(cached, dict) and cached.get("seeds") == list(seeds) and "success" in cached:
        return cached["success"]
    return None


class Workspace:
    """Wires dataset, policy, optimiser, evaluation and the run directory for one training seed."""

    def __init__(self, cfg: Config, setup=None):
        """setup: a picklable function that a background evaluation's child process calls first
        (the program's tfn.rollout registrations; eval.background)."""
        self.cfg, self.setup = cfg, setup
        self.run_dir = cfg.run_dir
        os.makedirs(self.run_dir, exist_ok=True)
        tune_malloc()
        if cfg.train.threads:
            torch.set_num_threads(cfg.train.threads)
        self.config_dict = config_to_dict(cfg)
        self._check_or_write_config()
        self.demos = ensure_dataset(cfg)
        _seed_everything(cfg.train.seed)     # after generation: same init whether or not it ran
        self.spec = TaskSpec(cfg.task, list(self.demos.class_names), list(self.demos.action_dims))
        self.device = resolve_device(cfg.train.device)
        self.policy = build_policy(cfg.policy, self.spec).to(self.device)
        self.policy.set_compute_dtype(self.device)
        if cfg.train.compile:
            for mod in self.policy.net.modules():
                if type(mod).__name__ == "MLP":
                    mod.compile(dynamic=True)
        self.optimizer = torch.optim.Adam(self.policy.parameters(), lr=cfg.train.lr)
        cache_plans = cfg.train.cache_plans and self.policy.uses_cached_plan and not cfg.train.resample_points
        self.dataset = FlowDataset(self.demos, cfg.policy.max_points, cfg.policy.target_scale,
                                   cfg.policy.hierarchy if cache_plans else None, self.policy.segmentation,
                                   episodes=range(cfg.data.num_demos), resample=cfg.train.resample_points,
                                   action_labels=cfg.train.action_labels)
        self.total_steps = cfg.train.epochs * math.ceil(len(self.dataset) / cfg.train.batch_size)
        if cfg.train.warmup_steps >= self.total_steps:
            raise ValueError(f"train.warmup_steps {cfg.train.warmup_steps} is not shorter than the run: "
                             f"{cfg.train.epochs} epochs of {len(self.dataset)} samples in batches of "
                             f"{cfg.train.batch_size} are {self.total_steps} optimizer steps")
        self.eval_seeds = evaluation_seeds(cfg)
        overlap = set(self.eval_seeds) & set(self.demos.seeds[:cfg.data.num_demos])
        if overlap:
            raise ValueError(f"evaluation seeds overlap the training demonstrations' seeds: {sorted(overlap)[:10]}")
        self.epoch = 0
        self.history: list[dict] = []
        self.best_success = -1.0
        self.pending: list[dict] = []     # evaluations in flight, in epoch order: {epoch, state[, job]}
        self._background: BackgroundEvaluator | None = None

    # --- run directory -------------------------------------------------------------------------
    def _check_or_write_config(self) -> None:
        check_run_dir_config(self.run_dir, self.config_dict)
        write_atomic(os.path.join(self.run_dir, "config.yaml"),
                     yaml.safe_dump(self.config_dict, sort_keys=False).encode())

    def _log(self, record: dict) -> None:
        with open(os.path.join(self.run_dir, "metrics.jsonl"), "a") as f:
            f.write(json.dumps(record, sort_keys=True) + "\n")

    def _resume(self) -> None:
        path = os.path.join(self.run_dir, "latest.pt")
        if not os.path.isfile(path):
            open(os.path.join(self.run_dir, "metrics.jsonl"), "w").close()
            return
        payload = checkpoint.load_raw(path)
        missing = [k for k in ("model", "optimizer", "epoch", "history", "best_success", "rng", "config")
                   if k not in payload]
        if missing:
            raise ValueError(f"{path}: not a resumable checkpoint (it lacks {missing}); use another run_dir")
        made, wanted = without_execution_keys(with_defaults(payload["config"])), without_execution_keys(self.config_dict)
        if made != wanted:
            raise ValueError(f"{path}: this checkpoint was made by a run with another config (differs in "
                             f"{differing_keys(made, wanted)}); use another run_dir")
        checkpoint.load_weights(self.policy, payload)
        try:
            self.optimizer.load_state_dict(payload["optimizer"])
        except (ValueError, KeyError, RuntimeError) as e:
            raise ValueError(f"{path}: its optimizer state does not fit this model ({e})") from None
        self.epoch = int(payload["epoch"])
        self.history = list(payload["history"])
        self.best_success = float(payload["best_success"])
        self.pending = [{"epoch": int(e), "state": state} for e, state in sorted(payload.get("pending_evals", {}).items())]
        checkpoint.set_rng_state(payload["rng"])
        # drop metrics lines written after that checkpoint (a run killed between log and save): the
        # epochs after it, and evaluations it had not yet collected (they run again)
        evaluated = {int(h["epoch"]) for h in self.history}
        metrics = os.path.join(self.run_dir, "metrics.jsonl")
        if os.path.isfile(metrics):
            with open(metrics) as f:
                lines = [ln for ln in f if ln.strip() and self._kept_on_resume(*_metrics_record(ln), evaluated)]
            write_atomic(metrics, "".join(lines).encode())
        print(f"[tfn.train] resumed {self.run_dir} at epoch {self.epoch}", file=sys.stderr)

    def _kept_on_resume(self, kind: str, epoch: float, evaluated: set) -> bool:
        return epoch <= self.epoch and (kind != "eval" or epoch in evaluated)

    def _save(self, name: str, **extra) -> None:
        checkpoint.save(os.path.join(self.run_dir, name), self.policy, self.config_dict, **extra)

    def _save_latest(self) -> None:
        self._save("latest.pt", epoch=self.epoch, optimizer=self.optimizer.state_dict(), history=self.history,
                   best_success=self.best_success, rng=checkpoint.rng_state(),
                   pending_evals={p["epoch"]: p["state"] for p in self.pending})

    # --- evaluation ----------------------------------------------------------------------------
    def rollouts(self, policy, seeds) -> list[dict]:
        """Where the evaluation episodes run (tfn.experiment spreads them over Ray tasks)."""
        return rollouts(self.cfg, self.spec, self.demos, policy, seeds)

    def demonstrator_success(self) -> float | None:
        if not self.cfg.eval.normalize:
            return None
        path = os.path.join(self.run_dir, "demonstrator.json")
        cached = read_demonstrator(path, self.eval_seeds)
        if cached is not None:
            return cached
        out = demonstrator_record(self.eval_seeds, self.rollouts(None, self.eval_seeds))
        write_json(path, out)
        return out["success"]

    def spec_dict(self) -> dict:
        return {"task": self.spec.task, "class_names": list(self.spec.class_names),
                "action_dims": list(self.spec.action_dims)}

    def weights(self) -> dict:
        """A CPU copy of the policy's weights (what an evaluation in flight rolls out)."""
        return {k: v.detach().to("cpu", copy=True) for k, v in self.policy.state_dict().items()}

    def start_evaluation(self, state: dict, seeds: list[int], current: bool = True):
        """Begin the evaluation of the weights `state` on `seeds` -> an evaluation in flight
        (tfn.background: done(), result() -> (episode records, seconds)). With eval.background
        it runs in a child process while training goes on; otherwise here and now, with this
        process's policy (`current`: `state` is its weights; else they are swapped in for the
        evaluation). tfn.experiment spreads it over Ray tasks instead."""
        if self.cfg.eval.background:
            if self._background is None:
                self._background = BackgroundEvaluator(self.setup)
            return self._background.submit(self.config_dict, self.spec_dict(), state, seeds)
        t0 = time.perf_counter()
        if not current:
            trained = self.weights()
            self.policy.load_state_dict(state)
        try:
            results = self.rollouts(self.policy, seeds)
        finally:
            if not current:
                self.policy.load_state_dict(trained)
        return Finished(results, time.perf_counter() - t0)

    def _submit_evaluation(self, epoch: int, state: dict, current: bool) -> None:
        job = self.start_evaluation(state, self.eval_seeds, current)
        self.pending.append({"epoch": epoch, "state": state, "job": job})

    def collect_evaluations(self, demo_success, wait: bool) -> bool:
        """Record the evaluations in flight that have finished, in epoch order (`wait`: all of
        them); the best one so far becomes best.pt, with the weights it evaluated. -> whether any
        was recorded."""
        recorded = False
        while self.pending and (wait or self.pending[0]["job"].done()):
            p = self.pending[0]
            results, seconds = p["job"].result()
            self.pending.pop(0)
            ev = {"success": success_rate(results), "episodes": len(results),
                  "mean_return": float(np.mean([r["return"] for r in results])) if results else 0.0,
                  "successful_seeds": [int(r["seed"]) for r in results if r["success"]]}
            ev["normalized_success"] = ev["success"] / demo_success if demo_success else None
            ev.update(epoch=p["epoch"], kind="eval", time_s=round(seconds, 3))
            self.history.append(ev)
            self._log(ev)
            if ev["success"] > self.best_success:
                self.best_success = ev["success"]
                self._save("best.pt", epoch=p["epoch"], eval=ev, weights=p["state"])
            recorded = True
        return recorded

    # --- training ------------------------------------------------------------------------------
    def train_epoch(self) -> dict:
        cfg = self.cfg.train
        self.policy.train()
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + self.epoch)
        self.dataset.set_epoch(self.epoch)
        order = torch.randperm(len(self.dataset), generator=gen).tolist()
        batches = [order[i:i + cfg.batch_size] for i in range(0, len(order), cfg.batch_size)]
        first_step = self.epoch * len(batches)
        if cfg.progress:
            from tqdm import tqdm
            batches = tqdm(batches, desc=f"epoch {self.epoch + 1}/{cfg.epochs}", leave=False)
        sums: dict[str, float] = {}
        for step, ids in enumerate(batches, start=first_step):
            batch = collate([self.dataset[i] for i in ids])
            if self.device.type != "cpu":
                batch = to_device(batch, self.device)
            loss, metrics = self.policy.compute_loss(batch)
            lr = learning_rate(cfg.lr, step, self.total_steps, cfg.lr_schedule, cfg.warmup_steps)
            for group in self.optimizer.param_groups:
                group["lr"] = lr
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + float(v) * len(ids)
        return {**{k: v / len(self.dataset) for k, v in sums.items()}, "lr": lr}

    def run(self) -> dict:
        cfg = self.cfg
        self._resume()
        closed_loop = cfg.eval.episodes > 0      # 0: recorded demonstrations, no env to roll out in
        demo_success = self.demonstrator_success() if closed_loop else None
        wait = not cfg.eval.background
        t_start = time.time()
        try:
            resumed, self.pending = self.pending, []
            for p in resumed:                  # evaluations the interrupted run had in flight
                self._submit_evaluation(p["epoch"], p["state"], current=False)
            self.collect_evaluations(demo_success, wait)
            while self.epoch < cfg.train.epochs:
                t0 = time.time()
                metrics = self.train_epoch()
                self.epoch += 1
                record = {"epoch": self.epoch, "kind": "train", "time_s": round(time.time() - t0, 3), **metrics}
                self._log(record)
                if not closed_loop and self.epoch == cfg.train.epochs:
                    self._save("best.pt", epoch=self.epoch)          # nothing to select by: the last weights
                elif closed_loop and (self.epoch % cfg.eval.every_epochs == 0 or self.epoch == cfg.train.epochs):
                    self._submit_evaluation(self.epoch, self.weights(), current=True)
                self.collect_evaluations(demo_success, wait)
                self._save_latest()
            if self.collect_evaluations(demo_success, wait=True):
                self._save_latest()
        finally:   # every evaluation is collected by now, unless the run stops on an error or Ctrl-C
            if self._background is not None:
                self._background.close(wait=not self.pending)
                self._background = None
        summary = self.summary(demo_success, time.time() - t_start)
        write_json(os.path.join(self.run_dir, "summary.json"), summary, indent=1)
        return summary

    def summary(self, demo_success, wall_s: float) -> dict:
        succ = [h["success"] for h in self.history]
        norm = (lambda x: x / demo_success if demo_success else None)
        best = max(succ) if succ else None
        mean = float(np.mean(succ)) if succ else None
        return {
            "protocol": self.cfg.protocol, "task": self.cfg.task, "method": self.cfg.policy.method,
            "train_seed": self.cfg.train.seed, "run_dir": self.run_dir, "epochs": self.epoch,
            "evaluations": self.history, "demonstrator_success": demo_success,
            "eval_seeds": [self.eval_seeds[0], self.eval_seeds[-1]] if self.eval_seeds else [],
            "best_success": best, "best_normalized_success": None if best is None else norm(best),
            "best_epoch": self.history[int(np.argmax(succ))]["epoch"] if succ else None,
            "mean_success": mean, "mean_normalized_success": None if mean is None else norm(mean),
            "num_demos": self.cfg.data.num_demos, "train_samples": len(self.dataset),
            "wall_s_this_invocation": round(wall_s, 1),
            **self.policy.precision.as_dict(), "cpu": cpu_model(), "code": code_version(),
        }


def run_all_seeds(cfg: Config) -> dict:
    """The protocol's aggregate: one run per seed in protocol_seeds (run_dir/seed_<k>) and the
    paper's statistic over them (tfn.stats.protocol_statistic: the best epoch of the mean success
    curve, its standard error over seeds, normalized by the demonstrator, and the mean over epochs)."""
    import copy

    from .stats import protocol_statistic

    runs = []
    for seed in cfg.protocol_seeds:
        one = copy.deepcopy(cfg)
        one.train.seed = int(seed)
        one.run_dir = os.path.join(cfg.run_dir, f"seed_{seed}")
        runs.append(Workspace(one).run())
    stat = protocol_statistic(runs)
    demo = stat["demonstrator_success"]
    norm = (lambda x: x / demo if demo else None)
    summary = {"protocol": cfg.protocol, "task": cfg.task, "method": cfg.policy.method, **stat,
               "seeds": list(cfg.protocol_seeds), "best_normalized_success": stat["normalized_success"],
               "mean_success": float(np.mean(stat["success_curve"])),
               "mean_normalized_success": norm(float(np.mean(stat["success_curve"]))),
               "per_seed_best_success": [r["best_success"] for r in runs], "runs": [r["run_dir"] for r in runs]}
    write_json(os.path.join(cfg.run_dir, "summary.json"), summary, indent=1)
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tfn.train", description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="YAML config (configs/<task>_<method>_<protocol>.yaml)")
    parser.add_argument("--json", action="store_true", help="print the summary as the last line (JSON)")
    parser.add_argument("--all-seeds", action="store_true",
                        help="run every seed of protocol_seeds (run_dir/seed_<k>) and aggregate")
    parser.add_argument("overrides", nargs="*", help="key=value, e.g. train.epochs=3 run_dir=runs/x")
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config, args.overrides)
    except (ValueError, OSError) as e:
        parser.error(str(e))
    summary = run_all_seeds(cfg) if args.all_seeds else Workspace(cfg).run()
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        print(f"[tfn.train] {cfg.policy.method} on {cfg.task} ({cfg.protocol}): best success "
              f"{summary['best_success']}, normalized {summary['best_normalized_success']}, run dir {cfg.run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
