"""Where the flow visualizer's scenes come from: a dataset step, a policy on it, or a live rollout.

Dataset mode gives the ground-truth flow of the tool points (class 0) under the step's executed
action about its pivot (`fluidsim.pointcloud.tool_flow`; docs/interfaces.md). A tfn checkpoint adds
the flow its network predicts before the SVD and the flow the SVD's rigid transform induces on the
same points. Every failure a user can cause is a FlowvizError saying what to pass instead.
"""
from __future__ import annotations

import numpy as np

from fluidsim.pointcloud import tool_flow

from .scene import TOOL_CLASS, FlowLayer, FlowScene, FlowvizError


# --- datasets ------------------------------------------------------------------------------------
def open_dataset(path: str):
    """The tasks.dataset.DemoDataset at `path`."""
    from tasks.dataset import DemoDataset
    try:
        return DemoDataset(path)
    except FileNotFoundError as e:
        raise FlowvizError(f"{e}; pass --data a dataset folder (e.g. one written by "
                           "`python -m tasks.pour --generate N --out DIR`)") from None
    except ValueError as e:
        raise FlowvizError(str(e)) from None


def dataset_step(data, episode: int, step: int) -> dict:
    """The step dict of `data` (a DemoDataset), or FlowvizError naming the valid ranges."""
    n = data.num_episodes
    if n == 0:
        raise FlowvizError(f"{data.path}: the dataset has no episodes yet; generate some first")
    if not 0 <= episode < n:
        raise FlowvizError(f"{data.path}: no episode {episode}; the dataset has {n} episode(s): pass "
                           f"--episode 0..{n - 1}")
    length = data.episode_length(episode)
    if not 0 <= step < length:
        raise FlowvizError(f"{data.path}: episode {episode} has {length} step(s), no step {step}: pass "
                           f"--step 0..{length - 1}")
    try:
        return data.step(episode, step)
    except ValueError as e:
        raise FlowvizError(str(e)) from None


def ground_truth_layer(step: dict) -> FlowLayer:
    """The flow of the step's executed action (6-vector about its pivot) on its tool points."""
    points = np.asarray(step["points"], np.float64)
    tool = points[np.asarray(step["classes"]) == TOOL_CLASS]
    return FlowLayer("ground_truth", tool, tool_flow(tool, step["action"], step["pivot"]))


# --- policies ------------------------------------------------------------------------------------
def _svd_layer(name: str, tool: np.ndarray, rotation, translation) -> FlowLayer:
    """The flow R q + t - q of the rigid transform q -> R q + t (world) on the tool points q."""
    rot, t0 = np.asarray(rotation, np.float64), np.asarray(translation, np.float64)
    return FlowLayer(name, tool, tool @ rot.T + t0 - tool)


def policy_layers(policy, obs: dict) -> tuple[np.ndarray, np.ndarray, list]:
    """The policy's view of `obs`: (points (M, 3), classes (M,), layers) with the per-point flow it
    predicts before the SVD ("predicted") and the flow of the SVD's transform ("svd") on its tool
    points. Uses `policy.predict_flow(obs)` when the policy has it (the hook asked of tfn: a dict
    with "points", "classes", "flow" (M, 3) or None, "rotation" (3, 3), "translation" (3,)), else
    ToolFlowNet's `flow_and_motion`; a policy with neither (a direct-vector baseline) gets one
    layer, the flow of its predicted action ("action")."""
    import torch

    if hasattr(policy, "predict_flow"):
        out = policy.predict_flow(obs)
        pts = np.asarray(out["points"], np.float64)
        cls = np.asarray(out["classes"]).reshape(-1)
        tool = cls == TOOL_CLASS
        layers = [] if out.get("flow") is None else [
            FlowLayer("predicted", pts[tool], np.asarray(out["flow"], np.float64)[tool])]
        return pts, cls, layers + [_svd_layer("svd" if layers else "action", pts[tool], out["rotation"],
                                              out["translation"])]
    try:
        from tfn.data import obs_to_batch
    except ImportError as e:
        raise FlowvizError(f"the tfn package is needed for --checkpoint ({e})") from None
    batch = obs_to_batch(obs, policy.num_classes, policy.cfg.max_points)
    pts = batch["pos"][0].double().numpy()
    cls = batch["x"][0].argmax(-1).numpy()
    q = pts[cls == TOOL_CLASS]
    was_training = policy.training
    policy.eval()
    try:
        with torch.no_grad():
            if hasattr(policy, "flow_and_motion"):
                flow, rot, t0, _ = policy.flow_and_motion(batch)
                pred = flow[0].double().numpy() / float(policy.cfg.target_scale)   # back to metres
                return pts, cls, [FlowLayer("predicted", q, pred[cls == TOOL_CLASS]),
                                  _svd_layer("svd", q, rot[0].double().numpy(), t0[0].double().numpy())]
            action6 = policy.predict_action(batch)[0].double().numpy()
    finally:
        policy.train(was_training)
    return pts, cls, [FlowLayer("action", q, tool_flow(q, action6, np.asarray(obs["pivot"], np.float64)))]


def load_payload(path: str) -> dict:
    """The raw tfn checkpoint dict (FlowvizError saying what to pass if it cannot be read)."""
    try:
        from tfn import checkpoint
    except ImportError as e:
        raise FlowvizError(f"the tfn package is needed for --checkpoint ({e})") from None
    try:
        return checkpoint.load_raw(path)
    except (FileNotFoundError, ValueError) as e:
        raise FlowvizError(f"{e}; pass --checkpoint a tfn.train run directory or its best.pt / latest.pt") from None


def load_checkpoint(path: str, task: str, class_names, action_dims):
    """The policy of a tfn checkpoint, refused (FlowvizError) if it was trained for another task
    than `task` with its classes and action dims."""
    from tfn import checkpoint
    from tfn.policies import TaskSpec
    payload = load_payload(path)
    if payload["task"] != task:
        raise FlowvizError(f"{payload['path']}: checkpoint of task {payload['task']!r}, but the data is "
                           f"{task!r}; pass a {payload['task']} dataset or a checkpoint trained on {task}")
    try:
        policy, _ = checkpoint.load_policy(payload["path"], TaskSpec(task, list(class_names),
                                                                     [int(d) for d in action_dims]))
    except ValueError as e:
        raise FlowvizError(f"{e}; use a checkpoint trained on this task") from None
    return policy


# --- scenes --------------------------------------------------------------------------------------
def data_scene(data, episode: int, step: int, policy=None) -> FlowScene:
    """Step `step` of episode `episode` of a dataset: its ground truth and, given a policy, the
    policy's layers on the same observation."""
    s = dataset_step(data, episode, step)
    title = f"{data.task}  episode {episode}  step {step}"
    if policy is None:
        return FlowScene(np.asarray(s["points"], np.float64), s["classes"], data.class_names,
                         [ground_truth_layer(s)], title, step=step)
    obs = {"points": s["points"], "classes": s["classes"], "pivot": s["pivot"], "tool_pose": s["tool_pose"],
           "state": s["state"]}
    pts, cls, layers = policy_layers(policy, obs)
    return FlowScene(pts, cls, data.class_names, [ground_truth_layer(s)] + layers,
                     title + f"  ({policy.method_name})", step=step)


class PolicyRollout:
    """A live rollout of a checkpoint's policy from `seed`, through the task API; steps on demand."""

    def __init__(self, path: str, seed: int | None):
        payload = load_payload(path)
        from tfn.config import config_from_dict
        from tfn.rollout import run_env, spec_field
        cfg = config_from_dict(payload["config"])
        try:
            self.env, _ = run_env(payload["task"], cfg)
        except (KeyError, ImportError, ValueError) as e:
            raise FlowvizError(f"{payload['path']}: cannot make the env of task {payload['task']!r} with "
                               f"{cfg.eval.env_factory!r} ({e.args[0] if e.args else e}); pass a checkpoint "
                               "trained on one of those tasks, or --data DIR of this task's demonstrations") from None
        info = self.env.unwrapped.spec_info
        self.class_names = list(spec_field(info, "class_names"))
        self.policy = load_checkpoint(payload["path"], payload["task"], self.class_names,
                                      [int(d) for d in spec_field(info, "action_dims")])
        self.task = payload["task"]
        self.seed = cfg.eval.seed_start if seed is None else int(seed)
        obs, info = self.env.reset(seed=self.seed)
        self.observations, self.successes, self.done = [obs], [bool(info.get("success", False))], False

    def scene(self, t: int) -> FlowScene:
        """The scene at step min(t, last step of the episode), stepping the env as needed."""
        while len(self.observations) <= t and not self.done:
            obs, _, terminated, truncated, info = self.env.step(self.policy.act(self.observations[-1]))
            self.observations.append(obs)
            self.successes.append(bool(info.get("success", False)))
            self.done = bool(terminated or truncated)
        t = min(t, len(self.observations) - 1)
        pts, cls, layers = policy_layers(self.policy, self.observations[t])
        return FlowScene(pts, cls, self.class_names, layers, f"{self.task}  seed {self.seed}  step {t}  "
                         f"({self.policy.method_name}, success so far: {self.successes[t]})", step=t)

    def close(self) -> None:
        self.env.close()
