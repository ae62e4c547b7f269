"""tfn.train / tfn.evaluate end to end on the fake task; config and checkpoint errors; resume."""
import json

import numpy as np
import pytest
import torch

torch.set_num_threads(1)   # small tensors: a second thread only waits
import yaml

from tfn import checkpoint
from tfn import evaluate as tfn_evaluate
from tfn import rollout as tfn_rollout
from tfn import train as tfn_train
from tfn.config import load_config
from tfn.policies import TaskSpec

import test_tfn_fake_env  # noqa: F401  (the factory and generator below live there)


def _config(tmp_path, run="run", **train):
    cfg = {
        "task": "FakePlace-3D", "protocol": "test", "run_dir": str(tmp_path / run),
        "policy": {"max_points": 64, "neighbors1": 8, "neighbors2": 8},
        "data": {"path": str(tmp_path / "data"), "num_demos": 3, "generator": "fake"},
        "train": {"epochs": 2, "batch_size": 16, "progress": False, **train},
        "eval": {"every_epochs": 1, "episodes": 2, "env_factory": "fake"},
    }
    path = tmp_path / f"{run}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return str(path)


def test_train_then_evaluate_writes_summary(tmp_path, capsys):
    assert tfn_train.main(["--config", _config(tmp_path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("best_success", "best_normalized_success", "mean_success", "protocol", "evaluations"):
        assert key in summary
    assert summary["protocol"] == "test" and len(summary["evaluations"]) == 2
    assert summary["demonstrator_success"] == 1.0
    run = tmp_path / "run"
    for name in ("config.yaml", "metrics.jsonl", "latest.pt", "best.pt", "summary.json", "demonstrator.json"):
        assert (run / name).is_file(), name
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["kind"] for x in lines] == ["train", "eval", "train", "eval"]
    assert tfn_evaluate.main(["--checkpoint", str(run), "--episodes", "2", "--seed", "500", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["episodes"] == 2 and out["seeds"] == [500, 501]
    assert out["success_rate"] == pytest.approx(np.mean([r["success"] for r in out["results"]]))
    # best.pt on the run's own evaluation seeds reproduces the training's evaluation of that
    # snapshot (the first evaluation that reached the best success), returns included
    again = tfn_evaluate.evaluate(str(run / "best.pt"), progress=False)
    best = next(e for e in summary["evaluations"] if e["success"] == summary["best_success"])
    assert again["success_rate"] == best["success"]
    assert np.mean([r["return"] for r in again["results"]]) == pytest.approx(best["mean_return"], rel=1e-6)
    assert best["successful_seeds"] == [r["seed"] for r in again["results"] if r["success"]]
    assert len(best["successful_seeds"]) == round(best["success"] * best["episodes"])
    assert tfn_evaluate.main(["--checkpoint", str(run / "best.pt"), "--episodes", "1", "--video"]) == 0
    assert (run / "videos" / "episode_100000.mp4").is_file()
    # --set changes a task option over the run's own: here the fake task's horizon (25 steps)
    assert tfn_evaluate.main(["--checkpoint", str(run), "--episodes", "2", "--set", "horizon=3", "--json"]) == 0
    short = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert short["task_overrides"] == {"horizon": 3} and [r["steps"] for r in short["results"]] == [3, 3]
    assert again["task_overrides"] == {} and {r["steps"] for r in again["results"]} == {25}
    with pytest.raises(SystemExit) as exc:
        tfn_evaluate.main(["--checkpoint", str(run), "--set", "horizon"])
    assert exc.value.code == 2 and "key=value" in capsys.readouterr().err


def interrupt_after_epoch(monkeypatch, epoch: int):
    """Make every Workspace raise KeyboardInterrupt (Ctrl-C) when it starts training epoch
    `epoch` + 1; -> the original train_epoch, to put back."""
    original = tfn_train.Workspace.train_epoch

    def interrupted(self):
        if self.epoch == epoch:
            raise KeyboardInterrupt
        return original(self)

    monkeypatch.setattr(tfn_train.Workspace, "train_epoch", interrupted)
    return original


@pytest.mark.parametrize("train", [{}, {"resample_points": True}, {"lr_schedule": "cosine", "warmup_steps": 2}],
                         ids=["fixed", "resample", "cosine"])
def test_resume_reaches_the_same_result(tmp_path, monkeypatch, train):
    """Killed after epoch 2 of 3 then rerun == uninterrupted run (bitwise: same ops, same RNG states),
    with the clouds' subsamples fixed or drawn anew every epoch (the fake clouds have 71 points), and
    under a learning-rate schedule (its rate follows the step count, not a state to restore)."""
    tfn_train.main(["--config", _config(tmp_path, "full", epochs=3, **train)])
    cfg_path = _config(tmp_path, "killed", epochs=3, **train)
    original = interrupt_after_epoch(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        tfn_train.main(["--config", cfg_path])
    monkeypatch.setattr(tfn_train.Workspace, "train_epoch", original)
    tfn_train.main(["--config", cfg_path])
    a = checkpoint.load_raw(str(tmp_path / "full" / "latest.pt"))
    b = checkpoint.load_raw(str(tmp_path / "killed" / "latest.pt"))
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    full = json.loads((tmp_path / "full" / "summary.json").read_text())
    killed = json.loads((tmp_path / "killed" / "summary.json").read_text())
    assert [e["success"] for e in full["evaluations"]] == [e["success"] for e in killed["evaluations"]]
    epochs = [json.loads(x)["epoch"] for x in (tmp_path / "killed" / "metrics.jsonl").read_text().splitlines()]
    assert epochs == [1, 1, 2, 2, 3, 3]


def test_learning_rate_schedules():
    """Constant keeps lr; the warm-up ramps linearly to it; cosine falls from it to near zero at
    the run's last step, through lr / 2 halfway along the steps after the warm-up."""
    from tfn.schedule import learning_rate
    assert [learning_rate(1e-3, s, 10) for s in (0, 5, 9)] == [1e-3] * 3
    assert [learning_rate(1e-3, s, 10, "constant", 4) for s in range(5)] == pytest.approx(
        [2.5e-4, 5e-4, 7.5e-4, 1e-3, 1e-3])
    rates = [learning_rate(1e-3, s, 104, "cosine", 4) for s in range(104)]
    assert rates[3] == pytest.approx(1e-3) and rates[4] == pytest.approx(1e-3)
    assert rates[54] == pytest.approx(5e-4)
    assert 0 < rates[-1] < 1e-6 and all(a >= b for a, b in zip(rates[4:], rates[5:]))
    with pytest.raises(ValueError, match="step 10 outside the run's 10 steps"):
        learning_rate(1e-3, 10, 10)


def test_training_runs_at_the_scheduled_rate(tmp_path):
    """The optimizer takes each step at the schedule's rate: every epoch's metrics record the rate
    of its last step, and a warm-up as long as the run is refused with the step count."""
    from tfn.schedule import learning_rate
    tfn_train.main(["--config", _config(tmp_path, epochs=2, lr=1e-3, lr_schedule="cosine", warmup_steps=3)])
    records = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    samples = json.loads((tmp_path / "run" / "summary.json").read_text())["train_samples"]
    steps_per_epoch = -(-samples // 16)             # batches of 16
    total = 2 * steps_per_epoch
    last = learning_rate(1e-3, total - 1, total, "cosine", 3)
    assert [r["lr"] for r in records if r["kind"] == "train"] == pytest.approx(
        [learning_rate(1e-3, steps_per_epoch - 1, total, "cosine", 3), last])
    optimizer = checkpoint.load_raw(str(tmp_path / "run" / "latest.pt"))["optimizer"]
    assert [g["lr"] for g in optimizer["param_groups"]] == pytest.approx([last] * len(optimizer["param_groups"]))
    with pytest.raises(ValueError, match=f"train.warmup_steps {total} is not shorter than the run.*{total} optimizer steps"):
        tfn_train.main(["--config", _config(tmp_path, "long", epochs=2, warmup_steps=total)])
    # the refused run left nothing in the way: the same run directory takes the corrected config
    assert tfn_train.main(["--config", _config(tmp_path, "long", epochs=2, warmup_steps=total - 1)]) == 0


@pytest.mark.parametrize("override, message", [
    ("train.epoch=3", "unknown config key 'train.epoch'.*epochs"),
    ("train.lr_schedule=linear", "'train.lr_schedule' must be one of \\['constant', 'cosine'\\], got 'linear'"),
    ("train.warmup_steps=-1", "'train.warmup_steps' must be at least 0, got -1"),
    ("polcy.dropout=0", "unknown config key 'polcy'"),
    ("train.epochs=many", "must be int"),
    ("train.epochs", "key=value"),
])
def test_config_override_errors(tmp_path, override, message):
    with pytest.raises(ValueError, match=message):
        load_config(_config(tmp_path), [override])


def test_config_override_sets_the_value(tmp_path):
    assert load_config(_config(tmp_path), ["train.lr=1"]).train.lr == 1.0


def test_train_cli_refuses_an_unknown_override(tmp_path):
    with pytest.raises(SystemExit):
        tfn_train.main(["--config", _config(tmp_path), "bogus=1"])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One trained run of the fake task (1 epoch), shared by the checkpoint tests: -> (run dir,
    the raw payload of its best.pt without its path)."""
    tmp = tmp_path_factory.mktemp("trained")
    tfn_train.main(["--config", _config(tmp, epochs=1)])
    payload = checkpoint.load_raw(str(tmp / "run" / "best.pt"))
    payload.pop("path")
    return tmp / "run", payload


def test_a_missing_checkpoint_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        checkpoint.load_policy(str(tmp_path / "none.pt"))


def test_a_checkpoint_of_another_task_spec_is_refused(trained):
    run, _ = trained
    with pytest.raises(ValueError, match="differs in"):
        checkpoint.load_policy(str(run / "best.pt"), TaskSpec("PourWater-3D", ["tool", "target"], [0, 1, 5]))


def test_evaluate_reads_the_checkpoint_file_once(trained, monkeypatch):
    """A checkpoint can be large (optimizer state, history): evaluation rebuilds the policy from
    the payload it has read instead of reading the file again."""
    run, _ = trained
    reads = []
    real_load = checkpoint.torch.load
    monkeypatch.setattr(checkpoint.torch, "load", lambda *a, **k: reads.append(a[0]) or real_load(*a, **k))
    summary = tfn_evaluate.evaluate(str(run / "best.pt"), episodes=1, progress=False)
    assert reads == [str(run / "best.pt")] and summary["episodes"] == 1


def test_weights_of_another_method_are_refused(tmp_path, trained):
    _, payload = trained
    other = json.loads(json.dumps(payload["config"]))
    other["policy"]["method"] = "directvector"
    torch.save(dict(payload, config=other), tmp_path / "other.pt")
    with pytest.raises(ValueError, match="other.pt: weights do not fit method .directvector.*another method or architecture"):
        checkpoint.load_policy(str(tmp_path / "other.pt"))


def test_a_checkpoint_from_before_policy_precision_loads_as_fp32(tmp_path, trained):
    _, payload = trained
    legacy = json.loads(json.dumps(payload["config"]))
    legacy["policy"].pop("precision")
    legacy["policy"]["bf16"] = False
    torch.save(dict(payload, config=legacy), tmp_path / "legacy.pt")
    policy, loaded = checkpoint.load_policy(str(tmp_path / "legacy.pt"))
    assert loaded["config"]["policy"]["precision"] == "fp32" and policy.precision.name == "fp32"


def test_a_file_of_another_format_is_refused(tmp_path):
    torch.save({"format": "something"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not a tfn-checkpoint"):
        checkpoint.load_raw(str(tmp_path / "bad.pt"))


def test_a_run_directory_written_before_a_key_existed_resumes(tmp_path):
    """A run whose stored config (config.yaml and latest.pt's) lacks a key added since, at its
    default, holds the same config: it resumes instead of being refused."""
    path = _config(tmp_path, epochs=1)
    assert tfn_train.main(["--config", path]) == 0
    run = tmp_path / "run"
    stored = yaml.safe_load((run / "config.yaml").read_text())
    del stored["policy"]["image_size"]
    (run / "config.yaml").write_text(yaml.safe_dump(stored))
    payload = checkpoint.load_raw(str(run / "latest.pt"))
    del payload["config"]["policy"]["image_size"]
    torch.save(payload, run / "latest.pt")
    assert tfn_train.main(["--config", path]) == 0


def test_a_run_directory_refuses_another_config(tmp_path):
    tfn_train.main(["--config", _config(tmp_path, epochs=1)])
    with pytest.raises(ValueError, match="another config"):
        tfn_train.main(["--config", _config(tmp_path, epochs=1), "policy.dropout=0.1"])


@pytest.mark.parametrize("section, key", [("eval", "env_factory"), ("data", "generator")])
def test_a_checkpoint_that_names_code_is_refused_before_anything_runs(tmp_path, trained, section, key):
    """A checkpoint whose config names code ("os:system", with a shell command as its task) is
    refused by evaluation and by the visualizer; the command never runs."""
    _, payload = trained
    marker = tmp_path / "pwned"
    hostile = json.loads(json.dumps(payload["config"]))
    hostile[section][key] = "os:system"
    torch.save(dict(payload, config=hostile, task=f"touch {marker}"), tmp_path / "hostile.pt")
    with pytest.raises(ValueError, match="never name code"):
        tfn_evaluate.evaluate(str(tmp_path / "hostile.pt"), episodes=1)
    from tools import flowviz
    with pytest.raises((ValueError, flowviz.FlowvizError), match="never name code"):
        flowviz.PolicyRollout(str(tmp_path / "hostile.pt"), None)
    assert not marker.exists()


def test_a_config_that_names_code_is_refused_at_load():
    with pytest.raises(ValueError, match="never name code"):
        load_config(None, ["eval.env_factory=os:system"])


def test_an_unknown_env_factory_is_refused():
    with pytest.raises(ValueError, match="unknown env factory 'nobody'"):
        tfn_rollout.make_env("nobody", "PourWater-3D")


def test_the_legacy_factory_name_reads_as_the_registered_one():
    assert load_config(None, ["eval.env_factory=tasks:make"]).eval.env_factory == "tasks"


def test_random_bytes_do_not_pass_on_torchs_advice(tmp_path):
    """The error names the file and never suggests loading it with weights_only=False."""
    (tmp_path / "random.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ValueError) as info:
        checkpoint.load_raw(str(tmp_path / "random.pt"))
    assert "random.pt" in str(info.value) and "weights_only=False" not in str(info.value)


def test_checkpoint_loader_survives_random_and_truncated_bytes(tmp_path, trained):
    """Fuzz (bounded: 30 inputs): random bytes and truncations of a valid checkpoint give a
    ValueError naming the file, never another exception, and never torch's weights_only advice."""
    data = (trained[0] / "best.pt").read_bytes()
    rng = np.random.default_rng(1)
    cases = [rng.bytes(int(rng.integers(0, 2048))) for _ in range(10)]
    cases += [data[:int(rng.integers(0, len(data)))] for _ in range(20)]
    target = tmp_path / "fuzz.pt"
    for blob in cases:
        target.write_bytes(blob)
        with pytest.raises(ValueError, match="fuzz.pt") as info:
            checkpoint.load_raw(str(target))
        assert "weights_only=False" not in str(info.value)


@pytest.mark.parametrize("override, message", [
    ("eval.every_epochs=0", "'eval.every_epochs' must be at least 1, got 0"),
    ("policy.max_points=-5", "'policy.max_points' must be at least 16, got -5"),
    ("data.num_demos=-1", "'data.num_demos' must be at least 1, got -1"),
    ("train.lr=-1", "'train.lr' must be in"),
    ("policy.dropout=1.0", "'policy.dropout'"),
    ("policy.neighbors1=300", "'policy.neighbors1' must be in \\[1, 255\\]"),
    ("train.lr=nan", "'train.lr'"),
    ("train.device=tpu", "'train.device' must be 'cpu', 'cuda' or 'auto'"),
])
def test_config_values_are_checked_when_loaded(override, message):
    """Values out of range fail at load with the key and the value, before any work."""
    with pytest.raises(ValueError, match=message):
        load_config(None, [override])


def test_config_number_in_yaml_1_1_text_form_is_a_number():
    """A number that YAML 1.1 reads as text ("1e-4") is still a number; other text is not."""
    from tfn.config import config_from_dict
    assert config_from_dict({"train": {"lr": "1e-4"}}).train.lr == 1e-4
    with pytest.raises(ValueError, match="'train.lr' must be float"):
        config_from_dict({"train": {"lr": "fast"}})


def test_resumes_refuse_what_does_not_belong(tmp_path):
    """A latest.pt made under another config (another task, method or setting) is refused with
    its file and the differing keys; one without optimizer state likewise; a truncated
    summary.json / demonstrator.json is reported by name, and written atomically otherwise."""
    tfn_train.main(["--config", _config(tmp_path, epochs=1)])
    run = tmp_path / "run"
    latest = checkpoint.load_raw(str(run / "latest.pt"))
    latest.pop("path")
    foreign = json.loads(json.dumps(latest["config"]))
    foreign["policy"]["dropout"] = 0.25
    torch.save(dict(latest, config=foreign), run / "latest.pt")
    with pytest.raises(ValueError, match=r"latest.pt: this checkpoint was made by a run with another config "
                                         r"\(differs in \['policy.dropout'\]\)"):
        tfn_train.main(["--config", _config(tmp_path, epochs=1)])
    no_optimizer = {k: v for k, v in latest.items() if k != "optimizer"}
    torch.save(no_optimizer, run / "latest.pt")
    with pytest.raises(ValueError, match=r"latest.pt: not a resumable checkpoint \(it lacks \['optimizer'\]\)"):
        tfn_train.main(["--config", _config(tmp_path, epochs=1)])
    torch.save(latest, run / "latest.pt")
    (run / "demonstrator.json").write_text('{"seeds": [1')
    with pytest.raises(ValueError, match="demonstrator.json: not valid JSON"):
        tfn_train.main(["--config", _config(tmp_path, epochs=1)])
    (run / "demonstrator.json").unlink()
    assert tfn_train.main(["--config", _config(tmp_path, epochs=1)]) == 0
    assert json.loads((run / "summary.json").read_text())["epochs"] == 1
    assert not [p.name for p in run.iterdir() if ".tmp" in p.name]


def test_dataset_with_other_classes_is_refused(tmp_path):
    """The env and the dataset must agree on classes and action dims."""
    path = _config(tmp_path, epochs=1)
    cfg = load_config(path)
    tfn_train.ensure_dataset(cfg)
    manifest = tmp_path / "data" / "manifest.json"
    m = json.loads(manifest.read_text())
    m["class_names"] = ["tool", "water"]
    manifest.write_text(json.dumps(m))
    with pytest.raises(ValueError, match="classes"):
        tfn_train.main(["--config", path])


def test_all_seeds_aggregates(tmp_path, capsys):
    path = _config(tmp_path, epochs=1)
    assert tfn_train.main(["--config", path, "--all-seeds", "protocol_seeds=[0, 1]", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["seeds"] == [0, 1] and len(summary["per_seed_best_success"]) == 2
    assert (tmp_path / "run" / "seed_1" / "summary.json").is_file()


def test_dataset_recorded_with_other_observations_is_refused():
    """Demonstrations seen through another camera than the evaluation env's: a clear error that
    names the key; settings that only change videos are not compared."""
    class Demos:
        manifest = {"task_config": {"observation": {"camera": {"position": [1.2, 1.5, 0.1]},
                                                    "max_points": 2000, "video_size": 256}}}

    same = {"observation": {"camera": {"position": (1.2, 1.5, 0.1)}, "max_points": 2000, "video_size": 512}}
    tfn_train._check_same_env(same, Demos(), "data/x")      # tuples vs lists, video only
    other = {"observation": {"camera": {"position": [0.35, 1.8, 2.1]}, "max_points": 2000}}
    with pytest.raises(ValueError, match=r"data/x.*other observation settings \(observation.camera\)"):
        tfn_train._check_same_env(other, Demos(), "data/x")


def test_dataset_simulated_with_other_physics_is_refused():
    """The env's config records every physical SimConfig setting, defaults included (not only the
    task's overrides), so demonstrations simulated under another default are refused by name;
    the settings that only choose where kernels run are not recorded."""
    import tasks
    from fluidsim import SimConfig

    env = tasks.make("PourWater-3D")
    sim = env.unwrapped.config["sim"]
    env.close()
    assert sim["overrelaxation"] == SimConfig().overrelaxation     # a default, recorded too
    assert sim["max_particles"] == tasks.task_config("PourWater-3D")["sim"]["max_particles"]   # the override
    assert "arch" not in sim and "serial_max_particles" not in sim

    class Demos:
        manifest = {"task_config": {"sim": {**sim, "friction_rate": sim["friction_rate"] + 1.0}}}

    tfn_train._check_same_env({"sim": dict(sim)}, type("Same", (), {"manifest": {"task_config": {"sim": sim}}})(),
                              "data/x")
    with pytest.raises(ValueError, match=r"data/x.*other simulator physics \(sim.friction_rate\) than"):
        tfn_train._check_same_env({"sim": sim}, Demos(), "data/x")

    class OverridesOnly:   # a manifest of before: the task's sim overrides only
        manifest = {"task_config": {"sim": {"max_particles": sim["max_particles"]}}}

    with pytest.raises(ValueError, match=r"sim.overrelaxation.*records no value for \d+ of them"):
        tfn_train._check_same_env({"sim": sim}, OverridesOnly(), "data/x")


def test_a_solver_option_left_off_matches_datasets_made_before_it():
    """SimConfig.OPTIONAL_PHYSICS options (warm_start) are left out of the record at the value
    that computes what the solver did before they existed, so a dataset recorded without them
    matches an env that leaves them off; one that turns an option on records it and is told apart
    from such a dataset by name."""
    from fluidsim import SimConfig

    off, on = SimConfig().physics_dict(), SimConfig(warm_start=0.5).physics_dict()
    assert "warm_start" not in off and on["warm_start"] == 0.5
    assert {k: v for k, v in on.items() if k != "warm_start"} == off

    class Before:
        manifest = {"task_config": {"sim": off}}

    tfn_train._check_same_env({"sim": dict(off)}, Before(), "data/x")
    with pytest.raises(ValueError, match=r"other simulator physics \(sim.warm_start\) than the evaluation env uses; "
                                         r"regenerate"):
        tfn_train._check_same_env({"sim": on}, Before(), "data/x")
