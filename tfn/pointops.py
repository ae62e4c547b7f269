"""Point-cloud sampling and neighbour search on padded batches with per-cloud counts.

A batch of clouds is padded: `pos` (B, N, 3) float32 with `counts` (B,) int64 valid points per
cloud (rows >= counts[b] are padding). No function here ever samples, gathers or weights a padding
point. Outputs are padded the same way, with padding entries filled by a valid index of the same
cloud so a gather is always safe; their values must be ignored (use the returned counts).

Distances are computed in float32 from coordinate differences (not |a|^2 + |b|^2 - 2ab), so a cloud
gets the same indices alone or in a batch. Positions are metres; radii are metres.

- `farthest_point_sample`: ceil(ratio * n_b) indices per cloud, deterministic start at index 0,
  by the rule of fluidsim.pointcloud.farthest_point_indices (its one definition).
- `ball_query`: for each centre, the k nearest points within the radius, the nearest (the centre
  itself) first and the others in index order (a max over them does not depend on the order, and
  no sort is needed); empty slots repeat the nearest, which leaves a max aggregation unchanged.
  `selection="first"` keeps the first k in index order instead, as the reference CUDA kernel.
- `knn_weights`: k nearest source points per target and inverse squared distance weights
  (PointNet++ feature propagation); missing neighbours get weight 0.

The sampling and the neighbour search run in tfn.native's C kernels where the library builds
(the same indices, one cloud at a time); otherwise the sampling runs in fluidsim's numpy and the
neighbour search in the PyTorch code below.
"""
from __future__ import annotations

import math

import torch

from fluidsim.pointcloud import farthest_point_indices

from . import native


def _native_ok(t: torch.Tensor) -> bool:
    return t.device.type == "cpu" and native.available("pointops")

# distance blocks are computed this many (centre x point) pairs at a time (memory bound)
_BLOCK_PAIRS = 1 << 22


def sample_counts(counts: torch.Tensor, ratio: float) -> torch.Tensor:
    """ceil(ratio * n) per cloud (at least 1), the number of centres PyG's fps samples."""
    return torch.clamp(torch.ceil(counts.double() * ratio).long(), min=1)


def valid_mask(counts: torch.Tensor, length: int) -> torch.Tensor:
    """(B,) counts -> (B, length) bool, True on real points."""
    return torch.arange(length, device=counts.device)[None, :] < counts[:, None]


def batched_gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, C), idx (B, ...) int indices into N -> (B, ..., C)."""
    b, n, c = x.shape
    flat = (idx.long() + (torch.arange(b, device=x.device) * n).view((b,) + (1,) * (idx.ndim - 1))).reshape(-1)
    return x.reshape(b * n, c).index_select(0, flat).reshape(idx.shape + (c,))


def farthest_point_sample(pos: torch.Tensor, counts: torch.Tensor, ratio: float):
    """Farthest point sampling per cloud, from its first point (fluidsim.pointcloud's rule).

    Args: pos (B, N, 3); counts (B,); ratio in (0, 1].
    Returns: idx (B, S) int64 into N with S = max(ceil(ratio * counts)), and the per-cloud sample
    counts (B,). Entries past a cloud's count repeat its first sample.
    """
    if not 0 < ratio <= 1:
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    b = pos.shape[0]
    s_counts = sample_counts(counts, ratio)
    sample = native.fps if _native_ok(pos) else farthest_point_indices
    idx = torch.zeros(b, int(s_counts.max()), dtype=torch.long)
    for i in range(b):
        pts = pos[i, :int(counts[i])].detach().float().cpu().numpy()
        sel = torch.from_numpy(sample(pts, int(s_counts[i]), 0))
        idx[i] = sel[0]
        idx[i, :len(sel)] = sel
    return idx.to(pos.device), s_counts


def _pair_sqdist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a (M, 3), b (N, 3) -> (M, N) squared distances from differences."""
    diff = a[:, None, :] - b[None, :, :]
    return (diff * diff).sum(-1)


def _k_smallest_within(centres: torch.Tensor, pts: torch.Tensor, k: int, radius2: float,
                       index_order: bool = False):
    """Per centre, the k nearest of `pts` with squared distance <= radius2 (inf where missing):
    (squared distances, indices) (M, k), the nearest first, the others by distance or, with
    `index_order`, by index (missing ones last)."""
    m, n = centres.shape[0], pts.shape[0]
    if _native_ok(pts):
        ind, vals = native.knn(pts.numpy(), centres.numpy(), k, radius2 if radius2 != math.inf else -1.0,
                               index_order, torch.get_num_threads())
        return torch.from_numpy(vals), torch.from_numpy(ind)
    k_eff = min(k, n)
    rows_per_block = max(1, _BLOCK_PAIRS // max(n, 1))
    out_d, out_i = [], []
    for lo in range(0, m, rows_per_block):
        d2 = _pair_sqdist(centres[lo:lo + rows_per_block], pts)
        if radius2 != math.inf:
            d2 = d2.masked_fill(d2 > radius2, float("inf"))
        vals, ind = torch.topk(d2, k_eff, dim=1, largest=False, sorted=True)
        out_d.append(vals)
        out_i.append(ind)
    vals, ind = torch.cat(out_d), torch.cat(out_i)
    if k_eff < k:
        pad = k - k_eff
        vals = torch.cat([vals, vals.new_full((m, pad), float("inf"))], 1)
        ind = torch.cat([ind, ind[:, :1].expand(m, pad)], 1)
    if index_order and k > 2:
        # missing ones (inf) sort after every index
        order = torch.where(torch.isinf(vals[:, 1:]), n, ind[:, 1:]).argsort(dim=1, stable=True)
        vals = torch.cat([vals[:, :1], vals[:, 1:].gather(1, order)], 1)
        ind = torch.cat([ind[:, :1], ind[:, 1:].gather(1, order)], 1)
    return vals, ind


NEIGHBOR_SELECTIONS = ("nearest", "first")
"""Which k points of a ball a query keeps: the k nearest, or the first k in the cloud's index order
(the reference PointNet++ CUDA kernel's rule, so the set depends on the point order)."""


def ball_query(pos: torch.Tensor, counts: torch.Tensor, centres: torch.Tensor, centre_counts: torch.Tensor,
               radius: float, k: int, selection: str = "nearest") -> torch.Tensor:
    """Up to k neighbours within `radius` of each centre.

    With selection "nearest": the k nearest, the nearest (the centre) first, then by index. With
    "first": the first k in index order. Which ones, not their order, is what a max over them sees.

    Args: pos (B, N, 3), counts (B,); centres (B, S, 3), centre_counts (B,) (centres are points
    of the same cloud, so each has itself as a neighbour).
    Returns: nbr (B, S, k) int64 into N; missing neighbours repeat the nearest (with "first": the
    first) one.
    """
    if k > 255:
        raise ValueError(f"at most 255 neighbours are supported, got {k}")   # tfn.modules max backward
    if selection not in NEIGHBOR_SELECTIONS:
        raise ValueError(f"neighbour selection must be one of {list(NEIGHBOR_SELECTIONS)}, got {selection!r}")
    b, s = centres.shape[:2]
    nbr = torch.zeros(b, s, k, dtype=torch.long, device=pos.device)
    for i in range(b):
        n_i, s_i = int(counts[i]), int(centre_counts[i])
        if selection == "first":
            nbr[i, :s_i] = _first_within(centres[i, :s_i].float(), pos[i, :n_i].float(), k, radius * radius)
            continue
        vals, ind = _k_smallest_within(centres[i, :s_i].float(), pos[i, :n_i].float(), k, radius * radius,
                                       index_order=True)
        ind = torch.where(torch.isinf(vals), ind[:, :1], ind)
        nbr[i, :s_i] = ind
    return nbr


def _first_within(centres: torch.Tensor, pts: torch.Tensor, k: int, radius2: float) -> torch.Tensor:
    """Per centre, the indices of the first k of `pts` (index order) with squared distance <=
    radius2, missing ones repeating the first: (M, k) int64. Each centre is one of the points, so
    every row finds at least itself."""
    if _native_ok(pts):
        ind, _ = native.knn(pts.numpy(), centres.numpy(), k, radius2, threads=torch.get_num_threads(),
                            first_found=True)
        return torch.from_numpy(ind)
    m, n = centres.shape[0], pts.shape[0]
    k_eff = min(k, n)
    rows_per_block = max(1, _BLOCK_PAIRS // max(n, 1))
    index = torch.arange(n, dtype=torch.float32, device=pts.device)
    out = []
    for lo in range(0, m, rows_per_block):
        inside = _pair_sqdist(centres[lo:lo + rows_per_block], pts) <= radius2
        key = torch.where(inside, index, float("inf"))
        vals, ind = torch.topk(key, k_eff, dim=1, largest=False, sorted=True)
        out.append(torch.where(torch.isinf(vals), ind[:, :1], ind))
    ind = torch.cat(out)
    if k_eff < k:
        ind = torch.cat([ind, ind[:, :1].expand(m, k - k_eff)], 1)
    return ind


def knn_weights(src_pos: torch.Tensor, src_counts: torch.Tensor, dst_pos: torch.Tensor,
                dst_counts: torch.Tensor, k: int):
    """The k nearest source points of each target and their interpolation weights.

    Args: src_pos (B, S, 3), src_counts (B,); dst_pos (B, N, 3), dst_counts (B,).
    Returns: idx (B, N, k) int64 into S and weights (B, N, k) float32, 1 / max(d^2, 1e-16)
    normalised to sum 1 over the neighbours found (PyG's knn_interpolate); 0 on missing ones.
    """
    b, n = dst_pos.shape[:2]
    idx = torch.zeros(b, n, k, dtype=torch.long, device=dst_pos.device)
    wts = torch.zeros(b, n, k, dtype=torch.float32, device=dst_pos.device)
    for i in range(b):
        s_i, n_i = int(src_counts[i]), int(dst_counts[i])
        vals, ind = _k_smallest_within(dst_pos[i, :n_i].float(), src_pos[i, :s_i].float(), k, math.inf)
        w = torch.where(torch.isinf(vals), torch.zeros_like(vals), 1.0 / vals.clamp_min(1e-16))
        idx[i, :n_i] = ind
        wts[i, :n_i] = w / w.sum(1, keepdim=True)
    return idx, wts


def interpolate(x_src: torch.Tensor, idx: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """x_src (B, S, C), idx/weights (B, N, k) -> (B, N, C) weighted sums of neighbour features.

    One fused gather-and-weighted-sum (embedding_bag with per-sample weights, in x_src's dtype)
    instead of a (B, N, k, C) gather, a product and a sum over k, which materialises the gathered
    neighbour features."""
    b, s, c = x_src.shape
    n, k = idx.shape[1:]
    flat = (idx.long() + (torch.arange(b, device=idx.device) * s)[:, None, None]).reshape(b * n, k)
    out = torch.nn.functional.embedding_bag(flat, x_src.reshape(b * s, c), mode="sum",
                                            per_sample_weights=weights.reshape(b * n, k).to(x_src.dtype))
    return out.reshape(b, n, c)
