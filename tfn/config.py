"""Experiment configuration: YAML file + `key=value` overrides -> a typed, validated `Config`.

Sections mirror the workspace: `policy` (method and network, tfn.policies.PolicyConfig), `data`
(the demonstrations), `train` (optimisation), `eval` (closed-loop rollouts). Built by the
project's one configuration mechanism (fluidsim.configtools): unknown keys are errors that list
the valid ones, values are checked against the field types and the RANGES below, overrides are
`key=value`. Every run saves its resolved config, which reproduces it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from fluidsim.configtools import build, check_range, expand_dotted, load_yaml, merge, parse_overrides

from .data import ACTION_LABELS
from .hardware import PRECISIONS
from .pointops import NEIGHBOR_SELECTIONS
from .policies import PolicyConfig, image_channels
from .rollout import check_registry_name
from .schedule import SCHEDULES


@dataclass
class DataConfig:
    path: str = "data/PourWater-3D"      # dataset folder (tasks.dataset format); generated if missing
    num_demos: int = 100                 # kept demonstrations to train on (the first ones)
    generate_seed: int = 0               # seed handed to the generator
    generator: str = "tasks"             # a registered generator (tfn.rollout.GENERATORS), never code
    task_overrides: dict = field(default_factory=dict)   # task options, for generator and env alike


@dataclass
class TrainConfig:
    epochs: int = 500
    batch_size: int = 24
    lr: float = 1e-4                     # Adam; the peak rate under a schedule
    lr_schedule: str = "constant"        # "constant" or "cosine" (to zero over the run; tfn.schedule)
    warmup_steps: int = 0                # optimizer steps of a linear ramp up to lr first
    seed: int = 0
    cache_plans: bool = True             # cache sampling/neighbour indices per sample (same result)
    resample_points: bool = False        # a new subsample of each cloud over policy.max_points every epoch
    action_labels: str = "executed"      # the labels' action: "executed" (what the tool did) or "commanded"
    compile: bool = False                # torch.compile the MLPs (experimental: slower here, 20-50 s warm-up)
    threads: int = 0                     # torch threads (0: torch's default)
    device: str = "cpu"                  # "cpu", "cuda", or "auto": CUDA when present (the paper protocol)
    progress: bool = True                # tqdm bars on stderr


@dataclass
class EvalConfig:
    every_epochs: int = 25
    episodes: int = 25
    seed_start: int = 100000             # held-out seeds seed_start .. seed_start + episodes - 1
    env_factory: str = "tasks"           # a registered env factory (tfn.rollout.ENV_FACTORIES), never code
    normalize: bool = True               # also run the demonstrator on the same seeds
    max_steps: int = 0                   # cap per episode (0: until the env ends the episode)
    background: bool = False             # evaluate in a child process while training goes on (tfn.background)


@dataclass
class Config:
    task: str = "PourWater-3D"
    protocol: str = "cpu"                # "paper" or "cpu" (recorded in every summary)
    protocol_seeds: list = field(default_factory=lambda: [0])   # training seeds the protocol averages
    run_dir: str = "runs/default"
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


# (low, high) per numeric key, inclusive; None: unbounded. Checked when a config is loaded.
RANGES = {
    "policy.max_points": (16, None), "policy.neighbors1": (1, 255), "policy.neighbors2": (1, 255),
    "policy.radius1": (1e-6, None), "policy.radius2": (1e-6, None), "policy.ratio1": (1e-6, 1.0),
    "policy.ratio2": (1e-6, 1.0), "policy.dropout": (0.0, 0.999), "policy.target_scale": (1e-9, None),
    "policy.consistency_weight": (0.0, None), "policy.min_tool_points": (3, None),
    "policy.image_size": (15, 4096),
    "data.num_demos": (1, None), "data.generate_seed": (0, None),
    "train.epochs": (1, None), "train.batch_size": (1, None), "train.lr": (1e-12, 10.0), "train.seed": (0, None),
    "train.warmup_steps": (0, None), "train.threads": (0, 4096),
    "eval.every_epochs": (1, None), "eval.episodes": (0, None), "eval.seed_start": (0, None),
    "eval.max_steps": (0, None),
}


def _check_ranges(cfg: "Config") -> None:
    for key, (low, high) in RANGES.items():
        section, name = key.split(".")
        check_range(key, getattr(getattr(cfg, section), name), low, high)


def _check_images_asked(cfg: "Config") -> None:
    """An image input (policy.input, tfn.policies.image_direct_vector) learns from camera images,
    which the dataset and the evaluation env hold only with the task option observation.images."""
    if not image_channels(cfg.policy):       # also refuses an unknown policy.input, naming the valid ones
        return
    observation = expand_dotted(cfg.data.task_overrides or {}).get("observation")
    if not (isinstance(observation, dict) and observation.get("images") is True):
        raise ValueError(f"policy.input {cfg.policy.input!r} learns from camera images: set "
                         "data.task_overrides: {observation.images: true} (the dataset and the evaluation env "
                         "both take it), with a data.path of its own")


def config_from_dict(values: dict) -> Config:
    policy = (values or {}).get("policy")
    if isinstance(policy, dict) and "bf16" in policy:
        raise ValueError("config key 'policy.bf16' was replaced by 'policy.precision': auto (bf16 where the "
                         "hardware has it, else fp32), fp32 or bf16")
    cfg = build(Config, values or {})
    _check_ranges(cfg)
    _check_images_asked(cfg)
    cfg.data.generator = check_registry_name(cfg.data.generator, "data.generator")
    cfg.eval.env_factory = check_registry_name(cfg.eval.env_factory, "eval.env_factory")
    if cfg.policy.precision not in PRECISIONS:
        raise ValueError(f"config key 'policy.precision' must be one of {list(PRECISIONS)}, "
                         f"got {cfg.policy.precision!r}")
    if cfg.train.device not in ("cpu", "cuda", "auto"):
        raise ValueError(f"config key 'train.device' must be 'cpu', 'cuda' or 'auto', got {cfg.train.device!r}")
    if cfg.policy.neighbor_selection not in NEIGHBOR_SELECTIONS:
        raise ValueError(f"config key 'policy.neighbor_selection' must be one of {list(NEIGHBOR_SELECTIONS)}, "
                         f"got {cfg.policy.neighbor_selection!r}")
    if cfg.train.lr_schedule not in SCHEDULES:
        raise ValueError(f"config key 'train.lr_schedule' must be one of {list(SCHEDULES)}, "
                         f"got {cfg.train.lr_schedule!r}")
    if cfg.train.action_labels not in ACTION_LABELS:
        raise ValueError(f"config key 'train.action_labels' must be one of {list(ACTION_LABELS)}, "
                         f"got {cfg.train.action_labels!r}")
    if cfg.protocol not in ("paper", "cpu", "test"):
        raise ValueError(f"protocol must be 'paper', 'cpu' or 'test', got {cfg.protocol!r}")
    return cfg


def load_config(path: str | None, overrides: list[str] = ()) -> Config:
    """The Config of the YAML file at `path` (its `inherit:` chain resolved; None: the defaults)
    with `key=value` overrides, checked."""
    values = {} if path is None else load_yaml(path)
    try:
        return config_from_dict(merge(values, parse_overrides(overrides), strict=False))
    except ValueError as e:
        raise ValueError(f"{path or 'config'}: {e}") from None


def config_to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


EXECUTION_KEYS = ("train.progress", "train.threads", "eval.background")
"""Keys that change how a run executes, never what it computes: a run may be resumed with other
values, and runs that differ only in them belong to one table cell."""


def without_execution_keys(config_dict: dict) -> dict:
    """A copy of a config dict without EXECUTION_KEYS (nested sections as config_to_dict writes them)."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in config_dict.items()}
    for key in EXECUTION_KEYS:
        section, name = key.split(".")
        if isinstance(out.get(section), dict):
            out[section].pop(name, None)
    return out
