"""ToolFlowNet (paper Section 3): segmentation PointNet++ -> per-point flow -> SVD -> action.

The network predicts the flow of every point in metres * target_scale; only tool points enter the
weighted Procrustes layer, which gives (R, t0) with q -> R q + t0 about the world origin (the
centroid-based fit of the paper, written in the world frame). The action is that motion
re-expressed about the task's pivot, unscaled, with the components outside action_dims zeroed.
Loss (`loss`): "pm", point matching after the SVD (Eq. 3); "mse", MSE of the SVD's action; or
"pm_before_svd", point matching of the predicted flow against the label flow, which never
back-propagates through the SVD (the paper's "PM before SVD" ablation); plus lambda *
consistency (Eq. 4). The paper's ablations are configs of this method: No Skip Conn.
(`skip_connections: false`), MSE after SVD (`loss: mse`), PM before SVD (`loss: pm_before_svd`,
`consistency_weight: 0`), No Consistency (`consistency_weight: 0`).
"""
from __future__ import annotations

import torch

from ..geometry import motion_to_action
from ..losses import action_mse_loss, consistency_loss, flow_point_matching_loss, point_matching_loss
from ..networks import PointNet2Segmentation
from ..svd import weighted_procrustes
from .base import Policy, register_method


@register_method("toolflownet")
class ToolFlowNetPolicy(Policy):
    segmentation = True
    losses = ("pm", "mse", "pm_before_svd")

    def __init__(self, cfg, spec):
        super().__init__(cfg, spec)
        self.net = PointNet2Segmentation(self.num_classes, 3, cfg.hierarchy, cfg.skip_connections, cfg.dropout)
        self.set_compute_dtype()

    def flow_and_motion(self, batch):
        """-> flow (B, N, 3) scaled, R (B, 3, 3), t0 (B, 3) metres, degenerate (B,)."""
        flow = self.run_net(batch)
        pos, tool = batch["pos"], batch["tool"]
        rot, t0, degenerate = weighted_procrustes(pos, pos + flow / self.cfg.target_scale, tool.float(),
                                                  min_points=self.cfg.min_tool_points)
        return flow, rot, t0, degenerate

    def compute_loss(self, batch):
        flow, rot, t0, degenerate = self.flow_and_motion(batch)
        pos, tool, s = batch["pos"], batch["tool"], self.cfg.target_scale
        if self.cfg.loss == "pm":
            main = point_matching_loss(pos, rot, t0, batch["rot_gt"], batch["t_gt"], tool, s)
        elif self.cfg.loss == "pm_before_svd":
            main = flow_point_matching_loss(flow, batch["flow"], tool)
        else:
            pred = motion_to_action(rot, t0, batch["pivot"]) * self.action_mask
            main = action_mse_loss(pred * s, batch["action"] * self.action_mask * s)
        cons = consistency_loss(pos, rot, t0, flow, tool, s)
        loss = main + self.cfg.consistency_weight * cons
        return loss, {"loss": loss.detach(), "main": main.detach(), "consistency": cons.detach(),
                      "degenerate": degenerate.float().mean()}

    def predicted_motion(self, batch):
        flow, rot, t0, _ = self.flow_and_motion(batch)
        return flow / self.cfg.target_scale, rot, t0

    def predict_action(self, batch):
        _, rot, t0, _ = self.flow_and_motion(batch)
        return motion_to_action(rot, t0, batch["pivot"]) * self.action_mask
