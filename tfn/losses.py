"""ToolFlowNet's losses, averaged over tool points only (paper Section 3.2).

All quantities are in scaled units: world metres times `scale` (250 in the paper, so per-step
flows are roughly in [-1, 1]). Points p (B, N, 3), predicted rigid motion (R_hat, t_hat) and the
demonstrator's (R*, t*) act as q = R p + t in metres; `tool` (B, N) bool marks the tool points
(padding and other classes are False). Each cloud's loss is its mean over its tool points and the
batch loss is the mean over clouds that have tool points.
"""
from __future__ import annotations

import torch


def _mean_over_tool(per_point: torch.Tensor, tool: torch.Tensor) -> torch.Tensor:
    w = tool.to(per_point.dtype)
    n = w.sum(1)
    per_cloud = (per_point * w).sum(1) / n.clamp_min(1)
    has = n > 0
    return (per_cloud * has).sum() / has.sum().clamp_min(1)


def point_matching_loss(points, rot_hat, t_hat, rot_gt, t_gt, tool, scale: float) -> torch.Tensor:
    """Eq. 3: mean_i || (R_hat p_i + t_hat) - (R* p_i + t*) ||_2, in scaled units."""
    pred = points @ rot_hat.transpose(1, 2) + t_hat[:, None]
    gt = points @ rot_gt.transpose(1, 2) + t_gt[:, None]
    return _mean_over_tool(((pred - gt) * scale).norm(dim=-1), tool)


def consistency_loss(points, rot_hat, t_hat, flow_scaled, tool, scale: float) -> torch.Tensor:
    """Eq. 4: mean_i || (R_hat p_i + t_hat - p_i) - f_i ||_2; f the predicted (scaled) flow."""
    induced = (points @ rot_hat.transpose(1, 2) + t_hat[:, None] - points) * scale
    return _mean_over_tool((induced - flow_scaled).norm(dim=-1), tool)


def flow_point_matching_loss(flow_scaled, flow_gt_scaled, tool) -> torch.Tensor:
    """Eq. 3 on the flows themselves, before the SVD (the "PM before SVD" ablation):
    mean_i || f_i - f*_i ||_2 over tool points, in scaled units; no gradient through the SVD."""
    return _mean_over_tool((flow_scaled - flow_gt_scaled).norm(dim=-1), tool)


def flow_mse_loss(flow_scaled, flow_gt_scaled, tool) -> torch.Tensor:
    """Per-point squared flow error (the public code's loss), over tool points only."""
    return _mean_over_tool(((flow_scaled - flow_gt_scaled) ** 2).sum(-1), tool)


def action_mse_loss(action_hat_scaled, action_gt_scaled) -> torch.Tensor:
    """MSE of 6-vector actions [t, rotvec] (both scaled), mean over the batch and components."""
    return ((action_hat_scaled - action_gt_scaled) ** 2).mean()
