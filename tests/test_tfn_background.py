"""eval.background: evaluations in a child process while training goes on give the run an
uninterrupted in-process run gives (same evaluations, same best.pt, same weights), and a run
killed with evaluations in flight resumes them."""
import functools
import importlib
import json

import pytest
import torch

torch.set_num_threads(1)   # small tensors: a second thread only waits

from tfn import checkpoint
from tfn import train as tfn_train
from tfn.config import load_config

import test_tfn_fake_env  # noqa: F401  (registers the "fake" env factory and generator here)
from test_tfn_train import _config, interrupt_after_epoch

REGISTER_FAKE = functools.partial(importlib.import_module, "test_tfn_fake_env")
"""The child's setup: importing the fake task's module registers it there too."""


def _run(tmp_path, run, background, epochs=3):
    cfg = load_config(_config(tmp_path, run, epochs=epochs), [f"eval.background={str(background).lower()}"])
    return tfn_train.Workspace(cfg, setup=REGISTER_FAKE).run()


def _metrics(run_dir):
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


def _assert_same_run(tmp_path, a: str, b: str, summary_a: dict, summary_b: dict):
    keys = ("epoch", "success", "episodes", "mean_return", "normalized_success", "successful_seeds")
    assert [{k: e[k] for k in keys} for e in summary_a["evaluations"]] == \
           [{k: e[k] for k in keys} for e in summary_b["evaluations"]]
    assert summary_a["best_epoch"] == summary_b["best_epoch"]
    for name in ("latest.pt", "best.pt"):
        x, y = (checkpoint.load_raw(str(tmp_path / r / name)) for r in (a, b))
        assert x["epoch"] == y["epoch"], name
        for k in x["model"]:
            assert torch.equal(x["model"][k], y["model"][k]), (name, k)
    records = lambda r: sorted((m["kind"], m["epoch"]) for m in _metrics(tmp_path / r))   # noqa: E731
    assert records(a) == records(b)


def test_background_evaluation_gives_the_in_process_run(tmp_path):
    here, beside = _run(tmp_path, "here", False), _run(tmp_path, "beside", True)
    assert [e["epoch"] for e in beside["evaluations"]] == [1, 2, 3]
    _assert_same_run(tmp_path, "here", "beside", here, beside)
    best = checkpoint.load_raw(str(tmp_path / "beside" / "best.pt"))
    assert best["epoch"] == beside["best_epoch"] and best["eval"]["success"] == beside["best_success"]


class _InFlight:
    """An evaluation that never finishes (the run is killed before it does)."""

    def done(self):
        return False

    def result(self):
        raise AssertionError("an evaluation in flight was waited for")


def test_a_run_killed_with_evaluations_in_flight_resumes_them(tmp_path, monkeypatch):
    full = _run(tmp_path, "full", False)
    interrupt_after_epoch(monkeypatch, 2)
    monkeypatch.setattr(tfn_train.Workspace, "start_evaluation", lambda self, state, seeds, current=True: _InFlight())
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, "killed", True)
    latest = checkpoint.load_raw(str(tmp_path / "killed" / "latest.pt"))
    assert latest["epoch"] == 2 and sorted(latest["pending_evals"]) == [1, 2] and latest["history"] == []
    # an evaluation recorded after that checkpoint was written (killed between the two) is dropped
    with open(tmp_path / "killed" / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"epoch": 1, "kind": "eval", "success": 0.0}) + "\n")
    monkeypatch.undo()
    resumed = _run(tmp_path, "killed", False)      # eval.background changes no result: it may differ
    _assert_same_run(tmp_path, "full", "killed", full, resumed)
    assert [(m["kind"], m["epoch"]) for m in _metrics(tmp_path / "killed")] == \
           [("train", 1), ("train", 2), ("eval", 1), ("eval", 2), ("train", 3), ("eval", 3)]


def test_a_failing_background_evaluation_stops_the_run_naming_its_error(tmp_path):
    """The child lacks the fake task when no setup registers it: the run fails with that error."""
    cfg = load_config(_config(tmp_path, "nosetup", epochs=1), ["eval.background=true"])
    with pytest.raises(ValueError, match="unknown env factory 'fake'"):
        tfn_train.Workspace(cfg).run()


def register_slow_fake(seconds: float) -> None:
    """The child's setup for an evaluation that takes `seconds` per episode: the fake task under
    the name "fake", its reset slowed down."""
    import time

    from tfn.rollout import register_env_factory

    def slow(task, **overrides):
        env = test_tfn_fake_env.make(task, **overrides)
        reset = env.reset

        def slow_reset(**kwargs):
            time.sleep(seconds)
            return reset(**kwargs)

        env.reset = slow_reset
        return env

    register_env_factory("fake", slow)


def test_ctrl_c_does_not_wait_for_an_evaluation_in_flight(tmp_path, monkeypatch):
    """A run stopped while its child evaluates (episodes of 60 s) stops at once and leaves no
    child behind; latest.pt keeps the evaluation's weights for the resumed run."""
    import multiprocessing
    import time

    cfg = load_config(_config(tmp_path, "slow", epochs=3), ["eval.background=true", "eval.normalize=false"])
    interrupt_after_epoch(monkeypatch, 2)
    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        tfn_train.Workspace(cfg, setup=functools.partial(register_slow_fake, 60.0)).run()
    assert time.perf_counter() - t0 < 30.0
    assert multiprocessing.active_children() == []
    assert sorted(checkpoint.load_raw(str(tmp_path / "slow" / "latest.pt"))["pending_evals"]) == [1, 2]
