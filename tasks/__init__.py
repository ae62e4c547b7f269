"""Tasks built on fluidsim: PourWater (3D, 6D) and ScoopBall (4D, 6D); registry, datasets.

`tasks.make(name, **overrides)` builds a task env from its YAML config in configs/tasks/ with
overrides merged in (unknown keys raise, listing the valid ones). Every task is also registered
with Gymnasium as `tfn/<name>-v0`. `tasks.generate_dataset` writes demonstration datasets
(`tasks.dataset` format). numpy + gymnasium only: this package never imports torch.
"""
from __future__ import annotations

import importlib

import gymnasium

from fluidsim.config import SimConfig
from fluidsim.configtools import ConfigError, expand_dotted, merge

from .config import load_yaml_config

# task name -> its YAML file in configs/tasks/
TASKS: dict[str, str] = {
    "PourWater-3D": "pourwater_3d.yaml",
    "PourWater-6D": "pourwater_6d.yaml",
    "ScoopBall-4D": "scoopball_4d.yaml",
    "ScoopBall-6D": "scoopball_6d.yaml",
}
NON_CONFIG_KWARGS = ("render_mode",)


def task_names() -> list[str]:
    return sorted(TASKS)


def task_config(name: str, **overrides) -> dict:
    """The resolved config of task `name` with `overrides` merged in (checked keys)."""
    if name not in TASKS:
        raise KeyError(f"unknown task {name!r}; valid tasks: {task_names()} "
                       f"(Gymnasium ids: {[gym_id(n) for n in task_names()]})")
    changes = expand_dotted(overrides)
    sim = changes.pop("sim", {})
    cfg = merge(load_yaml_config(TASKS[name]), changes, strict=True, where=name)
    if not isinstance(sim, dict):
        raise ConfigError(f"config key '{name}.sim' is a section of SimConfig fields, got {sim!r}")
    # the `sim` section takes any SimConfig field, typed and checked by SimConfig itself
    cfg["sim"] = merge(cfg["sim"], sim, strict=False)
    SimConfig.from_dict(cfg["sim"], where=f"{name}.sim.")
    return cfg


def make(name: str, render_mode: str | None = None, **overrides):
    """A task env (a gymnasium.Env). `name`: "PourWater-3D" (also "tfn/PourWater-3D-v0")."""
    if name.startswith("tfn/") and name.endswith("-v0"):
        name = name[len("tfn/"):-len("-v0")]
    cfg = task_config(name, **overrides)
    module, cls = cfg["env_class"].split(":")
    return getattr(importlib.import_module(module), cls)(cfg, render_mode=render_mode)


def gym_id(name: str) -> str:
    return f"tfn/{name}-v0"


def _register() -> None:
    for name in TASKS:
        if gym_id(name) not in gymnasium.registry:
            # The env truncates at its own horizon; its clouds vary in size (no passive checker).
            gymnasium.register(id=gym_id(name), entry_point="tasks:make", kwargs={"name": name},
                               disable_env_checker=True)


def generate_dataset(task_name: str, num_episodes: int, out_dir: str, seed: int = 0, **task_overrides) -> str:
    """Write (or complete) a dataset of `num_episodes` successful demonstrations; -> out_dir.

    Seeds seed, seed + 1, ... are tried in order; failures are recorded and skipped; a rerun after
    a kill continues where the manifest stops. See `tasks.generate`.
    """
    from .generate import generate_dataset as _generate
    return _generate(task_name, num_episodes, out_dir, seed, **task_overrides)


_register()
