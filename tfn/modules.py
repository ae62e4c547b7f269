"""PointNet++ building blocks on padded batches (shapes in each docstring; B clouds, C channels).

Feature tensors are (B, L, C) at every level L of the hierarchy, with per-cloud counts; rows past
a cloud's count are padding. The MLPs are applied to real rows only, so padding never enters a
BatchNorm statistic, a max or an interpolation. Positions are metres in the world frame.

The names and reprs follow PyTorch Geometric's PointNet++ examples so the module tree prints as in
the ToolFlowNet paper's appendix (`SAModule(conv=PointNetConv(local_nn=MLP(5, 64, 64, 128)))`).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from . import native
from .pointops import batched_gather, interpolate


class _MaxOverNeighbours(torch.autograd.Function):
    """max over dim -2 of (..., K, C), the PyTorch path (the training path of PointNetConv is the
    fused `linear_max_over_neighbours`; this one serves other devices and dtypes). Forward by
    amax; the gradient is shared equally among exact ties, which only occur for the repeated
    filler neighbours of a ball query (copies of one point), so each point gets the same total
    gradient as with max(dim)'s pick-one rule."""

    @staticmethod
    def forward(ctx, x):
        y = x.amax(dim=-2)
        ctx.save_for_backward(x, y)
        return y

    @staticmethod
    def backward(ctx, grad):
        x, y = ctx.saved_tensors
        mask = x == y.unsqueeze(-2)
        # ties per (row, channel), K <= 255; summing the bool mask viewed as uint8 in uint8 avoids
        # a full-size int conversion (measured 3 ms vs 176 ms for 8000 x 64 x 128)
        count = mask.view(torch.uint8).sum(-2, keepdim=True, dtype=torch.uint8)
        return torch.where(mask, (grad.unsqueeze(-2) / count).to(x.dtype), 0)


def _native_max_ok(x: torch.Tensor) -> bool:
    return (x.device.type == "cpu" and x.is_contiguous() and x.shape[-2] <= 255
            and x.shape[-1] <= native.MAX_OVER_K_CHANNELS
            and str(x.dtype).split(".")[-1] in native.MAX_OVER_K_DTYPES and native.available("linear_max"))


class _LinearMaxOverNeighbours(torch.autograd.Function):
    """y = max over dim -2 of (x @ w.T), x (M, K, C_in), w (C_out, C_in), with max(dim)'s
    pick-one gradient, never materialising the (M, K, C_out) product: the forward multiplies
    blocks of neighbourhoods that stay in the cache and keeps only maxima and a uint8 argmax (one
    C pass, ~10x cheaper than max(dim)); the backward (tfn.native) sends each channel's gradient
    through its argmax row only, C_out * C_in multiply-adds per neighbourhood instead of K times
    that in two dense products and an amax-mask backward, which were a third of the training
    step. The same function and gradient as `x @ w.T` then max(dim) (float32 accumulation)."""

    BLOCK_ELEMENTS = 1 << 20     # product elements per forward block (2 MB in bfloat16)

    @staticmethod
    def forward(ctx, x, w):
        m, k, _ = x.shape
        cout = w.shape[0]
        fused = None
        if x.dtype == torch.bfloat16 and w.shape[1] % 2 == 0:
            # one pass in registers (AVX512-BF16), the maximum of the float32 sums
            fused = native.linear_max(x, native.vnni_pairs(w), torch.get_num_threads())
        elif x.dtype == torch.float32 and cout % 16 == 0:
            # one pass in registers (float32 tiles with FMA)
            fused = native.linear_max(x, native.panels16(w), torch.get_num_threads())
        if fused is not None:
            y, arg = fused
        else:
            y = torch.empty((m, cout), dtype=x.dtype)
            arg = torch.empty((m, cout), dtype=torch.uint8)
            wt = w.t()
            rows = max(1, _LinearMaxOverNeighbours.BLOCK_ELEMENTS // (k * cout))
            for lo in range(0, m, rows):
                hi = min(m, lo + rows)
                native.max_over_k(torch.matmul(x[lo:hi], wt), y[lo:hi], arg[lo:hi])
        ctx.save_for_backward(x, w, arg)
        return y

    @staticmethod
    def backward(ctx, grad):
        x, w, arg = ctx.saved_tensors
        dx, dw = native.linear_max_backward(grad, arg, x, w)
        return dx, dw.to(w.dtype)


def linear_max_over_neighbours(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(M, K, C_in), (C_out, C_in) -> (M, C_out): max over K of x @ w.T (fused when native)."""
    if (x.requires_grad or w.requires_grad) and _native_max_ok(x) and x.dtype == w.dtype \
            and w.shape[0] <= native.MAX_OVER_K_CHANNELS:
        return _LinearMaxOverNeighbours.apply(x, w)
    return max_over_neighbours(nn.functional.linear(x, w))


def max_over_neighbours(x: torch.Tensor) -> torch.Tensor:
    """(..., K, C) -> (..., C)."""
    if not x.requires_grad:
        return x.amax(dim=-2)
    return _MaxOverNeighbours.apply(x)


class _GroupedFirstLayer(torch.autograd.Function):
    """The first Linear of a PointNet layer on its neighbour rows from the per-point part p = W_x x
    (Np, C) and r = W_rel (C, 3): z[t, q] = p[j] + r (pos_j - c_i), i = rows[t], j = nbr[i, q], in one
    native pass (tfn.native.grouped_affine) instead of a gather, a concatenation and a K = 6 matmul;
    its backward scatters into p and reduces into r. float32 arithmetic, z in the compute dtype."""

    @staticmethod
    def forward(ctx, p, r, pos, centres, nbr, rows, dtype):
        threads = torch.get_num_threads()
        z = native.grouped_affine(p, r, pos, centres, nbr, rows, dtype, threads)
        ctx.save_for_backward(pos, centres, nbr, rows)
        ctx.num_points, ctx.threads, ctx.p_dtype, ctx.r_dtype = p.shape[0], threads, p.dtype, r.dtype
        return z

    @staticmethod
    def backward(ctx, grad):
        pos, centres, nbr, rows = ctx.saved_tensors
        dp, dr = native.grouped_affine_backward(grad, pos, centres, nbr, rows, ctx.num_points, ctx.threads)
        return dp.to(ctx.p_dtype), dr.to(ctx.r_dtype), None, None, None, None, None


class _BatchNormReLU(torch.autograd.Function):
    """relu(batch_norm(z)) in training mode (batch statistics), z (M, C), fused in tfn.native: the
    forward makes two passes over memory instead of five, the backward two instead of eight (the
    ReLU mask is recomputed from z, which BatchNorm's backward keeps anyway). The same function and
    gradients as the two PyTorch ops up to float rounding. Returns (y, batch mean, biased batch
    variance); the caller updates the running statistics."""

    @staticmethod
    def forward(ctx, z, weight, bias, eps):
        threads = torch.get_num_threads()
        y, mean, var, a, b = native.bn_relu_forward(z, weight, bias, eps, threads)
        ctx.save_for_backward(z, weight, mean.float(), (var + eps).rsqrt().float(), a, b)
        ctx.threads = threads
        ctx.mark_non_differentiable(mean, var)
        return y, mean, var

    @staticmethod
    def backward(ctx, grad, _grad_mean, _grad_var):
        z, weight, mean, invstd, a, b = ctx.saved_tensors
        dz, dgamma, dbeta = native.bn_relu_backward(grad, z, weight, mean, invstd, a, b, ctx.threads)
        return dz, dgamma.to(weight.dtype), dbeta.to(weight.dtype), None


def batch_norm_relu_train(x: torch.Tensor, bn: nn.BatchNorm1d) -> torch.Tensor:
    """relu(bn(x)) for x (M, C) in training mode, updating bn's running statistics (momentum) as
    nn.BatchNorm1d does; natively fused where it applies, else the two PyTorch ops."""
    fused = (x.device.type == "cpu" and x.ndim == 2 and x.is_contiguous() and x.shape[0] > 1
             and x.dtype in (torch.float32, torch.bfloat16) and bn.affine and bn.track_running_stats
             and bn.momentum is not None and native.available("bn_relu"))
    if not fused:
        x = nn.functional.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias, True,
                                     bn.momentum, bn.eps)
        return torch.relu_(x)
    y, mean, var = _BatchNormReLU.apply(x, bn.weight, bn.bias, bn.eps)
    m = x.shape[0]
    with torch.no_grad():
        bn.running_mean.mul_(1 - bn.momentum).add_(mean.to(bn.running_mean.dtype), alpha=bn.momentum)
        bn.running_var.mul_(1 - bn.momentum).add_((var * (m / (m - 1))).to(bn.running_var.dtype),
                                                  alpha=bn.momentum)
    return y


def dropout(x: torch.Tensor, p: float) -> torch.Tensor:
    """Training-mode dropout: zero each element with probability p, scale the rest by 1 / (1 - p).
    The same distribution as nn.functional.dropout; its keep mask comes from torch.rand (the global
    torch generator) instead of bernoulli_, which is ~3x slower on this CPU (72 vs 24 ms for 6M)."""
    if not 0 <= p < 1:
        raise ValueError(f"dropout probability must be in [0, 1), got {p}")
    keep = torch.rand(x.shape, device=x.device) >= p
    return x * keep.to(x.dtype).mul_(1.0 / (1.0 - p))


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
        self._fused_cache = None          # see _fused_eval_weights

    def _folded_state(self) -> list:
        """The tensors the folded eval layers depend on, read straight from the Linear and BatchNorm
        modules (walking the module tree with parameters()/buffers() costs ~0.3 ms per act())."""
        state = [t for lin in self.lins for t in (lin.weight, lin.bias) if t is not None]
        if self.norms is not None:
            state += [t for bn in self.norms for t in (bn.weight, bn.bias, bn.running_mean, bn.running_var)
                      if t is not None]
        return state

    def eval_layers(self) -> list:
        """Eval under no_grad: per Linear (weight, bias, None) in the compute dtype with every
        BatchNorm folded in (cached until a parameter or statistic changes; see _layers)."""
        if self.training or torch.is_grad_enabled():
            raise ValueError("eval_layers is for eval mode under torch.no_grad()")
        return self._layers(False, True)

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
              skip_last: bool = False, first_normalized: bool = False) -> torch.Tensor:
        x = x.to(self.compute_dtype)
        layers = self._layers(first_applied and not first_normalized, last_bias)
        last = len(layers) - 1
        for i, (weight, bias, bn) in enumerate(layers):
            if i == last and skip_last:
                break
            if i > 0 or not (first_applied or first_normalized):
                x = nn.functional.linear(x, weight, bias)
            if i == last:
                break
            if bn is not None and self.training:
                x = batch_norm_relu_train(x, bn)
                bn.num_batches_tracked.add_(1)
            else:
                if bn is not None:
                    x = nn.functional.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias,
                                                 False, bn.momentum, bn.eps)
                # in place: neither batch_norm's nor linear's backward needs its output
                x = torch.relu_(x)
            if self.dropout > 0 and self.training:
                x = dropout(x, self.dropout)
        return x

    def forward(self, x: torch.Tensor, valid: torch.Tensor | None = None,
                first_applied: bool = False, last_bias: bool = True, skip_last: bool = False,
                first_normalized: bool = False) -> torch.Tensor:
        """`first_applied`: x is already the first Linear's output (see PointNetConv);
        `first_normalized` (eval only): x is already the first layer's output with its BatchNorm
        applied, as the folded weights of `eval_layers` give it (see FPModule);
        `last_bias=False`: the last Linear's bias is left for the caller to add;
        `skip_last`: return the last Linear's input (the caller applies that Linear)."""
        if first_normalized and self.training:
            raise ValueError("first_normalized needs eval mode (BatchNorm with running statistics)")
        want = self.channels[1] if (first_applied or first_normalized) else self.channels[0]
        if x.shape[-1] != want:
            raise ValueError(f"{self!r} expects {want} input channels, got {x.shape[-1]}")
        width = self.channels[-2] if skip_last else self.channels[-1]
        if valid is None or bool(valid.all()):
            out = self._rows(x.reshape(-1, x.shape[-1]), first_applied, last_bias, skip_last, first_normalized)
            return out.reshape(x.shape[:-1] + (width,))
        rows = self._rows(x[valid], first_applied, last_bias, skip_last, first_normalized)
        out = rows.new_zeros(x.shape[:-1] + (width,))
        out[valid] = rows
        return out

    def __repr__(self) -> str:
        return f"MLP({', '.join(str(c) for c in self.channels)})"


def _fused_eval_weights(mlp: "MLP", dtype: torch.dtype):
    """Eval weights of a 3-layer MLP for the fused kernels (tfn.native.pointnet_max):
    (W1x, b1, R, W2, b2, W3, b3) with BatchNorm folded, float32 except W2, W3, packed for the
    kernel of `dtype` (bf16 VNNI pairs or float32 panels); R = the first layer's columns for the
    3 relative coordinates. Cached with the folded layers (MLP._layers)."""
    layers = mlp._layers(False, True, torch.float32)
    if mlp._fused_cache is not None and mlp._fused_cache[0] is layers and mlp._fused_cache[1] == dtype:
        return mlp._fused_cache[2]
    (w1, b1, _), (w2, b2, _), (w3, b3, _) = layers
    c = w1.shape[1] - 3
    pack = native.vnni_pairs if dtype == torch.bfloat16 else native.panels16
    packed = (w1[:, :c].contiguous(), torch.zeros(w1.shape[0]) if b1 is None else b1.contiguous(),
              w1[:, c:].t().contiguous(), pack(w2),
              torch.zeros(w2.shape[0]) if b2 is None else b2.contiguous(), pack(w3), b3.contiguous())
    mlp._fused_cache = (layers, dtype, packed)
    return packed


def fused_pointnet_eval(mlp: "MLP", x, pos, centres, nbr, rows):
    """max over neighbours j of mlp([x_j, pos_j - c_i]) for the centres `rows`, in eval, in one
    native pass per neighbourhood (tfn.native.pointnet_max, bf16 or float32 by the compute dtype):
    x (B, N, C) or None, pos (B, N, 3), centres (M, 3) flat, nbr (M, K) flat indices into B * N
    points, rows (R,) -> (R, C_out) in the compute dtype; None where it does not apply (not three
    layers, sizes, no kernel)."""
    c1, c2, c3 = mlp.channels[1:] if len(mlp.channels) == 4 else (0, 0, 0)
    dtype = mlp.compute_dtype
    if dtype == torch.bfloat16:
        fits = not (c1 % 16 or c2 % 64 or c3 % 64)
    elif dtype == torch.float32:
        fits = not (c1 % 8 or c2 % 16 or c3 % 16)
    else:
        return None
    if not fits or c1 == 0 or pos.device.type != "cpu" or not native.available("fused_inference"):
        return None
    w1x, b1, r1, w2, b2, w3, b3 = _fused_eval_weights(mlp, dtype)
    b, n = pos.shape[:2]
    p1 = b1.expand(b * n, c1) if x is None else nn.functional.linear(x.reshape(b * n, -1).float(), w1x, b1)
    return native.pointnet_max(rows, nbr.contiguous(), pos.reshape(b * n, 3).float().contiguous(),
                               centres.float().contiguous(), p1.contiguous(), r1, w2, b2, w3, b3,
                               torch.get_num_threads())


class PointNetConv(nn.Module):
    """PointNet layer: per centre i, max over neighbours j of local_nn([x_j, pos_j - pos_i]).

    forward(x (B, N, C) or None, pos (B, N, 3), centres (B, S, 3), nbr (B, S, K) into N,
    centre_valid (B, S)) -> (B, S, C_out).
    """

    def __init__(self, local_nn: MLP):
        super().__init__()
        self.local_nn = local_nn

    # with at least this many input features, the first Linear is applied to the points before
    # grouping: W [x_j, rel] + b = (W_x x_j)[gathered] + W_rel rel + b, the same function with the
    # big matmul on N points instead of S * K neighbour rows
    SPLIT_FIRST_LAYER_MIN_FEATURES = 32

    # inference pushes blocks of neighbourhoods through the MLP whose widest activation has about
    # this many elements (2 MB in bf16: it stays in the cache; exact, eval rows are independent).
    # Measured at 2000 points / 64 neighbours: SA1 9.4 ms, SA2 7.6 ms per cloud, against 11.1 and
    # 10.0 ms with 16k-row blocks and ~2x that unblocked.
    INFERENCE_BLOCK_ELEMENTS = 1 << 20

    def forward(self, x, pos, centres, nbr, centre_valid):
        nn_ = self.local_nn
        dt = nn_.compute_dtype
        inference = not nn_.training and not torch.is_grad_enabled()
        if inference:
            out = self._fused_inference(x, pos, centres, nbr, centre_valid)
            if out is not None:
                return out
        elif pos.device.type == "cpu" and native.available("grouped_first_layer"):
            # (inference without the fused kernel keeps the cache-sized blocks below)
            return self._native_grouped(x, pos, centres, nbr, centre_valid)
        split = x is not None and x.shape[-1] >= self.SPLIT_FIRST_LAYER_MIN_FEATURES
        if split:
            c = x.shape[-1]
            feats = nn.functional.linear(x.to(dt), nn_.lins[0].weight[:, :c].to(dt))   # (B, N, C1)
        else:
            feats = None if x is None else x.to(dt)
        # max_k(W h_k + b) = max_k(W h_k) + b (exactly: rounding is monotonic), so the last bias is
        # added to the S maxima instead of the S * K rows
        bias = nn_.lins[-1].bias.to(dt)
        if inference:
            return self._blocked_inference(feats, pos, centres, nbr, centre_valid, split, bias)
        grouped = self._group(feats, pos, centres, nbr, split)
        w_last = nn_.lins[-1].weight.to(dt)
        if not bool(centre_valid.all()):
            h = nn_(grouped[centre_valid], first_applied=split, skip_last=True)    # (M, K, C_hidden)
            out = h.new_zeros(centre_valid.shape + (w_last.shape[0],))
            out[centre_valid] = linear_max_over_neighbours(h, w_last) + bias
            return out
        h = nn_(grouped, first_applied=split, skip_last=True)                      # (B, S, K, C_hidden)
        return linear_max_over_neighbours(h.flatten(0, 1), w_last).unflatten(0, h.shape[:2]) + bias

    def _native_grouped(self, x, pos, centres, nbr, centre_valid):
        """The training (or grad-enabled) forward with the first layer from its per-point part
        (_GroupedFirstLayer), the hidden layers, and the fused last Linear + max."""
        nn_ = self.local_nn
        dt = nn_.compute_dtype
        b, n = pos.shape[:2]
        s, k = nbr.shape[1:]
        w1 = nn_.lins[0].weight
        c = 0 if x is None else x.shape[-1]
        if c:
            p = nn.functional.linear(x.reshape(b * n, c).to(dt), w1[:, :c].to(dt)).float()
        else:
            p = w1.new_zeros(b * n, w1.shape[0])
        if nn_.norms is None:                    # with BatchNorm the first bias cancels (MLP)
            p = p + nn_.lins[0].bias.float()
        flat_nbr = (nbr + (torch.arange(b) * n)[:, None, None]).reshape(b * s, k).contiguous()
        rows = centre_valid.reshape(-1).nonzero().squeeze(1)
        z = _GroupedFirstLayer.apply(p, w1[:, c:].float(), pos.reshape(b * n, 3).float().contiguous(),
                                     centres.reshape(b * s, 3).float().contiguous(), flat_nbr, rows, dt)
        h = nn_(z, first_applied=True, skip_last=True)                           # (M, K, C_hidden)
        y = linear_max_over_neighbours(h, nn_.lins[-1].weight.to(dt)) + nn_.lins[-1].bias.to(dt)
        if len(rows) == b * s:
            return y.reshape(b, s, -1)
        out = y.new_zeros(b * s, y.shape[-1])
        out[rows] = y
        return out.reshape(b, s, -1)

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

    def _fused_inference(self, x, pos, centres, nbr, centre_valid):
        """The eval forward in one native pass per neighbourhood, or None (see fused_pointnet_eval)."""
        b, s, k = nbr.shape
        n = pos.shape[1]
        flat_nbr = (nbr + (torch.arange(b) * n)[:, None, None]).reshape(b * s, k)
        rows = centre_valid.reshape(-1).nonzero().squeeze(1)
        got = fused_pointnet_eval(self.local_nn, x, pos, centres.reshape(b * s, 3), flat_nbr, rows)
        if got is None:
            return None
        if len(rows) == b * s:
            return got.reshape(b, s, -1)
        out = got.new_zeros(b * s, got.shape[-1])
        out[rows] = got
        return out.reshape(b, s, -1)

    def _blocked_inference(self, feats, pos, centres, nbr, centre_valid, split, bias):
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
        if not self.nn.training and not torch.is_grad_enabled():
            # the whole cloud as one neighbourhood of a centre at the origin (rel = pos); padding
            # rows repeat the cloud's first point, which leaves the max unchanged
            b, n = valid.shape
            counts = valid.sum(1)
            nbr = torch.minimum(torch.arange(n)[None], counts[:, None] - 1) + (torch.arange(b) * n)[:, None]
            got = fused_pointnet_eval(self.nn, x, pos, pos.new_zeros(b, 3), nbr, torch.arange(b))
            if got is not None:
                return got[:, None]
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
        h = h.expand(-1, valid.shape[1], -1) if idx is None else interpolate(h, idx, weights)
        if self.skip and x_skip is not None:
            h = h + nn.functional.linear(x_skip.to(nn_.compute_dtype), w_skip)
        return nn_(h, valid, first_normalized=True)
