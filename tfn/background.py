"""Evaluations that run beside training (`eval.background`): one child process rolls out a
snapshot of the weights while the parent trains the next epochs.

Training a policy keeps one core busy with dense products; a rollout keeps one busy with the
simulator. On a machine with a second core (or hyperthread) the two overlap, so a run takes
about its training time plus its last evaluation instead of the sum of all of them
(docs/performance.md has the measurement). The results do not change: an evaluation depends only
on the weights it is given and the episode seeds (tests/test_tfn_background.py).

An evaluation in flight is an object with `done()` and `result()`: `result()` -> (episode records
in seed order, seconds it took), raising the evaluation's error if it failed.
"""
from __future__ import annotations

import multiprocessing
import os
import time


class Finished:
    """An evaluation that has already run (in this process)."""

    def __init__(self, results: list[dict], seconds: float):
        self._value = (results, seconds)

    def done(self) -> bool:
        return True

    def result(self) -> tuple[list[dict], float]:
        return self._value


def evaluate_weights(cfg_dict: dict, spec: dict, state: dict | None, seeds: list[int]) -> tuple[list[dict], float]:
    """Closed-loop episodes from `seeds` of the policy rebuilt on the CPU from its weights `state`
    (None: the env's demonstrator) -> (episode records in seed order, seconds). Plain data in and
    out, so that a child process or a Ray task on any node can run it."""
    from tasks.dataset import DemoDataset

    from .config import config_from_dict
    from .policies import TaskSpec, build_policy
    from .train import rollouts

    t0 = time.perf_counter()
    cfg = config_from_dict(cfg_dict)
    task_spec = TaskSpec(**spec)
    policy = None
    if state is not None:
        policy = build_policy(cfg.policy, task_spec)
        policy.load_state_dict(state)
        policy.set_compute_dtype("cpu")
        policy.eval()
    results = rollouts(cfg, task_spec, DemoDataset(cfg.data.path, task=cfg.task), policy, seeds)
    return results, time.perf_counter() - t0


def child_start(cwd: str, setup, sim_threads: int) -> None:
    """The child's preamble: the parent's folder (configs hold relative paths), one torch thread and
    `sim_threads` simulator threads unless FLUIDSIM_CPU_THREADS is set (the parent trains on the
    other core), and the program's registrations (tfn.rollout.register_*)."""
    import torch

    os.chdir(cwd)
    os.environ.setdefault("FLUIDSIM_CPU_THREADS", str(sim_threads))
    torch.set_num_threads(1)
    if setup is not None:
        setup()


class _Running:
    """An evaluation submitted to the child (a multiprocessing AsyncResult)."""

    def __init__(self, async_result):
        self._async = async_result

    def done(self) -> bool:
        return self._async.ready()

    def result(self) -> tuple[list[dict], float]:
        return self._async.get()


class BackgroundEvaluator:
    """One child process (started on first use, spawned: no state of the parent is inherited)
    that runs `evaluate_weights` calls in the order they were submitted.

    setup: a picklable function the child calls first, for programs that register their own env
    factories (a child does not inherit the parent's registrations). sim_threads: the simulator's
    thread count in the child."""

    def __init__(self, setup=None, sim_threads: int = 1):
        self.setup, self.sim_threads = setup, int(sim_threads)
        self._pool = None

    def submit(self, cfg_dict: dict, spec: dict, state: dict | None, seeds: list[int]) -> _Running:
        if self._pool is None:
            self._pool = multiprocessing.get_context("spawn").Pool(
                1, initializer=child_start, initargs=(os.getcwd(), self.setup, self.sim_threads))
        return _Running(self._pool.apply_async(evaluate_weights, (cfg_dict, spec, state, list(seeds))))

    def close(self, wait: bool = True) -> None:
        """Stop the child: after what it was given (`wait`), or at once, dropping that (a run
        that stops on an error or Ctrl-C does not wait minutes for an evaluation it discards)."""
        if self._pool is not None:
            if wait:
                self._pool.close()
                self._pool.join()
            else:
                self._pool.terminate()
            self._pool = None
