"""PCL Dense Transformation baseline (paper Section 5): a segmentation PointNet++ predicts a
6-vector [t, rotvec] (metres / radians * target_scale, about the pivot) on every point.

A synthetic tool point is inserted at the pivot (from the env's ground truth, so it exists even
when the pivot is occluded or out of view), and the network's output on that point is the
action; the other points' outputs are not supervised. It isolates what the segmentation
PointNet++ brings over the classification one of PCL Direct Vector, with the same losses ("mse"
on the 6-vector or "pm" point matching on the tool points) and the same action convention.
"""
from __future__ import annotations

import torch

from ..data import TOOL_CLASS
from ..networks import PointNet2Segmentation
from .base import register_method
from .direct_vector import DirectVectorPolicy


@register_method("densetransformation")
class DenseTransformationPolicy(DirectVectorPolicy):
    segmentation = True
    uses_cached_plan = False     # the pivot point changes every cloud: plans are built per batch

    def build_net(self, cfg):
        return PointNet2Segmentation(self.num_classes, 6, cfg.hierarchy, cfg.skip_connections, cfg.dropout)

    def run_net(self, batch: dict) -> torch.Tensor:
        """(B, 6): the network's output on the pivot point, prepended to each cloud as a tool point."""
        pos, x, pivot = batch["pos"], batch["x"], batch["pivot"]
        marker = torch.zeros_like(x[:, :1])
        marker[..., TOOL_CLASS] = 1
        out = self.net(torch.cat([pivot[:, None].to(pos.dtype), pos], 1), torch.cat([marker, x], 1),
                       batch["counts"] + 1)
        return out[:, 0].float()
