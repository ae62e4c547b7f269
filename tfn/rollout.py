"""Closed-loop evaluation through the task API: `env.reset(seed=s)`, `env.step(a)`, `info["success"]`.

The env is made by a registered factory (default "tasks": `tasks.make`) called as
`factory(task_name, **task_overrides)`. An episode ends when the env says terminated or truncated
(or after `max_steps` when given); its success is `info["success"]` of the last step. An env whose
observation has the renderer's object-id image `seg` (task option `observation.images: true`) is
wrapped (ClassSegmentation) so that its observations also carry `seg_class`, the class index per
pixel that the datasets record and the image methods read.

Trust model: configs, checkpoints and datasets are data, and data never selects code. They name
an env factory or a dataset generator by a registered name; the code behind a name is whatever
the running program registered (`register_env_factory`, `register_generator`), the project's
own "tasks" by default. A name nobody registered is refused, whatever the file says.
"""
from __future__ import annotations

import re
from typing import Callable, Sequence

import numpy as np

from fluidsim.configtools import expand_dotted, merge


def _tasks_make(task: str, **kwargs):
    import tasks

    return tasks.make(task, **kwargs)


def _tasks_generate(task: str, num_episodes: int, out_dir: str, seed: int = 0, **overrides):
    import tasks

    return tasks.generate_dataset(task, num_episodes, out_dir, seed, **overrides)


ENV_FACTORIES: dict[str, Callable] = {"tasks": _tasks_make}
"""name -> factory(task_name, **task_overrides) -> env."""
def _recorded_only(task: str, num_episodes: int, out_dir: str, seed: int, **_overrides) -> None:
    raise FileNotFoundError(f"{out_dir}: {num_episodes} recorded demonstrations of {task} are needed and nothing "
                            f"generates them: convert recordings with `python -m tfn.real convert RECORDING {out_dir}` "
                            f"(docs/real.md)")


GENERATORS: dict[str, Callable] = {"tasks": _tasks_generate, "recorded": _recorded_only}
"""name -> generator(task_name, num_episodes, out_dir, seed, **task_overrides) (tfn.train.ensure_dataset);
"recorded": real demonstrations only (tfn.real), never generated."""
LEGACY_NAMES = {"tasks:make": "tasks", "tasks:generate_dataset": "tasks"}
"""The "module:function" defaults that older configs and checkpoints hold, read as "tasks"."""
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]*")


def check_registry_name(value, where: str) -> str:
    """A config value that names a registered factory -> the name (legacy defaults mapped); a value
    that is not a plain name (e.g. "os:system") is refused."""
    value = LEGACY_NAMES.get(value, value)
    if not isinstance(value, str) or not _NAME.fullmatch(value):
        raise ValueError(f"config key '{where}' must name a registered factory (e.g. 'tasks'), got {value!r}: "
                         "configs and checkpoints never name code; register your own with "
                         "tfn.rollout.register_env_factory / register_generator in your program")
    return value


def _register(table: dict, kind: str, name: str, fn: Callable) -> None:
    check_registry_name(name, kind)
    if not callable(fn):
        raise TypeError(f"{kind} {name!r} must be callable, got {type(fn).__name__}")
    table[name] = fn


def register_env_factory(name: str, factory: Callable) -> None:
    """Make `factory(task_name, **task_overrides) -> env` available as eval.env_factory = name."""
    _register(ENV_FACTORIES, "env factory", name, factory)


def register_generator(name: str, generator: Callable) -> None:
    """Make `generator(task, num_episodes, out_dir, seed, **overrides)` available as data.generator = name."""
    _register(GENERATORS, "generator", name, generator)


def _lookup(table: dict, kind: str, name: str) -> Callable:
    name = check_registry_name(name, kind)
    if name not in table:
        raise ValueError(f"unknown {kind} {name!r}; registered: {', '.join(sorted(table))} (register it in "
                         f"your program first)")
    return table[name]


def env_factory(name: str) -> Callable:
    return _lookup(ENV_FACTORIES, "env factory", name)


def generator(name: str) -> Callable:
    return _lookup(GENERATORS, "generator", name)


def spec_field(spec_info, key: str):
    """Read a field of env.unwrapped.spec_info whether it is a dict or an object."""
    if isinstance(spec_info, dict):
        return spec_info[key]
    return getattr(spec_info, key)


def make_env(factory: str, task: str, overrides: dict | None = None, **extra):
    """The env of `task` from the registered factory named `factory` (with ClassSegmentation
    where its observation has an object-id image)."""
    env = env_factory(factory)(task, **dict(overrides or {}), **extra)
    return ClassSegmentation.wrap_if_needed(env)


def run_env(task: str, cfg, task_overrides: dict | None = None, **extra):
    """The run's env for `task`: its `data.task_overrides` with `task_overrides` (nested task
    options) merged over them; `extra` goes to the env factory, e.g. render_mode. -> (env, the
    overrides it was made with)."""
    overrides = merge(expand_dotted(cfg.data.task_overrides or {}), task_overrides or {}, strict=False)
    return make_env(cfg.eval.env_factory, task, overrides, **extra), overrides


class ClassSegmentation:
    """Wraps an env whose observations hold `seg` (object ids per pixel) and whose observer maps
    classes to objects (`env.unwrapped.observer.spec.objects`): every observation also gets
    `seg_class` (H, W) int8, the class index per pixel, -1 for none of the classes
    (tasks.dataset.class_segmentation, as the dataset generator records it). Everything else is
    the wrapped env's."""

    def __init__(self, env, objects):
        from gymnasium import spaces

        self.env, self.objects = env, tuple(int(o) for o in objects)
        space = env.observation_space
        h, w = space["seg"].shape
        self.observation_space = spaces.Dict({**space.spaces, "seg_class": spaces.Box(
            -1, len(self.objects) - 1, (h, w), np.int8)})

    @classmethod
    def wrap_if_needed(cls, env):
        space = getattr(getattr(env, "observation_space", None), "spaces", None)
        observer = getattr(getattr(env, "unwrapped", env), "observer", None)
        objects = getattr(getattr(observer, "spec", None), "objects", None)
        if space is None or "seg" not in space or "seg_class" in space or objects is None:
            return env
        return cls(env, objects)

    def _observe(self, obs: dict) -> dict:
        from tasks.dataset import class_segmentation

        return {**obs, "seg_class": class_segmentation(obs["seg"], self.objects)}

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self._observe(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._observe(obs), reward, terminated, truncated, info

    def __getattr__(self, name):
        if name == "env":        # not yet set (unpickling): no recursion through __getattr__
            raise AttributeError(name)
        return getattr(self.env, name)


def run_episodes(env, act: Callable, seeds: Sequence[int], max_steps: int = 0,
                 on_frame: Callable | None = None, progress: bool = False) -> list[dict]:
    """Roll out `act(obs, info) -> action` from each seed; -> [{seed, success, steps, return}]."""
    results = []
    iterator = seeds
    if progress:
        from tqdm import tqdm
        iterator = tqdm(seeds, desc="eval", leave=False)
    for seed in iterator:
        obs, info = env.reset(seed=int(seed))
        total, steps, success = 0.0, 0, bool(info.get("success", False))
        if on_frame is not None:
            on_frame(env.render())
        while True:
            obs, reward, terminated, truncated, info = env.step(act(obs, info))
            total += float(reward)
            steps += 1
            success = bool(info.get("success", False))
            if on_frame is not None:
                on_frame(env.render())
            if terminated or truncated or (max_steps and steps >= max_steps):
                break
        results.append({"seed": int(seed), "success": success, "steps": steps, "return": total})
    return results


def success_rate(results: list[dict]) -> float:
    return float(np.mean([r["success"] for r in results])) if results else 0.0
