"""A tiny fake task for testing tfn without the simulator (tests only, never imported by tfn).

"FakePlace-3D": an L-shaped tool cloud (class 0) must be moved in the x-y plane and turned about z
onto a goal pose marked by a small target cloud (class 1). Action dims [0, 1, 5] of the 6-vector
convention (docs/interfaces.md): the tool's pivot (the corner of the L) moves by t and the tool
turns by rz about the pivot, per step. A proportional demonstrator solves it; success when the
pivot is within 1.5 cm and the angle within 0.08 rad of the goal at the end of the episode.
"""
from __future__ import annotations

import numpy as np

from tasks.dataset import DatasetWriter

CLASS_NAMES = ["tool", "target"]
ACTION_DIMS = [0, 1, 5]
MAX_STEP_T, MAX_STEP_R = 0.01, 0.06     # per-step limits (m, rad)


def l_shape(n_per_arm: int = 20) -> np.ndarray:
    """Tool points in the tool frame (pivot at the origin), metres: two 8 cm arms, 1 cm thick."""
    s = np.linspace(0.0, 0.08, n_per_arm)
    arm_x = np.stack([s, np.zeros_like(s), np.zeros_like(s)], 1)
    arm_y = np.stack([np.zeros_like(s), s, np.zeros_like(s)], 1)
    thick = arm_x + [0, 0, 0.01]
    return np.concatenate([arm_x, arm_y[1:], thick]).astype(np.float64)


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


class FakePlaceEnv:
    """gymnasium-like: reset(seed) -> (obs, info); step(action (3,)) -> obs, r, term, trunc, info."""

    def __init__(self, horizon: int = 25, render_mode=None):
        self.horizon = horizon
        self.render_mode = render_mode
        self.local = l_shape()
        self.spec_info = {"task": "FakePlace-3D", "class_names": CLASS_NAMES, "action_dims": ACTION_DIMS,
                          "action_low": [-MAX_STEP_T, -MAX_STEP_T, -MAX_STEP_R],
                          "action_high": [MAX_STEP_T, MAX_STEP_T, MAX_STEP_R], "pivot": "corner of the L"}

    @property
    def unwrapped(self):
        return self

    def _obs(self):
        rot = rot_z(self.angle)
        tool = self.local @ rot.T + self.pivot
        target = self.goal + 0.01 * np.random.default_rng(0).standard_normal((12, 3))
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rot, self.pivot
        return {"points": np.concatenate([tool, target]).astype(np.float32),
                "classes": np.array([0] * len(tool) + [1] * len(target), np.int64),
                "tool_pose": pose.astype(np.float32), "pivot": self.pivot.astype(np.float32),
                "state": np.concatenate([self.pivot, [self.angle], self.goal, [self.goal_angle]]).astype(np.float32)}

    def _success(self) -> bool:
        return bool(np.linalg.norm(self.pivot - self.goal) < 0.015 and abs(self.angle - self.goal_angle) < 0.08)

    def reset(self, seed: int | None = None):
        rng = np.random.default_rng(seed)
        self.pivot = np.array([*rng.uniform(-0.1, 0.1, 2), 0.3])
        self.angle = float(rng.uniform(-0.5, 0.5))
        self.goal = np.array([*rng.uniform(-0.1, 0.1, 2), 0.3])
        self.goal_angle = float(rng.uniform(-0.5, 0.5))
        self.t = 0
        return self._obs(), {"success": self._success()}

    def step(self, action):
        a = np.asarray(action, np.float64).reshape(3)
        lim = np.array([MAX_STEP_T, MAX_STEP_T, MAX_STEP_R])
        clipped = np.clip(a, -lim, lim)
        self.pivot = self.pivot + [clipped[0], clipped[1], 0.0]
        self.angle += clipped[2]
        self.t += 1
        executed = np.array([clipped[0], clipped[1], 0, 0, 0, clipped[2]], np.float32)
        info = {"success": self._success(), "action_executed": executed,
                "action_clipped": bool(np.any(clipped != a))}
        return self._obs(), -float(np.linalg.norm(self.pivot - self.goal)), False, self.t >= self.horizon, info

    def render(self):
        return np.zeros((8, 8, 3), np.uint8)

    def close(self):
        pass

    def demonstrator(self):
        def act(obs, info):
            d = self.goal - self.pivot
            return np.array([0.5 * d[0], 0.5 * d[1], 0.5 * (self.goal_angle - self.angle)], np.float32)
        return act


def make(task: str, **overrides):
    assert task == "FakePlace-3D", task
    return FakePlaceEnv(**overrides)


def generate(task: str, num_episodes: int, out_dir: str, seed: int, **overrides) -> str:
    """The generator contract of tfn.train.ensure_dataset, for the fake task."""
    env = make(task, **overrides)
    writer = DatasetWriter(out_dir, task, CLASS_NAMES, ACTION_DIMS, {"horizon": env.horizon, **overrides})
    s = seed
    while writer.num_episodes < num_episodes:
        if s in writer.seeds_done:
            s += 1
            continue
        obs, info = env.reset(seed=s)
        demo, steps, done = env.demonstrator(), [], False
        while not done:
            a = demo(obs, info)
            nxt, r, term, trunc, info = env.step(a)
            steps.append({**obs, "action": info["action_executed"],
                          "action_commanded": np.array([a[0], a[1], 0, 0, 0, a[2]], np.float32), "reward": r})
            obs, done = nxt, term or trunc
        if info["success"]:
            writer.add_episode(s, steps)
        else:
            writer.add_failure(s)
        s += 1
    return out_dir


def untrained_checkpoint(path: str, eval_seed: int, method: str = "directvector") -> str:
    """A fake-task checkpoint of an untrained policy (torch seed 0), evaluated from `eval_seed` on
    the fake env factory; -> its path."""
    import torch
    from tfn import checkpoint
    from tfn.config import Config, config_to_dict
    from tfn.policies import PolicyConfig, TaskSpec, build_policy
    torch.manual_seed(0)
    cfg = Config(task="FakePlace-3D", protocol="test")
    cfg.policy = PolicyConfig(method=method, max_points=128, neighbors1=8, neighbors2=8)
    cfg.eval.env_factory, cfg.eval.seed_start = "fake", eval_seed
    policy = build_policy(cfg.policy, TaskSpec("FakePlace-3D", CLASS_NAMES, ACTION_DIMS))
    checkpoint.save(str(path), policy, config_to_dict(cfg))
    return str(path)


from tfn.rollout import register_env_factory, register_generator  # noqa: E402

register_env_factory("fake", make)      # eval.env_factory: fake
register_generator("fake", generate)    # data.generator: fake


def test_fake_demonstrator_succeeds():
    env = make("FakePlace-3D")
    ok = 0
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        demo, done = env.demonstrator(), False
        while not done:
            obs, _, term, trunc, info = env.step(demo(obs, info))
            done = term or trunc
        ok += info["success"]
    assert ok == 5
