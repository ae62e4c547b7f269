"""Every shipped experiment config loads and validates, is named after what it runs, and the
`cpu` protocol cuts only sizes of the `paper` one."""
import glob
import os

import pytest

from tfn.config import EXECUTION_KEYS, config_to_dict, load_config
from tfn.experiment import task_slug
from tfn.policies import METHODS
from tfn.train import differing_keys

CONFIGS = os.path.join(os.path.dirname(__file__), "..", "configs")
EXPERIMENTS = sorted(glob.glob(os.path.join(CONFIGS, "*_*_*.yaml")))
TASKS = ("PourWater-3D", "PourWater-6D", "ScoopBall-4D", "ScoopBall-6D")
POINT_CLOUD_ROWS = ("toolflownet", "toolflownet-noskip", "toolflownet-mseaftersvd", "toolflownet-pmbeforesvd",
                    "toolflownet-noconsistency", "directvector", "directvector-pm", "densetransformation",
                    "densetransformation-pm")
IMAGE_ROWS = ("directvector-d", "directvector-ds", "directvector-rgb", "directvector-rgbs", "directvector-rgbd",
              "directvector-rgbds")
# what the cpu protocol may change: sizes, the device, where the data and the run go
CPU_CUTS = {"protocol", "protocol_seeds", "run_dir", "policy.max_points", "policy.neighbors1", "policy.neighbors2",
            "policy.precision", "data.path", "data.num_demos", "train.epochs", "train.device", "eval.every_epochs",
            *EXECUTION_KEYS}   # and how a run executes (tfn.config.EXECUTION_KEYS), which changes no result


@pytest.mark.parametrize("path", EXPERIMENTS + sorted(glob.glob(os.path.join(CONFIGS, "base", "*.yaml"))),
                         ids=os.path.basename)
def test_every_config_loads_and_validates(path):
    cfg = load_config(path)
    assert cfg.protocol in ("cpu", "paper") and cfg.policy.method in METHODS


@pytest.mark.parametrize("path", EXPERIMENTS, ids=os.path.basename)
def test_a_config_is_named_after_its_task_method_and_protocol(path):
    stem = os.path.basename(path)[:-5]
    slug, method, protocol = stem.split("_")
    cfg = load_config(path)
    if cfg.task.startswith("Real-"):
        return                                           # recorded demonstrations: no simulated task
    assert task_slug(cfg.task) == slug and cfg.protocol == protocol
    assert cfg.run_dir == f"runs/{stem}"
    assert cfg.policy.method in (method, method.split("-")[0])
    assert cfg.data.path.startswith(f"data/{cfg.task}_")
    if protocol == "paper":
        assert (cfg.policy.max_points, cfg.policy.neighbors1, cfg.train.epochs) == (2000, 64, 500)
        assert cfg.train.device == "auto"
        assert (cfg.eval.every_epochs, cfg.eval.episodes, len(cfg.protocol_seeds)) == (25, 25, 5)
        assert cfg.data.num_demos == (25 if cfg.task == "ScoopBall-6D" else 100)     # the paper's demonstrations
    else:
        assert (cfg.eval.episodes, cfg.protocol_seeds, cfg.train.device) == (25, [0, 1, 2], "cpu")


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("row", POINT_CLOUD_ROWS)
def test_every_point_cloud_row_has_both_protocols_and_cpu_only_cuts_sizes(task, row):
    cpu, paper = (config_to_dict(load_config(os.path.join(CONFIGS, f"{task_slug(task)}_{row}_{p}.yaml")))
                  for p in ("cpu", "paper"))
    assert set(differing_keys(paper, cpu)) <= CPU_CUTS


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("row", IMAGE_ROWS)
def test_every_image_row_has_both_protocols_on_every_task(task, row):
    """Paper, Table 1: the six image rows on all four tasks. Each observes the camera images of a
    dataset of its own (the same demonstrations with images, shared by the six rows), the input
    and masks its name says; `cpu` cuts only sizes (and the image size) of `paper`, whose images
    are 100x100 at batch 128 (appendix)."""
    cpu, paper = (load_config(os.path.join(CONFIGS, f"{task_slug(task)}_{row}_{p}.yaml")) for p in ("cpu", "paper"))
    kind = row.split("-")[1]
    for cfg in (cpu, paper):
        assert cfg.policy.method == "directvector" and cfg.policy.loss == "mse"
        assert cfg.policy.input == {"d": "depth", "rgb": "rgb", "rgbd": "rgbd"}[kind.rstrip("s")]
        assert cfg.policy.image_masks == kind.endswith("s")
        assert cfg.data.task_overrides["observation"]["images"] is True
        assert cfg.data.path == f"data/{task}_{cfg.data.num_demos}_images"
    assert (paper.policy.image_size, paper.train.batch_size, cpu.policy.image_size) == (100, 128, 64)
    cuts = CPU_CUTS | {"policy.image_size", "train.batch_size"}
    assert set(differing_keys(config_to_dict(paper), config_to_dict(cpu))) <= cuts


def test_the_consistency_weight_is_the_papers_per_task():
    """Paper, appendix Table 7: lambda 0.5 for PourWater-3D, 0.1 for the other three tasks."""
    for task, weight in zip(TASKS, (0.5, 0.1, 0.1, 0.1)):
        for protocol in ("cpu", "paper"):
            cfg = load_config(os.path.join(CONFIGS, f"{task_slug(task)}_toolflownet_{protocol}.yaml"))
            assert cfg.policy.consistency_weight == weight and cfg.policy.loss == "pm"
