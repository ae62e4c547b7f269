"""PCL Direct Vector baseline: classification PointNet++ -> the 6-vector action (scaled).

The network regresses [t, rotvec] about the pivot in metres/radians * target_scale; the loss is
MSE on the 6-vector ("mse") or point matching on the tool points ("pm"). Unused dims are zeroed.
"""
from __future__ import annotations

from ..geometry import action_to_motion
from ..losses import action_mse_loss, point_matching_loss
from ..networks import PointNet2Classification
from .base import Policy, register_method


@register_method("directvector")
class DirectVectorPolicy(Policy):
    segmentation = False
    losses = ("mse", "pm")

    def __init__(self, cfg, spec):
        super().__init__(cfg, spec)
        self.net = self.build_net(cfg)
        self.set_compute_dtype()

    def build_net(self, cfg):
        """The network whose run_net output (B, 6) is the scaled action."""
        return PointNet2Classification(self.num_classes, 6, cfg.hierarchy, cfg.dropout)

    def compute_loss(self, batch):
        s = self.cfg.target_scale
        pred_scaled = self.run_net(batch) * self.action_mask
        if self.cfg.loss == "mse":
            loss = action_mse_loss(pred_scaled, batch["action"] * self.action_mask * s)
        else:
            rot, t0 = action_to_motion(pred_scaled / s, batch["pivot"])
            loss = point_matching_loss(batch["pos"], rot, t0, batch["rot_gt"], batch["t_gt"], batch["tool"], s)
        return loss, {"loss": loss.detach()}

    def predict_action(self, batch):
        return self.run_net(batch) * self.action_mask / self.cfg.target_scale
