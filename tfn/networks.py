"""The segmentation and classification PointNet++ of ToolFlowNet (paper appendix, PyG's examples).

Input: a padded batch of segmented clouds, positions `pos` (B, N, 3) in metres (world frame) and
per-point features `x` (B, N, C) (one-hot class), with `counts` (B,). The geometry of the
hierarchy (which points are sampled, who neighbours whom, interpolation weights) depends only on
the positions; it is a `plan` (dict of index tensors, see `build_plan`) that can be computed once
per cloud and cached: the network computes the same function with or without a cached plan.

- `PointNet2Segmentation`: per-point outputs (B, N, out) (ToolFlowNet: the scaled 3D flow).
- `PointNet2Classification`: one vector per cloud (B, out) (PCL Direct Vector: the 6D action).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .modules import MLP, FPModule, GlobalSAModule, SAModule
from .pointops import (ball_query, batched_gather, farthest_point_sample, knn_weights, valid_mask)


@dataclass(frozen=True)
class Hierarchy:
    """Sampling and grouping of the two set abstraction levels (PyG/paper: 0.5/0.2 m, 0.25/0.4 m)."""
    ratio1: float = 0.5
    radius1: float = 0.2     # metres
    neighbors1: int = 64
    ratio2: float = 0.25
    radius2: float = 0.4     # metres
    neighbors2: int = 64
    knn: int = 3             # feature propagation neighbours (FP2, FP1)
    neighbor_selection: str = "nearest"   # ball query: the k "nearest" or the "first" k by index (pointops)


PLAN_LEVEL = {  # which level indexes dim 1 of each plan tensor (for padding when collating)
    "idx1": 1, "nbr1": 1, "idx2": 2, "nbr2": 2, "fp2_idx": 1, "fp2_w": 1, "fp1_idx": 0, "fp1_w": 0}


@torch.no_grad()
def build_plan(pos: torch.Tensor, counts: torch.Tensor, h: Hierarchy, segmentation: bool = True) -> dict:
    """Sampling/neighbour indices of the hierarchy for a padded batch.

    Returns a dict: counts0/1/2 (B,); idx1 (B, S1) into level 0; nbr1 (B, S1, K1) into level 0;
    idx2 (B, S2) and nbr2 (B, S2, K2) into level 1; with `segmentation` also fp2_idx/fp2_w
    (B, S1, knn) into level 2 and fp1_idx/fp1_w (B, N, knn) into level 1.
    """
    pos = pos.float()
    idx1, c1 = farthest_point_sample(pos, counts, h.ratio1)
    pos1 = batched_gather(pos, idx1)
    nbr1 = ball_query(pos, counts, pos1, c1, h.radius1, h.neighbors1, h.neighbor_selection)
    idx2, c2 = farthest_point_sample(pos1, c1, h.ratio2)
    pos2 = batched_gather(pos1, idx2)
    nbr2 = ball_query(pos1, c1, pos2, c2, h.radius2, h.neighbors2, h.neighbor_selection)
    plan = {"counts0": counts.long(), "counts1": c1, "counts2": c2,
            "idx1": idx1, "nbr1": nbr1, "idx2": idx2, "nbr2": nbr2}
    if segmentation:
        plan["fp2_idx"], plan["fp2_w"] = knn_weights(pos2, c2, pos1, c1, h.knn)
        plan["fp1_idx"], plan["fp1_w"] = knn_weights(pos1, c1, pos, counts, h.knn)
    return plan


def collate_plans(plans: list[dict]) -> dict:
    """Concatenate single-cloud or batched plans along the batch, padding each level."""
    out = {}
    lengths = {lvl: max(int(p[f"counts{lvl}"].max()) for p in plans) for lvl in (0, 1, 2)}
    for key in plans[0]:
        if key.startswith("counts"):
            out[key] = torch.cat([p[key] for p in plans])
            continue
        length = lengths[PLAN_LEVEL[key]]
        parts = []
        for p in plans:
            t = p[key][:, :length]
            if t.shape[1] < length:
                pad = t.new_zeros((t.shape[0], length - t.shape[1]) + t.shape[2:])
                t = torch.cat([t, pad], 1)
            parts.append(t.long() if not t.is_floating_point() else t)
        out[key] = torch.cat(parts)
    return out


def _check_inputs(pos, x, counts, in_features: int):
    """Validate shapes; -> pos, x with padding rows zeroed (padding may hold anything, even NaN)."""
    if pos.ndim != 3 or pos.shape[-1] != 3:
        raise ValueError(f"pos must be (B, N, 3), got {tuple(pos.shape)}")
    if x.ndim != 3 or x.shape[:2] != pos.shape[:2]:
        raise ValueError(f"x must be (B, N, C) with (B, N) = {tuple(pos.shape[:2])}, got {tuple(x.shape)}")
    if x.shape[-1] != in_features:
        raise ValueError(f"the network expects {in_features} input channels per point, got {x.shape[-1]}")
    if counts.shape != pos.shape[:1] or bool((counts < 1).any()) or bool((counts > pos.shape[1]).any()):
        raise ValueError(f"counts must be (B,) in [1, N={pos.shape[1]}], got {counts.tolist()}")
    if bool((counts < pos.shape[1]).any()):
        pad = ~valid_mask(counts, pos.shape[1])[..., None]
        pos, x = pos.masked_fill(pad, 0.0), x.masked_fill(pad, 0.0)
    return pos, x


class _Encoder(nn.Module):
    """SA1, SA2, global SA shared by both networks (attribute names as in the paper's printout)."""

    def _init_encoder(self, in_features: int, h: Hierarchy):
        self.hierarchy = h
        self.sa1_module = SAModule(h.ratio1, h.radius1, h.neighbors1, MLP([in_features + 3, 64, 64, 128]))
        self.sa2_module = SAModule(h.ratio2, h.radius2, h.neighbors2, MLP([128 + 3, 128, 128, 256]))
        self.sa3_module = GlobalSAModule(MLP([256 + 3, 256, 512, 1024]))

    def plan(self, pos, counts) -> dict:
        return build_plan(pos, counts, self.hierarchy, segmentation=isinstance(self, PointNet2Segmentation))

    def _encode(self, pos, x, counts, plan):
        v0 = valid_mask(plan["counts0"], pos.shape[1])
        v1 = valid_mask(plan["counts1"], plan["idx1"].shape[1])
        v2 = valid_mask(plan["counts2"], plan["idx2"].shape[1])
        x1, pos1 = self.sa1_module(x, pos, plan["idx1"], plan["nbr1"], v1)
        x2, pos2 = self.sa2_module(x1, pos1, plan["idx2"], plan["nbr2"], v2)
        x3 = self.sa3_module(x2, pos2, v2)
        return (v0, v1, v2), (x1, x2, x3)


class PointNet2Segmentation(_Encoder):
    """Segmentation PointNet++: (pos (B, N, 3), x (B, N, C), counts (B,)) -> (B, N, out_channels).

    `skip_connections=False` is the paper's "No Skip Conn." ablation: the FP modules do not
    concatenate the finer level's features, so every point of a cloud gets the same output.
    """

    def __init__(self, in_features: int, out_channels: int = 3, hierarchy: Hierarchy = Hierarchy(),
                 skip_connections: bool = True, dropout: float = 0.5):
        super().__init__()
        self._init_encoder(in_features, hierarchy)
        s = skip_connections
        self.fp3_module = FPModule(1, MLP([1024 + 256 * s, 256, 256]), skip=s)
        self.fp2_module = FPModule(hierarchy.knn, MLP([256 + 128 * s, 256, 128]), skip=s)
        self.fp1_module = FPModule(hierarchy.knn, MLP([128 + in_features * s, 128, 128, 128]), skip=s)
        self.mlp = MLP([128, 128, 128, out_channels], norm=False, dropout=dropout)
        self.in_features, self.out_channels = in_features, out_channels

    def forward(self, pos, x, counts, plan: dict | None = None) -> torch.Tensor:
        pos, x = _check_inputs(pos, x, counts, self.in_features)
        plan = self.plan(pos, counts) if plan is None else plan
        (v0, v1, v2), (x1, x2, x3) = self._encode(pos, x, counts, plan)
        h2 = self.fp3_module(x3, x2, v2)
        h1 = self.fp2_module(h2, x1, v1, plan["fp2_idx"], plan["fp2_w"])
        h0 = self.fp1_module(h1, x, v0, plan["fp1_idx"], plan["fp1_w"])
        out = self.mlp(h0, v0).float()
        return out.masked_fill(~v0[..., None], 0.0)


class PointNet2Classification(_Encoder):
    """Classification PointNet++: (pos (B, N, 3), x (B, N, C), counts (B,)) -> (B, out_channels)."""

    def __init__(self, in_features: int, out_channels: int = 6, hierarchy: Hierarchy = Hierarchy(),
                 dropout: float = 0.5):
        super().__init__()
        self._init_encoder(in_features, hierarchy)
        self.mlp = MLP([1024, 512, 256, out_channels], norm=False, dropout=dropout)
        self.in_features, self.out_channels = in_features, out_channels

    def forward(self, pos, x, counts, plan: dict | None = None) -> torch.Tensor:
        pos, x = _check_inputs(pos, x, counts, self.in_features)
        plan = self.plan(pos, counts) if plan is None else plan
        _, (_, _, x3) = self._encode(pos, x, counts, plan)
        return self.mlp(x3[:, 0]).float()


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
