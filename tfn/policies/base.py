"""Policy base class and the method registry.

A method is a `Policy` subclass registered under a name (`@register_method("toolflownet")`): it
builds its network from a `PolicyConfig` and a `TaskSpec`, computes its training loss on a collated
batch (tfn.data.collate) and predicts 6-vector actions. The trainer only uses this interface, so a
new baseline is one small file in tfn/policies/ plus an import in tfn/policies/__init__.py.

Actions are in the env's convention (docs/interfaces.md): per-inner-step SE(3) delta about the tool
pivot, world frame, [dx, dy, dz, rx, ry, rz] (metres, radians); `act` returns the task's subset
`action_dims`, in that order, as float32 numpy.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..data import obs_to_batch, to_device
from ..hardware import resolve_precision
from ..networks import Hierarchy

METHODS: dict[str, type["Policy"]] = {}


def register_method(name: str):
    def deco(cls):
        if name in METHODS:
            raise ValueError(f"method {name!r} registered twice")
        cls.method_name = name
        METHODS[name] = cls
        return cls
    return deco


@dataclass
class TaskSpec:
    """What a policy needs to know about its task (from env.unwrapped.spec_info or a dataset)."""
    task: str
    class_names: list
    action_dims: list


@dataclass
class PolicyConfig:
    """Method and network settings (the `policy:` section of a config)."""
    method: str = "toolflownet"
    max_points: int = 2000           # clouds with more points are subsampled to this many
    neighbors1: int = 64             # ball query neighbours, SA1 (paper/PyG: 64)
    neighbors2: int = 64             # ball query neighbours, SA2
    radius1: float = 0.2             # metres
    radius2: float = 0.4             # metres
    ratio1: float = 0.5
    ratio2: float = 0.25
    neighbor_selection: str = "nearest"   # ball query: the k "nearest" in the ball, or the "first" k by index
    skip_connections: bool = True    # False: the "No Skip Conn." ablation
    dropout: float = 0.5
    target_scale: float = 250.0      # flows/actions are learnt in metres * target_scale
    loss: str = "pm"                 # toolflownet: "pm" (Eq. 3), "mse" (after SVD), "pm_before_svd"; directvector: "mse" or "pm"
    consistency_weight: float = 0.1  # lambda of Eq. 4 (paper: 0.1; 0.5 best for PourWater-3D)
    min_tool_points: int = 3         # fewer tool points: the SVD reports a degenerate cloud
    precision: str = "auto"          # MLP arithmetic: "auto" (bf16 where native, else fp32), "fp32", "bf16"
    input: str = "cloud"             # "cloud"; directvector also "depth", "rgb", "rgbd": a CNN on camera images
    image_masks: bool = False        # image inputs: add one binary segmentation mask per class (the "+S" rows)
    image_size: int = 128            # image inputs: the CNN's square input in pixels (images are resized to it)

    @property
    def hierarchy(self) -> Hierarchy:
        return Hierarchy(self.ratio1, self.radius1, self.neighbors1, self.ratio2, self.radius2, self.neighbors2,
                         neighbor_selection=self.neighbor_selection)


class Policy(nn.Module):
    """Base: subclasses set `self.net` and implement `compute_loss` and `predict_action`."""

    method_name = "?"
    segmentation = True   # whether the network needs the feature propagation part of the plan
    uses_cached_plan = True   # False: run_net changes the cloud, so a dataset's cached plan would not fit
    losses: tuple = ()    # the values cfg.loss may take for this method

    def __init__(self, cfg: PolicyConfig, spec: TaskSpec):
        super().__init__()
        if cfg.loss not in self.losses:
            raise ValueError(f"{self.method_name} loss must be one of {list(self.losses)}, got {cfg.loss!r}")
        self.cfg, self.spec = cfg, spec
        self.num_classes = len(spec.class_names)
        dims = list(spec.action_dims)
        if not dims or any(d not in range(6) for d in dims) or len(set(dims)) != len(dims):
            raise ValueError(f"action_dims must be distinct indices in 0..5, got {dims}")
        mask = torch.zeros(6)
        mask[dims] = 1
        self.register_buffer("action_mask", mask, persistent=False)

    def set_compute_dtype(self, device="cpu") -> None:
        """The MLPs' arithmetic for cfg.precision on `device` (tfn.hardware.resolve_precision; call
        again after moving the policy to another device): bf16 or float32 activations, parameters,
        SVD and distances float32 either way. The choice and its reason are in `self.precision`."""
        self.precision = resolve_precision(self.cfg.precision, str(torch.device(device).type))
        for module in self.net.modules():
            if hasattr(module, "compute_dtype"):
                module.compute_dtype = self.precision.dtype

    def run_net(self, batch: dict) -> torch.Tensor:
        plan = batch.get("plan")
        if plan is None:
            plan = self.net.plan(batch["pos"], batch["counts"])
        return self.net(batch["pos"], batch["x"], batch["counts"], plan)

    def compute_loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        raise NotImplementedError

    def predict_action(self, batch: dict) -> torch.Tensor:
        """(B, 6) float32 actions about each cloud's pivot, unscaled, unused dims zeroed."""
        raise NotImplementedError

    def predicted_motion(self, batch: dict):
        """-> (flow (B, N, 3) in metres per inner step or None, R (B, 3, 3), t0 (B, 3)) with
        q -> R q + t0 in the world frame. Default: the motion of the predicted action."""
        from ..geometry import action_to_motion

        rot, t0 = action_to_motion(self.predict_action(batch), batch["pivot"])
        return None, rot, t0

    @contextmanager
    def _evaluating(self):
        """Eval mode (dropout off, BatchNorm running stats) for the block, then the mode it had."""
        was_training = self.training
        if not was_training:   # already evaluating: spare act() two walks of the module tree
            yield
            return
        self.eval()
        try:
            yield
        finally:
            self.train(was_training)

    def _single_batch(self, obs: dict) -> dict:
        """One observation dict -> a batch of one cloud on the policy's device."""
        batch = obs_to_batch(obs, self.num_classes, self.cfg.max_points)
        device = self.action_mask.device
        return to_device(batch, device) if device.type != "cpu" else batch

    @torch.no_grad()
    def predict_flow(self, obs: dict) -> dict:
        """What the policy sees and predicts for one observation (for videos and the visualizer):
        {"points" (M, 3) float32: the subsampled cloud the network saw, "classes" (M,) int64,
        "flow" (M, 3) float32 metres per inner step before the SVD (None when the method predicts
        no flow), "rotation" (3, 3) and "translation" (3,): q -> R q + t in the world frame,
        "action" (len(action_dims),) float32: equal to act(obs)}."""
        with self._evaluating():
            batch = self._single_batch(obs)
            flow, rot, t0 = self.predicted_motion(batch)
            action6 = self.predict_action(batch)[0].float().cpu()
        return {"points": batch["pos"][0].cpu().numpy().astype(np.float32),
                "classes": batch["x"][0].argmax(-1).cpu().numpy().astype(np.int64),
                "flow": None if flow is None else flow[0].float().cpu().numpy().astype(np.float32),
                "rotation": rot[0].double().cpu().numpy(), "translation": t0[0].double().cpu().numpy(),
                "action": action6[self.spec.action_dims].numpy().astype(np.float32)}

    @torch.no_grad()
    def act(self, obs: dict) -> np.ndarray:
        """One observation dict -> the action (len(action_dims),) float32 in the env's convention."""
        with self._evaluating():
            action6 = self.predict_action(self._single_batch(obs))[0].float().cpu()
        return action6[self.spec.action_dims].numpy().astype(np.float32)
