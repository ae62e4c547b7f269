"""PointNet++ building blocks on padded batches (shapes in each docstring; B clouds, C channels).

Feature tensors are (B, L, C) at every level L of the hierarchy, with per-cloud counts; rows past
a cloud's count are padding. The MLPs are applied to real rows only, so padding never enters a
BatchNorm statistic, a max or an interpolation. Positions are metres in the world frame.

This is the reference code, in PyTorch ops. Where a native kernel computes the same function
(CPU, the sizes it covers), a module hands its forward to tfn.fused, which returns None otherwise.

The names and reprs follow PyTorch Geometric's PointNet++ examples so the module tree prints as in
the ToolFlowNet paper's appendix (`SAModule(conv=PointNetConv(local_nn=MLP(5, 64, 64, 128)))`).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from . import fused
from .pointops import batched_gather, interpolate


class MLP(nn.Module):
    """Linear -> BatchNorm -> ReLU (-> Dropout) per layer; the last layer is plain Linear.

    Args: channels [C_in, ..., C_out]; norm: BatchNorm1d on hidden layers; dropout after each
    hidden activation. Input (..., C_in) -> (..., C_out); with `valid` (...) bool, only the True
    rows are computed (others are 0) and only they enter the BatchNorm statistics.
    """

    def __init__(self, channels: Sequence[int], norm: bool = True, dropout: float = 0.0):
        super().__init__()
        self.channels = list(channels)
        self.lins = nn.ModuleList(nn.Linear(a, b) for a, b in zip(self.channels[:-1], self.channels[1:]))
        hidden = self.channels[1:-1]
        self.norms = nn.ModuleList(nn.BatchNorm1d(c) for c in hidden) if norm else None
        self.dropout = dropout
        # activations' dtype; bfloat16 runs the matmuls on the AMX units while parameters, BatchNorm
        # statistics and optimiser state stay float32 (set by tfn.policies via set_compute_dtype)
        self.compute_dtype = torch.float32
        self._eval_cache = None

    def _folded_state(self) -> list:
        """The tensors the folded eval layers depend on, read straight from the Linear and BatchNorm
        modules (cheaper than walking the module tree with parameters()/buffers() on every act())."""
        state = [t for lin in self.lins for t in (lin.weight, lin.bias) if t is not None]
        if self.norms is not None:
            state += [t for bn in self.norms for t in (bn.weight, bn.bias, bn.running_mean, bn.running_var)
                      if t is not None]
        return state

    def eval_layers(self, dtype: torch.dtype | None = None) -> list:
        """Eval under no_grad: per Linear (weight, bias, None) in `dtype` (default: the compute
        dtype) with every BatchNorm folded in (cached until a parameter or statistic changes, or
        another dtype is asked for; see _layers)."""
        if self.training or torch.is_grad_enabled():
            raise ValueError("eval_layers is for eval mode under torch.no_grad()")
        return self._layers(False, True, dtype)

    def _layers(self, first_applied: bool, last_bias: bool, dtype: torch.dtype | None = None) -> list:
        """Per Linear: (weight, bias or None, BatchNorm to apply after it or None), weights in
        `dtype` (default: the compute dtype). Eval: BatchNorm (running statistics) is folded into
        the Linear before it, the same affine map. Under no_grad in eval the result is cached until a parameter or
        statistic changes (tensor versions: an optimiser step or load_state_dict bumps them)."""
        fold = not self.training
        cacheable = fold and not torch.is_grad_enabled()
        if cacheable:
            key = (dtype or self.compute_dtype, first_applied, last_bias,
                   tuple((t.data_ptr(), t._version) for t in self._folded_state()))
            if self._eval_cache is not None and self._eval_cache[0] == key:
                return self._eval_cache[1]
        dt, last, layers = dtype or self.compute_dtype, len(self.lins) - 1, []
        for i, lin in enumerate(self.lins):
            bn = self.norms[i] if (self.norms is not None and i < last) else None
            weight, bias = lin.weight, lin.bias
            if bn is not None and fold and not (i == 0 and first_applied):
                scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                weight, bias = weight * scale[:, None], bn.bias - bn.running_mean * scale
                bn = None
            elif bn is not None or (i == last and not last_bias):
                # a bias right before BatchNorm cancels exactly (batch mean in training; the
                # running mean, which would include it, in eval), so it is left out: the same
                # function, one pass less each way; the parameter stays (module tree, count)
                bias = None
            layers.append((weight.to(dt), None if bias is None else bias.to(dt), bn))
        if cacheable:
            self._eval_cache = (key, layers)
        return layers

    def _rows(self, x: torch.Tensor, first_applied: bool = False, last_bias: bool = True,
              skip_last: bool = False, first_normalized: bool = False,
              before_last_norm: bool = False) -> torch.Tensor:
        x = x.to(self.compute_dtype)
        layers = self._layers(first_applied and not first_normalized, last_bias)
        last = len(layers) - 1
        for i, (weight, bias, bn) in enumerate(layers):
            if i == last and skip_last:
                break
            if i > 0 or not (first_applied or first_normalized):
                x = nn.functional.linear(x, weight, bias)
            if i == last or (before_last_norm and i == last - 1):
                break
            if bn is not None and self.training:
                x = fused.batch_norm_relu_train(x, bn)
                bn.num_batches_tracked.add_(1)
            else:
                if bn is not None:
                    x = nn.functional.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias,
                                                 False, bn.momentum, bn.eps)
                # in place: neither batch_norm's nor linear's backward needs its output
                x = torch.relu_(x)
            if self.dropout > 0 and self.training:
                x = fused.dropout(x, self.dropout)
        return x

    def forward(self, x: torch.Tensor, valid: torch.Tensor | None = None,
                first_applied: bool = False, last_bias: bool = True, skip_last: bool = False,
                first_normalized: bool = False, before_last_norm: bool = False) -> torch.Tensor:
        """`first_applied`: x is already the first Linear's output (see PointNetConv);
        `first_normalized` (eval only): x is already the first layer's output with its BatchNorm
        applied, as the folded weights of `eval_layers` give it (see FPModule);
        `last_bias=False`: the last Linear's bias is left for the caller to add;
        `skip_last`: return the last Linear's input (the caller applies that Linear);
        `before_last_norm` (with skip_last): return it before the last hidden layer's BatchNorm +
        ReLU (the caller applies them with the last Linear: tfn.fused)."""
        if first_normalized and self.training:
            raise ValueError("first_normalized needs eval mode (BatchNorm with running statistics)")
        if before_last_norm and not (skip_last and self.norms is not None):
            raise ValueError("before_last_norm needs skip_last and BatchNorm layers")
        want = self.channels[1] if (first_applied or first_normalized) else self.channels[0]
        if x.shape[-1] != want:
            raise ValueError(f"{self!r} expects {want} input channels, got {x.shape[-1]}")
        width = self.channels[-2] if skip_last else self.channels[-1]
        if valid is None or bool(valid.all()):
            out = self._rows(x.reshape(-1, x.shape[-1]), first_applied, last_bias, skip_last, first_normalized,
                             before_last_norm)
            return out.reshape(x.shape[:-1] + (width,))
        rows = self._rows(x[valid], first_applied, last_bias, skip_last, first_normalized, before_last_norm)
        out = rows.new_zeros(x.shape[:-1] + (width,))
        out[valid] = rows
        return out

    def __repr__(self) -> str:
        return f"MLP({', '.join(str(c) for c in self.channels)})"


class PointNetConv(nn.Module):
    """PointNet layer: per centre i, max over neighbours j of local_nn([x_j, pos_j - pos_i]).

    forward(x (B, N, C) or None, pos (B, N, 3), centres (B, S, 3), nbr (B, S, K) into N,
    centre_valid (B, S)) -> (B, S, C_out).

    The PyTorch path, where tfn.fused.pointnet_conv does not apply: the neighbour rows are gathered
    (`_group`) and pushed through local_nn; in eval under no_grad in cache-sized blocks of
    centres, in training with the last Linear and the max in one call
    (tfn.fused.linear_max_over_neighbours, max(dim)'s gradient).
    """

    def __init__(self, local_nn: MLP):
        super().__init__()
        self.local_nn = local_nn

    # with at least this many input features, the first Linear is applied to the points before
    # grouping: W [x_j, rel] + b = (W_x x_j)[gathered] + W_rel rel + b, the same function with the
    # big matmul on N points instead of S * K neighbour rows
    SPLIT_FIRST_LAYER_MIN_FEATURES = 32

    # inference pushes blocks of neighbourhoods through the MLP whose widest activation has about
    # this many elements (2 MB in bf16: it stays in the cache; exact, eval rows are independent)
    INFERENCE_BLOCK_ELEMENTS = 1 << 20

    def forward(self, x, pos, centres, nbr, centre_valid):
        out = fused.pointnet_conv(self, x, pos, centres, nbr, centre_valid)
        if out is not None:
            return out
        nn_ = self.local_nn
        dt = nn_.compute_dtype
        split = x is not None and x.shape[-1] >= self.SPLIT_FIRST_LAYER_MIN_FEATURES
        if split:
            c = x.shape[-1]
            feats = nn.functional.linear(x.to(dt), nn_.lins[0].weight[:, :c].to(dt))   # (B, N, C1)
        else:
            feats = None if x is None else x.to(dt)
        # max_k(W h_k + b) = max_k(W h_k) + b (exactly: rounding is monotonic), so the last bias is
        # added to the S maxima instead of the S * K rows
        bias = nn_.lins[-1].bias.to(dt)
        if not nn_.training and not torch.is_grad_enabled():
            return self._blocked_inference(feats, pos, centres, nbr, centre_valid, split, bias)
        grouped = self._group(feats, pos, centres, nbr, split)
        w_last = nn_.lins[-1].weight.to(dt)
        if not bool(centre_valid.all()):
            h = nn_(grouped[centre_valid], first_applied=split, skip_last=True)    # (M, K, C_hidden)
            out = h.new_zeros(centre_valid.shape + (w_last.shape[0],))
            out[centre_valid] = fused.linear_max_over_neighbours(h, w_last) + bias
            return out
        h = nn_(grouped, first_applied=split, skip_last=True)                      # (B, S, K, C_hidden)
        return fused.linear_max_over_neighbours(h.flatten(0, 1), w_last).unflatten(0, h.shape[:2]) + bias

    def _group(self, feats, pos, centres, nbr, split):
        """-> (B, S, K, C) MLP input rows [x_j, pos_j - c_i] (with `split`: the first Linear's
        output, feats being the per-point part W_x x_j)."""
        nn_ = self.local_nn
        dt = nn_.compute_dtype
        rel = (batched_gather(pos, nbr) - centres[:, :, None, :]).to(dt)      # (B, S, K, 3) fp32 diff
        if split:
            w_rel = nn_.lins[0].weight[:, -3:].to(dt)
            b = None if nn_.norms is not None else nn_.lins[0].bias.to(dt)   # cancelled by BatchNorm
            return batched_gather(feats, nbr) + nn.functional.linear(rel, w_rel, b)
        return rel if feats is None else torch.cat([batched_gather(feats, nbr), rel], -1)

    def _blocked_inference(self, feats, pos, centres, nbr, centre_valid, split, bias):
        """Eval under no_grad: the valid centres of the whole batch in blocks of about
        INFERENCE_BLOCK_ELEMENTS activations, the max over each neighbourhood plus the last bias."""
        b, s, k = nbr.shape
        n = pos.shape[1]
        flat_nbr = (nbr + (torch.arange(b, device=nbr.device) * n)[:, None, None]).reshape(1, b * s, k)
        flat_pos, flat_centres = pos.reshape(1, b * n, 3), centres.reshape(1, b * s, 3)
        flat_feats = None if feats is None else feats.reshape(1, b * n, feats.shape[-1])
        rows = centre_valid.reshape(-1).nonzero().squeeze(1)
        out = torch.zeros(b * s, self.local_nn.channels[-1], dtype=bias.dtype, device=pos.device)
        step = max(1, self.INFERENCE_BLOCK_ELEMENTS // (k * max(self.local_nn.channels[1:])))
        for lo in range(0, len(rows), step):
            sel = rows[lo:lo + step]
            grouped = self._group(flat_feats, flat_pos, flat_centres[:, sel], flat_nbr[:, sel], split)
            h = self.local_nn(grouped[0], first_applied=split, last_bias=False)     # (M, K, C_out)
            out[sel] = h.amax(dim=-2) + bias
        return out.reshape(b, s, -1)

    def __repr__(self) -> str:
        return f"PointNetConv(local_nn={self.local_nn!r}, global_nn=None)"


class SAModule(nn.Module):
    """Set abstraction: farthest point sampling (ratio), ball query (radius r, up to k), PointNetConv.

    The sampling/grouping indices come from a plan (see networks.build_plan); this module only
    applies the learned part. forward(x (B, N, C), pos (B, N, 3), idx (B, S), nbr (B, S, K),
    centre_valid (B, S)) -> (x' (B, S, C'), pos' (B, S, 3)).
    """

    def __init__(self, ratio: float, r: float, k: int, local_nn: MLP):
        super().__init__()
        self.ratio, self.r, self.k = ratio, r, k
        self.conv = PointNetConv(local_nn)

    def forward(self, x, pos, idx, nbr, centre_valid):
        centres = batched_gather(pos, idx)
        return self.conv(x, pos, centres, nbr, centre_valid), centres


class GlobalSAModule(nn.Module):
    """Global set abstraction: nn([x, pos]) on every real point, max over each cloud.

    forward(x (B, N, C), pos (B, N, 3), valid (B, N)) -> (B, 1, C_out).
    """

    def __init__(self, mlp: MLP):
        super().__init__()
        self.nn = mlp

    def forward(self, x, pos, valid):
        out = fused.global_sa(self.nn, x, pos, valid)
        if out is not None:
            return out
        h = self.nn(torch.cat([x, pos.to(x.dtype)], -1), valid)
        h = h.masked_fill(~valid[..., None], float("-inf"))
        return h.max(dim=1, keepdim=True).values


class FPModule(nn.Module):
    """Feature propagation: k-NN inverse-distance interpolation to the finer level, concatenation
    with that level's skip features (unless `skip` is False: the no-skip ablation), then nn.

    forward(x_coarse (B, S, C), x_skip (B, N, C_s) or None, valid (B, N), idx/weights (B, N, k)
    or None when the coarse level is one global feature per cloud) -> (B, N, C_out).

    The first Linear is applied before the interpolation, on the coarse level: W [interp(x), s] =
    interp(W_x x) + W_s s, since the interpolation is linear (the same function, the big matmul on
    S rows instead of N; for the global feature on one row per cloud instead of N).
    """

    def __init__(self, k: int, mlp: MLP, skip: bool = True):
        super().__init__()
        self.k, self.skip = k, skip
        self.nn = mlp
        self._eval_cache = None           # see _eval_first_layer

    def _eval_first_layer(self, c: int):
        """Eval: the first Linear with its BatchNorm folded in (MLP.eval_layers), as contiguous
        (coarse columns, skip columns or None, bias); cached with the folded layers."""
        layers = self.nn.eval_layers()
        if self._eval_cache is not None and self._eval_cache[0] is layers and self._eval_cache[1] == c:
            return self._eval_cache[2]
        w, b, _ = layers[0]
        split = (w[:, :c].contiguous(), w[:, c:].contiguous() if w.shape[1] > c else None, b)
        self._eval_cache = (layers, c, split)
        return split

    def forward(self, x_coarse, x_skip, valid, idx=None, weights=None):
        nn_ = self.nn
        want = x_coarse.shape[-1] + (x_skip.shape[-1] if self.skip and x_skip is not None else 0)
        if want != nn_.channels[0]:
            raise ValueError(f"{nn_!r} expects {nn_.channels[0]} input channels, got {want}")
        if idx is None and x_coarse.shape[1] != 1:
            raise ValueError("FPModule without neighbour indices needs one coarse point per cloud")
        if not nn_.training and not torch.is_grad_enabled():
            return self._eval_forward(x_coarse, x_skip, valid, idx, weights)
        dt = nn_.compute_dtype
        w = nn_.lins[0].weight.to(dt)
        c = x_coarse.shape[-1]
        h = nn.functional.linear(x_coarse.to(dt), w[:, :c])                     # (B, S, C1)
        h = h.expand(-1, valid.shape[1], -1) if idx is None else interpolate(h, idx, weights)
        if self.skip and x_skip is not None:
            h = h + nn.functional.linear(x_skip.to(dt), w[:, c:])
        if nn_.norms is None:                    # with BatchNorm the first bias cancels (MLP)
            h = h + nn_.lins[0].bias.to(dt)
        return nn_(h, valid, first_applied=True)

    def _eval_forward(self, x_coarse, x_skip, valid, idx, weights):
        """Eval: the same function with the first BatchNorm folded into the first Linear, whose
        bias is added on the coarse level (interpolation weights sum to 1, so interp(W x + b) =
        interp(W x) + b), and no per-call weight conversions."""
        nn_ = self.nn
        w_coarse, w_skip, bias = self._eval_first_layer(x_coarse.shape[-1])
        h = nn.functional.linear(x_coarse.to(nn_.compute_dtype), w_coarse, bias)   # (B, S, C1)
        if idx is None and not (self.skip and x_skip is not None):
            # every point gets its cloud's one coarse feature (the No Skip ablation's global
            # level): the per-row MLP runs once per cloud, and padding rows are zero as below
            out = nn_(h, None, first_normalized=True)                              # (B, 1, C)
            return out.expand(-1, valid.shape[1], -1) * valid[..., None].to(out.dtype)
        h = h.expand(-1, valid.shape[1], -1) if idx is None else interpolate(h, idx, weights)
        if self.skip and x_skip is not None:
            h = h + nn.functional.linear(x_skip.to(nn_.compute_dtype), w_skip)
        return nn_(h, valid, first_normalized=True)
