"""tfn.experiment: a tiny grid on an embedded local Ray (the cluster's code path), skipping finished
runs, rerunning a crashed one from its latest.pt, one dataset per task, spread evaluations, and
the refusals made before anything runs."""
import functools
import json
import os

import pytest
import yaml

import test_tfn_fake_env  # noqa: F401  (registers the "fake" env factory and generator here)
from tfn import experiment
from tfn.rollout import register_env_factory, register_generator

ray = pytest.importorskip("ray")
TESTS = os.path.dirname(os.path.abspath(__file__))


def register_test_factories(folder: str) -> None:
    """What every Ray worker runs first: the fake task, a generator that counts its calls and an
    env factory that crashes once (on its third env: the evaluation after the second epoch)."""
    def counting(task, num_episodes, out_dir, seed, **overrides):
        with open(os.path.join(folder, "generated.txt"), "a") as f:
            f.write(out_dir + "\n")
        return test_tfn_fake_env.generate(task, num_episodes, out_dir, seed, **overrides)

    def flaky(task, **overrides):
        count = os.path.join(folder, "flaky_envs.txt")
        with open(count, "a") as f:
            f.write("env\n")
        with open(count) as f:
            if len(f.readlines()) == 3:
                raise RuntimeError("the flaky env crashed")
        return test_tfn_fake_env.make(task, **overrides)

    register_generator("counting", counting)
    register_env_factory("flaky", flaky)


def _configs(folder, **eval_overrides) -> str:
    """fake3d_<method>_test.yaml for methods tfn (ToolFlowNet), dv (Direct Vector), one epoch each,
    and flaky (ToolFlowNet, two epochs, crashes once in the second)."""
    configs = folder / "configs"
    configs.mkdir(exist_ok=True)
    base = {"task": "FakePlace-3D", "protocol": "test", "protocol_seeds": [0, 1],
            "policy": {"max_points": 64, "neighbors1": 8, "neighbors2": 8},
            "data": {"path": str(folder / "data"), "num_demos": 3, "generator": "counting"},
            "train": {"epochs": 1, "batch_size": 16, "progress": False},
            "eval": {"every_epochs": 1, "episodes": 2, "env_factory": "fake", **eval_overrides}}
    (configs / "fake3d_tfn_test.yaml").write_text(yaml.safe_dump(base))
    (configs / "fake3d_dv_test.yaml").write_text(yaml.safe_dump(
        {"inherit": "fake3d_tfn_test.yaml", "policy": {"method": "directvector", "loss": "mse"}}))
    (configs / "fake3d_flaky_test.yaml").write_text(yaml.safe_dump(
        {"inherit": "fake3d_tfn_test.yaml", "train": {"epochs": 2}, "eval": {"env_factory": "flaky"}}))
    return str(configs)


@pytest.fixture(scope="module")
def local_ray():
    """One embedded Ray for the module (its start costs seconds), with this folder importable."""
    cluster = experiment.start_ray(num_cpus=2, runtime_env={"env_vars": {"PYTHONPATH": TESTS}})
    yield cluster
    ray.shutdown()


@pytest.fixture(scope="module")
def grid(tmp_path_factory, local_ray):
    """The tiny grid, 1 task x 2 methods x 2 seeds, run once through the command line."""
    folder = tmp_path_factory.mktemp("grid")
    configs = _configs(folder)
    argv = ["--tasks", "FakePlace-3D", "--methods", "tfn,dv", "--seeds", "0,1", "--protocol", "test",
            "--root", str(folder / "runs"), "--configs", configs, "--json"]
    setup = functools.partial(register_test_factories, str(folder))
    code = experiment.main(argv, setup)
    return folder, configs, setup, argv, code


def _summary(folder):
    return json.loads((folder / "runs" / "grid_summary.json").read_text())


def test_the_grid_runs_every_run_once_on_one_dataset(grid):
    folder, _, _, _, code = grid
    assert code == 0
    summary = _summary(folder)
    assert summary["counts"] == {"finished": 4} and summary["ray"]["num_cpus"] == 2
    for run in summary["runs"]:
        seed_dir = folder / "runs" / f"fake3d_{run['method']}_test" / f"seed_{run['seed']}"
        run_summary = json.loads((seed_dir / "summary.json").read_text())
        assert run_summary["train_seed"] == run["seed"] and run_summary["epochs"] == 1
        assert run["best_success"] == run_summary["best_success"]
        assert run["start_latency_s"] >= 0 and run["run_s"] > 0 and run["resumed_from_epoch"] is None
    # one generation for the four runs, before them
    assert (folder / "generated.txt").read_text().splitlines() == [str(folder / "data")]
    assert [(d["path"], d["episodes"]) for d in summary["datasets"]] == [(str(folder / "data"), 3)]
    # one demonstrator evaluation for the four runs (same dataset and evaluation), recorded by each
    [demo] = summary["demonstrators"]
    assert sorted(demo["run_dirs"]) == sorted(r["run_dir"] for r in summary["runs"]) and "error" not in demo
    records = [json.loads((folder / "runs" / f"fake3d_{r['method']}_test" / f"seed_{r['seed']}" / "demonstrator.json")
                          .read_text()) for r in summary["runs"]]
    assert all(rec == records[0] for rec in records) and records[0]["success"] == demo["success"]
    assert records[0]["seeds"] == [100000, 100001] and len(records[0]["episodes"]) == 2


def test_a_second_invocation_skips_the_finished_runs(grid, capsys):
    folder, _, setup, argv, _ = grid
    stamps = sorted(p.stat().st_mtime_ns for p in (folder / "runs").glob("*/seed_*/summary.json"))
    assert experiment.main(argv, setup) == 0
    summary = _summary(folder)
    assert summary["counts"] == {"skipped": 4}
    assert sorted(p.stat().st_mtime_ns for p in (folder / "runs").glob("*/seed_*/summary.json")) == stamps
    assert "4/4 runs already finished" in capsys.readouterr().err


def test_a_crashed_run_is_reported_and_rerun_from_its_checkpoint(grid):
    """The flaky method crashes in its second evaluation; the grid goes on (the other run), reports
    the error and exits 1; the next invocation resumes the crashed run from epoch 1."""
    folder, configs, setup, _, _ = grid
    argv = ["--tasks", "FakePlace-3D", "--methods", "tfn,flaky", "--seeds", "0", "--protocol", "test",
            "--root", str(folder / "runs"), "--configs", configs]
    assert experiment.main(argv, setup) == 1
    runs = {r["method"]: r for r in _summary(folder)["runs"]}
    assert runs["tfn"]["status"] == "skipped" and runs["flaky"]["status"] == "failed"
    assert runs["flaky"]["error"].startswith("RuntimeError: the flaky env crashed")
    assert not (folder / "runs" / "fake3d_flaky_test" / "seed_0" / "summary.json").exists()
    assert experiment.main(argv, setup) == 0
    runs = {r["method"]: r for r in _summary(folder)["runs"]}
    assert runs["flaky"]["status"] == "finished" and runs["flaky"]["resumed_from_epoch"] == 1
    assert runs["flaky"]["state_before"] == "resume"


@pytest.mark.parametrize("root, options", [
    ("spread", ["--eval-tasks", "2"]),                                  # two Ray tasks, training waits
    ("spread_background", ["--eval-tasks", "2", "eval.background=true"]),   # the same, training goes on
    ("background", ["eval.background=true"]),                           # the run's own child process
])
def test_spread_and_background_evaluations_equal_the_in_process_one(grid, root, options):
    """The episodes of each evaluation in two Ray tasks, or beside the training (in Ray tasks or in
    the run's child process, which needs the program's registrations too), give the same
    evaluations as the run that evaluated in its own process, waiting (same weights, same seeds,
    same episodes)."""
    folder, configs, setup, _, _ = grid
    argv = ["--tasks", "FakePlace-3D", "--methods", "tfn", "--seeds", "0", "--protocol", "test",
            "--root", str(folder / root), "--configs", configs, *options]
    assert experiment.main(argv, setup) == 0
    a = json.loads((folder / "runs" / "fake3d_tfn_test" / "seed_0" / "summary.json").read_text())
    b = json.loads((folder / root / "fake3d_tfn_test" / "seed_0" / "summary.json").read_text())
    for x, y in zip(a["evaluations"], b["evaluations"], strict=True):
        assert (x["epoch"], x["success"], x["episodes"]) == (y["epoch"], y["success"], y["episodes"])
        assert x["mean_return"] == pytest.approx(y["mean_return"], rel=1e-9)


def _refusal(capsys, argv) -> str:
    with pytest.raises(SystemExit) as e:
        experiment.main(argv)
    assert e.value.code == 2
    return capsys.readouterr().err


@pytest.mark.parametrize("change, message", [
    ({"--tasks": "PourWater-3D,Stir-2D"}, "unknown task 'Stir-2D' for protocol 'cpu'; known: PourWater-3D, "
                                          "PourWater-6D, ScoopBall-4D, ScoopBall-6D"),
    ({"--methods": "toolflownet,bc"}, "unknown method 'bc' for protocol 'cpu'; known: densetransformation"),
    ({"--protocol": "gpu"}, "unknown protocol 'gpu'"),
    ({"--seeds": "0,x"}, "--seeds must be comma-separated integers"),
])
def test_unknown_names_are_refused_listing_what_exists(capsys, tmp_path, change, message):
    args = {"--tasks": "PourWater-3D", "--methods": "toolflownet", "--protocol": "cpu", "--seeds": "0", **change}
    argv = [x for kv in args.items() for x in kv] + ["--root", str(tmp_path), "--dry-run"]
    assert message in _refusal(capsys, argv)


def test_a_run_directory_of_another_config_is_refused_naming_the_keys(tmp_path, capsys):
    configs = _configs(tmp_path)
    seed_dir = tmp_path / "runs" / "fake3d_tfn_test" / "seed_0"
    seed_dir.mkdir(parents=True)
    runs = experiment.plan_grid(["FakePlace-3D"], ["tfn"], [0], "test", str(tmp_path / "runs"), configs)
    from tfn.config import config_to_dict
    old = config_to_dict(runs[0].cfg)
    old["train"]["lr"] = 0.5
    (seed_dir / "config.yaml").write_text(yaml.safe_dump(old))
    (seed_dir / "latest.pt").write_bytes(b"")
    err = _refusal(capsys, ["--tasks", "FakePlace-3D", "--methods", "tfn", "--seeds", "0", "--protocol", "test",
                            "--root", str(tmp_path / "runs"), "--configs", configs, "--dry-run"])
    assert "another config (differs in ['train.lr'])" in err and str(seed_dir) in err


def test_evaluation_seeds_among_the_demonstrations_are_refused(tmp_path, capsys):
    """Before generation: the generator's first seeds; after it: the dataset's kept seeds."""
    configs = _configs(tmp_path, seed_start=1)
    argv = ["--tasks", "FakePlace-3D", "--methods", "tfn", "--seeds", "0", "--protocol", "test",
            "--root", str(tmp_path / "runs"), "--configs", configs, "--dry-run"]
    assert "evaluation seeds [1, 2] are env seeds of the demonstrations" in _refusal(capsys, argv)
    test_tfn_fake_env.generate("FakePlace-3D", 3, str(tmp_path / "data"), 40)     # kept seeds from 40
    configs = _configs(tmp_path, seed_start=41)
    argv[argv.index("--configs") + 1] = configs
    assert "evaluation seeds [41, 42] are env seeds" in _refusal(capsys, argv)


def test_a_cuda_run_on_a_cluster_without_gpus_is_refused():
    from tfn.config import Config
    cfg = Config()
    cfg.train.device = "cuda"
    with pytest.raises(ValueError, match="the Ray cluster has no GPU"):
        experiment.runner._gpus(cfg, 0)
    cfg.train.device = "auto"
    assert experiment.runner._gpus(cfg, 0) == 0 and experiment.runner._gpus(cfg, 1) == 1


def test_the_shipped_grid_maps_every_task_and_method_to_its_config(tmp_path, capsys):
    """The cpu grid of Table 1's point-cloud rows: 4 tasks x 9 methods x the protocol's 3 seeds,
    one dataset per task."""
    methods = ("toolflownet,toolflownet-noskip,toolflownet-mseaftersvd,toolflownet-pmbeforesvd,"
               "toolflownet-noconsistency,directvector,directvector-pm,densetransformation,densetransformation-pm")
    assert experiment.main(["--tasks", "PourWater-3D,PourWater-6D,ScoopBall-4D,ScoopBall-6D", "--methods", methods,
                            "--protocol", "cpu", "--root", str(tmp_path), "--dry-run", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(summary["runs"]) == 4 * 9 * 3 and summary["counts"] == {"new": 108}
    for run in summary["runs"]:
        slug = experiment.task_slug(run["task"])
        assert os.path.basename(run["config"]) == f"{slug}_{run['method']}_cpu.yaml"
        assert run["run_dir"] == os.path.join(str(tmp_path), f"{slug}_{run['method']}_cpu", f"seed_{run['seed']}")
    runs = experiment.plan_grid(["ScoopBall-6D", "PourWater-3D"], ["toolflownet", "directvector"], [0], "paper",
                                str(tmp_path))
    assert sorted(experiment.datasets(runs)) == ["data/PourWater-3D_100", "data/ScoopBall-6D_25"]


def test_task_slugs():
    assert [experiment.task_slug(t) for t in ("PourWater-3D", "PourWater-6D", "ScoopBall-4D", "ScoopBall-6D")] == \
        ["pour3d", "pour6d", "scoop4d", "scoop6d"]
    with pytest.raises(ValueError, match="not of the form"):
        experiment.task_slug("pour")


def test_overrides_reach_every_run_and_bad_ones_are_refused(tmp_path, capsys):
    runs = experiment.plan_grid(["pour3d"], ["toolflownet", "directvector"], [1], "cpu", str(tmp_path),
                                overrides=["train.epochs=3"])
    assert [(r.task, r.cfg.train.epochs, r.cfg.train.seed) for r in runs] == [("PourWater-3D", 3, 1)] * 2
    err = _refusal(capsys, ["--tasks", "PourWater-3D", "--methods", "toolflownet", "--protocol", "cpu",
                            "--root", str(tmp_path), "--dry-run", "train.epoch=3"])
    assert "train.epoch" in err and "epochs" in err


def test_an_interrupted_grid_still_writes_its_summary(tmp_path, local_ray, monkeypatch, capsys):
    """Ctrl-C while runs are going: grid_summary.json is still written, the runs that had finished
    keep their result, the others say `interrupted`, and the exit code is 130 (the shell's for
    SIGINT); rerunning the command resumes them."""
    from tfn.experiment import runner

    def interrupted_grid(runs, *args, **kwargs):
        runs[0].result = {"status": "finished", "best_success": 1.0}
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "run_grid", interrupted_grid)
    argv = ["--tasks", "FakePlace-3D", "--methods", "tfn,dv", "--seeds", "0", "--protocol", "test",
            "--root", str(tmp_path / "runs"), "--configs", _configs(tmp_path)]
    assert experiment.main(argv) == 130
    summary = json.loads((tmp_path / "runs" / "grid_summary.json").read_text())
    assert summary["counts"] == {"finished": 1, "interrupted": 1}
    assert "interrupted" in capsys.readouterr().err


def test_a_shared_demonstrator_evaluation_is_written_once_and_checked(tmp_path):
    """A run adopts the shared evaluation as its demonstrator.json only where it has none for the
    same seeds (a resumed run keeps its own), and refuses one made on other seeds."""
    from tfn.config import config_from_dict
    from tfn.experiment.work import _adopt_demonstrator

    cfg = config_from_dict({"task": "FakePlace-3D", "run_dir": str(tmp_path / "run"), "eval": {"episodes": 2}})
    shared = {"seeds": [100000, 100001], "success": 0.5, "episodes": [{"seed": 100000}, {"seed": 100001}],
              "wall_s": 1.0}
    _adopt_demonstrator(cfg, shared)
    path = tmp_path / "run" / "demonstrator.json"
    assert json.loads(path.read_text()) == {k: shared[k] for k in ("seeds", "success", "episodes")}
    _adopt_demonstrator(cfg, {**shared, "success": 1.0})          # the run's own record stays
    assert json.loads(path.read_text())["success"] == 0.5
    with pytest.raises(ValueError, match="shared demonstrator evaluation is on seeds"):
        _adopt_demonstrator(cfg, {**shared, "seeds": [7, 8]})
    assert experiment.demonstrator_key(config_from_dict({"task": "FakePlace-3D", "eval": {"episodes": 0}})) is None
