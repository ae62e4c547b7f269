"""Experiment configuration: YAML file + `key=value` overrides -> a typed, validated `Config`.

Sections mirror the workspace: `policy` (method and network, tfn.policies.PolicyConfig), `data`
(the demonstrations), `train` (optimisation), `eval` (closed-loop rollouts). Unknown keys are
errors that list the valid ones. Every run saves its resolved config, which reproduces it.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field

import yaml

from .hardware import PRECISIONS
from .policies import PolicyConfig
from .rollout import check_registry_name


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
    lr: float = 1e-4                     # Adam
    seed: int = 0
    cache_plans: bool = True             # cache sampling/neighbour indices per sample (same result)
    compile: bool = False                # torch.compile the MLPs (experimental: slower here, 20-50 s warm-up)
    threads: int = 0                     # torch threads (0: torch's default)
    device: str = "cpu"                  # "cpu" or "cuda" (the paper protocol is a GPU job)
    progress: bool = True                # tqdm bars on stderr


@dataclass
class EvalConfig:
    every_epochs: int = 25
    episodes: int = 25
    seed_start: int = 100000             # held-out seeds seed_start .. seed_start + episodes - 1
    env_factory: str = "tasks"           # a registered env factory (tfn.rollout.ENV_FACTORIES), never code
    normalize: bool = True               # also run the demonstrator on the same seeds
    max_steps: int = 0                   # cap per episode (0: until the env ends the episode)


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


def _coerce(value, typ, where: str):
    origin = typing.get_origin(typ) or typ
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if typ is float and isinstance(value, str):
        # YAML 1.1 reads "1e-4" (no dot) as a string: a number written as text is still a number
        try:
            return float(value)
        except ValueError:
            pass
    if origin in (dict, list) and isinstance(value, origin):
        return value
    if typ in (int, float, str, bool) and type(value) is typ:
        return value
    raise ValueError(f"config key '{where}' must be {getattr(typ, '__name__', typ)}, got {value!r}")


def _fill(obj, values: dict, prefix: str = "") -> None:
    hints = typing.get_type_hints(type(obj))
    names = [f.name for f in dataclasses.fields(obj)]
    for key, value in values.items():
        where = prefix + key
        if key not in names:
            raise ValueError(f"unknown config key '{where}'; valid keys here: {', '.join(names)}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ValueError(f"config key '{where}' is a section, got {value!r}")
            _fill(current, value, where + ".")
        else:
            setattr(obj, key, _coerce(value, hints[key], where))


# (low, high) per numeric key, inclusive; None: unbounded. Checked when a config is loaded.
RANGES = {
    "policy.max_points": (16, None), "policy.neighbors1": (1, 255), "policy.neighbors2": (1, 255),
    "policy.radius1": (1e-6, None), "policy.radius2": (1e-6, None), "policy.ratio1": (1e-6, 1.0),
    "policy.ratio2": (1e-6, 1.0), "policy.dropout": (0.0, 0.999), "policy.target_scale": (1e-9, None),
    "policy.consistency_weight": (0.0, None), "policy.min_tool_points": (3, None),
    "data.num_demos": (1, None), "data.generate_seed": (0, None),
    "train.epochs": (1, None), "train.batch_size": (1, None), "train.lr": (1e-12, 10.0), "train.seed": (0, None),
    "train.threads": (0, 4096),
    "eval.every_epochs": (1, None), "eval.episodes": (0, None), "eval.seed_start": (0, None),
    "eval.max_steps": (0, None),
}


def _check_ranges(cfg: "Config") -> None:
    for key, (low, high) in RANGES.items():
        section, name = key.split(".")
        value = getattr(getattr(cfg, section), name)
        if not math.isfinite(value) or (low is not None and value < low) or (high is not None and value > high):
            bounds = f"at least {low}" if high is None else f"in [{low}, {high}]"
            raise ValueError(f"config key '{key}' must be {bounds}, got {value!r}")


def parse_overrides(items: list[str]) -> dict:
    """["train.epochs=3", "run_dir=/tmp/x"] -> nested dict (values parsed as YAML scalars)."""
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like key=value (e.g. train.epochs=3)")
        key, raw = item.split("=", 1)
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = yaml.safe_load(raw) if raw != "" else ""
    return out


def config_from_dict(values: dict) -> Config:
    cfg = Config()
    policy = (values or {}).get("policy")
    if isinstance(policy, dict) and "bf16" in policy:
        raise ValueError("config key 'policy.bf16' was replaced by 'policy.precision': auto (bf16 where the "
                         "hardware has it, else fp32), fp32 or bf16")
    _fill(cfg, values or {})
    _check_ranges(cfg)
    cfg.data.generator = check_registry_name(cfg.data.generator, "data.generator")
    cfg.eval.env_factory = check_registry_name(cfg.eval.env_factory, "eval.env_factory")
    if cfg.policy.precision not in PRECISIONS:
        raise ValueError(f"config key 'policy.precision' must be one of {list(PRECISIONS)}, "
                         f"got {cfg.policy.precision!r}")
    if cfg.protocol not in ("paper", "cpu", "test"):
        raise ValueError(f"protocol must be 'paper', 'cpu' or 'test', got {cfg.protocol!r}")
    return cfg


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(path: str | None, overrides: list[str] = ()) -> Config:
    values: dict = {}
    if path is not None:
        with open(path) as f:
            values = yaml.safe_load(f) or {}
        if not isinstance(values, dict):
            raise ValueError(f"{path}: a config must be a YAML mapping")
    try:
        return config_from_dict(_merge(values, parse_overrides(list(overrides))))
    except ValueError as e:
        raise ValueError(f"{path or 'config'}: {e}") from None


def config_to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)
