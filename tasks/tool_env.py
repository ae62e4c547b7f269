"""`ToolEnv`: the framework every task is built on (PourWater, ScoopBall).

A task is a subclass that supplies a scene sampler (`build_scene`), a success rule and dense
reward (`measure`), a state vector (`state_vector`) and a scripted demonstrator
(`demonstrator`); the framework owns everything they share, composed from the task's YAML config:

- the action: per inner step, the controlled tool's SE(3) delta about its pivot, world frame,
  `[dx, dy, dz, rx, ry, rz]` (m, rad); a task uses the subset `action_dims`, in that order.
  Components beyond +-max_translation / +-max_rotation are clipped (`info["action_clipped"]`);
  a wrong shape, NaN or inf raises ValueError before anything changes.
- action repeat (`action_repeat` inner steps of the simulator per env step), horizon (truncation).
- the clipping rule, per inner step: the move is tried whole; if the tool would then intersect
  what `legal_pose` forbids, the largest legal fraction of it (bisection) is executed instead
  (`info["collision_clipped"]`, also set when the pivot was held inside `pivot_bounds`). With
  `collision: slide` the rest of the move is then tried one component at a time, each as far as
  it is legal, so that a tool pressed against an obstacle still moves along it; `whole` (the
  default) stops every component of a blocked move.
- `info["action_executed"]`: the executed mean per-inner-step delta over the env step (6,), the
  label learning uses; `info["action_commanded"]`: the 6-vector asked for.
- the observation (`tasks.observation.Observer`) and videos (`render`).

One `fluidsim.World` is made per env and reused across resets (`world.clear()`), so the Taichi
kernels compile once per process.
"""
from __future__ import annotations

import numpy as np
import gymnasium as gym
from gymnasium import spaces

from fluidsim import SimConfig, World
from fluidsim.transforms import apply_delta, delta_between

from .observation import Observer

BISECTION_STEPS = 10   # fraction resolution 2^-10 of one inner step's move
COLLISION_RULES = ("whole", "slide")


class ToolEnv(gym.Env):
    """Gymnasium env of one controlled tool in a fluidsim world. See the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 12.5}
    class_names: tuple[str, ...] = ()
    state_size: int = 0

    def __init__(self, config: dict, render_mode: str | None = None):
        super().__init__()
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.task_name = config["task"]
        self.action_dims = [int(d) for d in config["action_dims"]]
        if not self.action_dims or sorted(set(self.action_dims)) != sorted(self.action_dims) \
                or not all(0 <= d < 6 for d in self.action_dims):
            raise ValueError(f"action_dims must be distinct indices in 0..5, got {self.action_dims}")
        self.action_repeat = int(config["action_repeat"])
        self.horizon = int(config["horizon"])
        bound6 = np.array([config["max_translation"]] * 3 + [config["max_rotation"]] * 3, np.float64)
        self.bound6 = bound6
        high = bound6[self.action_dims].astype(np.float32)
        self.action_space = spaces.Box(-high, high, dtype=np.float32)
        self.pivot_lo = np.asarray(config["pivot_bounds"]["lo"], float)
        self.pivot_hi = np.asarray(config["pivot_bounds"]["hi"], float)
        self.collision = config.get("collision", "whole")
        if self.collision not in COLLISION_RULES:
            raise ValueError(f"{self.task_name}: collision must be one of {list(COLLISION_RULES)}, "
                             f"got {self.collision!r}")
        self.world = World(SimConfig.from_dict(dict(config["sim"]), where=f"{config['task']}.sim."))
        # the config as run: the simulator's every physical setting, defaults included (datasets
        # record it, so that data made under other physics is refused by name)
        self.config = {**config, "sim": self.world.cfg.physics_dict()}
        self.tool = 0                 # world index of the controlled tool; the task sets it
        self.steps = 0
        self._last_info: dict = {}
        objects, water = self.observed_objects()
        self.observer = Observer(self.world, dict(config["observation"]), objects, water, self.state_size)
        self.observation_space = self.observer.space

    # --- to be supplied by a task ---------------------------------------------------------------
    def build_scene(self, rng: np.random.Generator) -> None:
        """Clear and rebuild the world for a new episode (settled), set `self.tool`."""
        raise NotImplementedError

    def observed_objects(self) -> tuple[tuple[int, ...], int | None]:
        """(object id per class, fluid object id or None) for the cloud; fixed per task."""
        raise NotImplementedError

    def measure(self) -> dict:
        """Task quantities after a step: at least `success` (bool) and `reward` (float)."""
        raise NotImplementedError

    def state_vector(self) -> np.ndarray:
        raise NotImplementedError

    def demonstrator(self):
        """A scripted expert: callable(obs, info) -> action in `action_space`."""
        raise NotImplementedError

    def legal_pose(self, pose: np.ndarray) -> bool:
        """May the controlled tool be at `pose`? Default: clear of every other tool and the floor
        (`World.pose_is_valid`: exact for boxes)."""
        return self.world.pose_is_valid(self.tool, pose)

    # --- spec ----------------------------------------------------------------------------------
    @property
    def pivot_local(self) -> np.ndarray:
        return np.asarray(self.world.tools[self.tool].pivot_local, float)

    @property
    def spec_info(self) -> dict:
        return {"task": self.task_name, "class_names": list(self.class_names),
                "action_dims": list(self.action_dims),
                "action_low": (-self.bound6[self.action_dims]).tolist(),
                "action_high": self.bound6[self.action_dims].tolist(),
                "action_repeat": self.action_repeat, "horizon": self.horizon,
                "pivot": self.pivot_definition, "units": "m and rad per inner step, world frame"}

    pivot_definition = "the controlled tool's pivot"
    # what `python -m tasks.<task> --demo` prints per episode: (info key, label) pairs of floats,
    # and the info key whose mean over the episodes its summary reports (mean_<key>), if any
    episode_report: tuple[tuple[str, str], ...] = ()
    summary_mean: str | None = None

    def tool_pose(self) -> np.ndarray:
        return self.world.tool_pose(self.tool)

    def pivot_world(self, pose: np.ndarray | None = None) -> np.ndarray:
        pose = self.tool_pose() if pose is None else pose
        return pose[:3, :3] @ self.pivot_local + pose[:3, 3]

    # --- gymnasium -----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.build_scene(self.np_random)
        self.steps = 0
        zero = np.zeros(6, np.float32)
        info = {**self.measure(), "action_executed": zero, "action_commanded": zero.copy(),
                "action_clipped": False, "collision_clipped": False}
        obs, info["tool_visible"] = self._observe()
        self._last_info = info
        return obs, info

    def step(self, action):
        commanded, clipped = self._command(action)
        start = self.tool_pose()
        blocked = False
        for _ in range(self.action_repeat):
            pose, was_blocked = self._legal_move(self.tool_pose(), commanded)
            blocked |= was_blocked
            self.world.set_tool_pose(self.tool, pose)
            self.world.step()
        self.steps += 1
        executed = delta_between(start, self.tool_pose(), self.pivot_local) / self.action_repeat
        info = {**self.measure(), "action_executed": executed.astype(np.float32),
                "action_commanded": commanded.astype(np.float32), "action_clipped": clipped,
                "collision_clipped": blocked}
        obs, info["tool_visible"] = self._observe()
        self._last_info = info
        return obs, float(info["reward"]), False, self.steps >= self.horizon, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.observer.video_frame()

    def frame(self) -> np.ndarray:
        """RGB video frame whatever the render mode (for the demo CLI)."""
        return self.observer.video_frame()

    # --- internals -----------------------------------------------------------------------------
    def _command(self, action) -> tuple[np.ndarray, bool]:
        """Validate and clip an action; -> (6-vector delta per inner step, whether clipped)."""
        raw = np.asarray(action)
        if raw.dtype.kind not in "iuf":   # bools, complex numbers, strings, objects: not an action
            raise TypeError(f"{self.task_name}: action must be real numbers (an int or float array), got "
                            f"dtype {raw.dtype} ({action!r:.80})")
        a = raw.astype(np.float64)
        if a.shape != (len(self.action_dims),):
            raise ValueError(f"{self.task_name}: action must have shape ({len(self.action_dims)},) "
                             f"(components {self.action_dims} of [dx, dy, dz, rx, ry, rz]), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{self.task_name}: action has NaN or infinite values: {a.tolist()}")
        bound = self.bound6[self.action_dims]
        c = np.clip(a, -bound, bound)
        delta = np.zeros(6)
        delta[self.action_dims] = c
        return delta, bool(np.any(c != a))

    def _legal_move(self, pose: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, bool]:
        """The pose after the largest legal fraction of `delta` from `pose`; (pose, was_clipped)."""
        pivot = self.pivot_world(pose)
        wanted = pivot + delta[:3]
        held = np.clip(wanted, self.pivot_lo, self.pivot_hi)
        out_of_bounds = bool(np.any(held != wanted))
        d = delta.copy()
        if out_of_bounds:
            d[:3] = held - pivot
        moved, fraction = self._largest_legal_move(pose, d)
        if fraction == 1.0:
            return moved, out_of_bounds
        if self.collision == "slide":
            rest = (1.0 - fraction) * d
            for k in np.flatnonzero(rest):
                part = np.zeros(6)
                part[k] = rest[k]
                moved, _ = self._largest_legal_move(moved, part)
        return moved, True

    def _largest_legal_move(self, pose: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, float]:
        """From the legal `pose`, the pose after the largest fraction in [0, 1] of `delta` that
        `legal_pose` allows, and that fraction (bisection to 2^-BISECTION_STEPS; 0: not even the
        smallest step is legal, and the pose is kept)."""
        full = apply_delta(pose, self.pivot_local, delta)
        if self.legal_pose(full):
            return full, 1.0
        lo, hi = 0.0, 1.0      # lo is legal (the current pose), hi is not
        for _ in range(BISECTION_STEPS):
            mid = 0.5 * (lo + hi)
            if self.legal_pose(apply_delta(pose, self.pivot_local, mid * delta)):
                lo = mid
            else:
                hi = mid
        return (apply_delta(pose, self.pivot_local, lo * delta) if lo > 0 else pose.copy()), lo

    def _observe(self) -> tuple[dict, bool]:
        pose = self.tool_pose()
        return self.observer.observe(self.np_random, pose, self.pivot_world(pose), self.state_vector())
