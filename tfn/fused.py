"""Fast paths of the PointNet++ modules: the same functions as tfn.modules through tfn.native kernels.

tfn.modules is the reference (what the network computes, in PyTorch ops); where a native kernel
applies, its modules hand the work to one function here, which returns None when it does not
apply (another device or dtype, sizes the kernels do not cover, the kernel family switched off or
not built), and the module then runs its PyTorch code:

- `pointnet_conv`: a PointNetConv layer. In eval under no_grad the whole layer per neighbourhood
  in one native pass (`tfn.native.pointnet_max`); in training the first Linear from its per-point
  part (`_GroupedFirstLayer`), the hidden layers, and the last Linear fused with the max.
- `global_sa`: the eval GlobalSAModule, the whole cloud as one neighbourhood of the same pass.
- `linear_max_over_neighbours`, `max_over_neighbours`: max over K of a (linear) layer, with a
  backward that never materialises the (M, K, C) mask products.
- `batch_norm_relu_train`: training BatchNorm + ReLU in two passes each way.
- `bn_relu_linear_max`: the last hidden BatchNorm + ReLU of a training PointNet layer inside its
  fused last Linear + max (float32), forward and backward.
- `dropout`: training dropout from torch.rand.

Shapes follow tfn.modules: B clouds, N points, S centres, K neighbours, C channels; positions in
metres, world frame. Each autograd Function's gradient is that of the PyTorch ops it replaces.
"""
from __future__ import annotations

import weakref

import torch
from torch import nn

from . import native


# --- max over neighbours ----------------------------------------------------------------------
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
        # ties per (row, channel), K <= 255: the bool mask viewed as uint8 and summed in uint8,
        # which avoids a full-size int conversion of the mask
        count = mask.view(torch.uint8).sum(-2, keepdim=True, dtype=torch.uint8)
        return torch.where(mask, (grad.unsqueeze(-2) / count).to(x.dtype), 0)


def max_over_neighbours(x: torch.Tensor) -> torch.Tensor:
    """(..., K, C) -> (..., C)."""
    if not x.requires_grad:
        return x.amax(dim=-2)
    return _MaxOverNeighbours.apply(x)


def _native_max_ok(x: torch.Tensor) -> bool:
    return (x.device.type == "cpu" and x.is_contiguous() and x.shape[-2] <= 255
            and x.shape[-1] <= native.MAX_OVER_K_CHANNELS
            and str(x.dtype).split(".")[-1] in native.MAX_OVER_K_DTYPES and native.available("linear_max"))


class _LinearMaxOverNeighbours(torch.autograd.Function):
    """y = max over dim -2 of (x @ w.T), x (M, K, C_in), w (C_out, C_in), with max(dim)'s
    pick-one gradient, never materialising the (M, K, C_out) product: the forward multiplies
    blocks of neighbourhoods that stay in the cache and keeps only maxima and a uint8 argmax (one
    C pass); the backward (tfn.native) sends each channel's gradient through its argmax row only,
    C_out * C_in multiply-adds per neighbourhood instead of K times that in two dense products and
    an amax-mask backward. The same function and gradient as `x @ w.T` then max(dim) (float32
    accumulation)."""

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


class _BatchNormReLULinearMax(torch.autograd.Function):
    """max over K of relu(batch_norm(z)) @ w.T in training mode, z (M, K, C_in) float32 (batch
    statistics over its M * K rows), w (C_out, C_in): the BatchNorm + ReLU is formed per
    neighbourhood inside the fused last Linear + max and never stored, and the backward goes from
    the (M, C_out) gradient straight to dL/dz (tfn.native.bn_relu_linear_max_backward), so the
    (M, K, C_in) activation and its gradient never reach memory. The same function and gradients
    as batch_norm_relu_train then linear_max_over_neighbours, up to float rounding. Returns (y,
    batch mean, biased batch variance); the caller updates the running statistics."""

    @staticmethod
    def forward(ctx, z, weight, bias, w, eps):
        threads = torch.get_num_threads()
        m, k, c = z.shape
        _, mean, var, a, b = native.bn_relu_forward(z.view(m * k, c), weight, bias, eps, threads, apply=False)
        y, arg = native.linear_max(z, native.panels16(w), threads, a, b)
        ctx.save_for_backward(z, weight, w, arg, mean.float(), (var + eps).rsqrt().float(), a, b)
        ctx.threads = threads
        ctx.mark_non_differentiable(mean, var)
        return y, mean, var

    @staticmethod
    def backward(ctx, grad, _grad_mean, _grad_var):
        z, weight, w, arg, mean, invstd, a, b = ctx.saved_tensors
        dz, dgamma, dbeta, dw = native.bn_relu_linear_max_backward(
            grad.float(), arg, z, w.float(), weight.float(), mean, invstd, a, b, ctx.threads)
        return dz, dgamma.to(weight.dtype), dbeta.to(weight.dtype), dw.to(w.dtype), None


def bn_relu_linear_max(z: torch.Tensor, bn: nn.BatchNorm1d, w: torch.Tensor) -> torch.Tensor | None:
    """Training (M, K, C_in), BatchNorm1d(C_in), (C_out, C_in) -> (M, C_out): max over K of
    relu(bn(z)) @ w.T, updating bn's running statistics; None where the fused kernels do not apply
    (not float32 on the CPU, C_out not a multiple of 16, K outside 1..255, a kernel family off)."""
    m, k, c = z.shape
    if not (z.device.type == "cpu" and z.dtype == torch.float32 and w.dtype == torch.float32
            and w.shape[0] % 16 == 0 and 1 <= k <= 255 and m * k > 1 and _fusable_norm(bn)
            and native.available("linear_max")):
        return None
    y, mean, var = _BatchNormReLULinearMax.apply(z.contiguous(), bn.weight, bn.bias, w, bn.eps)
    _update_running_stats(bn, mean, var, m * k)
    bn.num_batches_tracked.add_(1)
    return y


# --- training BatchNorm + ReLU, dropout -------------------------------------------------------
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
             and x.dtype in (torch.float32, torch.bfloat16) and _fusable_norm(bn))
    if not fused:
        x = nn.functional.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias, True,
                                     bn.momentum, bn.eps)
        return torch.relu_(x)
    y, mean, var = _BatchNormReLU.apply(x, bn.weight, bn.bias, bn.eps)
    _update_running_stats(bn, mean, var, x.shape[0])
    return y


def _fusable_norm(bn) -> bool:
    return (isinstance(bn, nn.BatchNorm1d) and bn.affine and bn.track_running_stats and bn.momentum is not None
            and native.available("bn_relu"))


def _update_running_stats(bn: nn.BatchNorm1d, mean, var, rows: int) -> None:
    """bn's running statistics after a training batch of `rows` rows with batch `mean` and biased
    `var`, as nn.BatchNorm1d updates them (momentum; the unbiased variance)."""
    with torch.no_grad():
        bn.running_mean.mul_(1 - bn.momentum).add_(mean.to(bn.running_mean.dtype), alpha=bn.momentum)
        bn.running_var.mul_(1 - bn.momentum).add_((var * (rows / (rows - 1))).to(bn.running_var.dtype),
                                                  alpha=bn.momentum)


def dropout(x: torch.Tensor, p: float) -> torch.Tensor:
    """Training-mode dropout: zero each element with probability p, scale the rest by 1 / (1 - p).
    The same distribution as nn.functional.dropout; its keep mask comes from torch.rand (the global
    torch generator) compared with p, which is faster on the CPU than bernoulli_."""
    if not 0 <= p < 1:
        raise ValueError(f"dropout probability must be in [0, 1), got {p}")
    keep = torch.rand(x.shape, device=x.device) >= p
    return x * keep.to(x.dtype).mul_(1.0 / (1.0 - p))


# --- PointNet layer: training -----------------------------------------------------------------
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


def _flat_neighbours(nbr: torch.Tensor, n: int):
    """nbr (B, S, K) into each cloud's N points -> (B * S, K) into the B * N points of the batch."""
    b, s, k = nbr.shape
    return (nbr + (torch.arange(b) * n)[:, None, None]).reshape(b * s, k)


def _scatter_rows(y: torch.Tensor, rows: torch.Tensor, b: int, s: int) -> torch.Tensor:
    """Outputs y (R, C) of the centre rows `rows` of B * S -> (B, S, C), zero on the others."""
    if len(rows) == b * s:
        return y.reshape(b, s, -1)
    out = y.new_zeros(b * s, y.shape[-1])
    out[rows] = y
    return out.reshape(b, s, -1)


def _pointnet_conv_train(mlp, x, pos, centres, nbr, centre_valid):
    """The training (or grad-enabled) PointNetConv: the first layer from its per-point part
    (_GroupedFirstLayer), the hidden layers, and the fused last Linear + max."""
    dt = mlp.compute_dtype
    b, n = pos.shape[:2]
    s = nbr.shape[1]
    w1 = mlp.lins[0].weight
    c = 0 if x is None else x.shape[-1]
    if c:
        p = nn.functional.linear(x.reshape(b * n, c).to(dt), w1[:, :c].to(dt)).float()
    else:
        p = w1.new_zeros(b * n, w1.shape[0])
    if mlp.norms is None:                    # with BatchNorm the first bias cancels (MLP)
        p = p + mlp.lins[0].bias.float()
    rows = centre_valid.reshape(-1).nonzero().squeeze(1)
    z = _GroupedFirstLayer.apply(p, w1[:, c:].float(), pos.reshape(b * n, 3).float().contiguous(),
                                 centres.reshape(b * s, 3).float().contiguous(),
                                 _flat_neighbours(nbr, n).contiguous(), rows, dt)
    w_last, y = mlp.lins[-1].weight.to(dt), None
    if mlp.training and mlp.norms is not None and mlp.dropout == 0 and len(mlp.lins) > 1:
        # the last hidden BatchNorm + ReLU (batch statistics) fused with the last Linear + max
        zl = mlp(z, first_applied=True, skip_last=True, before_last_norm=True)   # (M, K, C_hidden)
        y = bn_relu_linear_max(zl, mlp.norms[-1], w_last)
        if y is None:
            h = batch_norm_relu_train(zl.reshape(-1, zl.shape[-1]), mlp.norms[-1]).reshape(zl.shape)
            mlp.norms[-1].num_batches_tracked.add_(1)
            y = linear_max_over_neighbours(h, w_last)
    else:
        y = linear_max_over_neighbours(mlp(z, first_applied=True, skip_last=True), w_last)  # (M, C_out)
    return _scatter_rows(y + mlp.lins[-1].bias.to(dt), rows, b, s)


# --- PointNet layer: eval in one pass per neighbourhood ---------------------------------------
_PACKED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
"""MLP -> (its folded eval layers, dtype, packed weights): see _eval_weights."""


def _eval_weights(mlp, dtype: torch.dtype):
    """Eval weights of a 3-layer MLP for the fused kernels (tfn.native.pointnet_max):
    (W1x, b1, R, W2, b2, W3, b3) with BatchNorm folded, float32 except W2, W3, packed for the
    kernel of `dtype` (bf16 VNNI pairs or float32 panels); R = the first layer's columns for the
    3 relative coordinates. Cached until the folded layers change (MLP.eval_layers)."""
    layers = mlp.eval_layers(torch.float32)
    cached = _PACKED.get(mlp)
    if cached is not None and cached[0] is layers and cached[1] == dtype:
        return cached[2]
    (w1, b1, _), (w2, b2, _), (w3, b3, _) = layers
    c = w1.shape[1] - 3
    pack = native.vnni_pairs if dtype == torch.bfloat16 else native.panels16
    packed = (w1[:, :c].contiguous(), torch.zeros(w1.shape[0]) if b1 is None else b1.contiguous(),
              w1[:, c:].t().contiguous(), pack(w2),
              torch.zeros(w2.shape[0]) if b2 is None else b2.contiguous(), pack(w3), b3.contiguous())
    _PACKED[mlp] = (layers, dtype, packed)
    return packed


def _pointnet_eval(mlp, x, pos, centres, nbr, rows):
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
    w1x, b1, r1, w2, b2, w3, b3 = _eval_weights(mlp, dtype)
    b, n = pos.shape[:2]
    p1 = b1.expand(b * n, c1) if x is None else nn.functional.linear(x.reshape(b * n, -1).float(), w1x, b1)
    return native.pointnet_max(rows, nbr.contiguous(), pos.reshape(b * n, 3).float().contiguous(),
                               centres.float().contiguous(), p1.contiguous(), r1, w2, b2, w3, b3,
                               torch.get_num_threads())


def pointnet_conv(conv, x, pos, centres, nbr, centre_valid):
    """PointNetConv `conv`'s forward (its arguments and result) through the native kernels, or
    None where they do not apply: in eval under no_grad the one-pass layer; in training (or with
    autograd on) on the CPU the grouped first layer, hidden layers and fused last Linear + max."""
    mlp = conv.local_nn
    if not mlp.training and not torch.is_grad_enabled():
        b, s, _ = nbr.shape
        rows = centre_valid.reshape(-1).nonzero().squeeze(1)
        got = _pointnet_eval(mlp, x, pos, centres.reshape(b * s, 3), _flat_neighbours(nbr, pos.shape[1]), rows)
        return None if got is None else _scatter_rows(got, rows, b, s)
    if pos.device.type == "cpu" and native.available("grouped_first_layer"):
        return _pointnet_conv_train(mlp, x, pos, centres, nbr, centre_valid)
    return None


def global_sa(mlp, x, pos, valid):
    """The eval GlobalSAModule (max over each cloud's real points of mlp([x, pos])) in one native
    pass: the whole cloud as one neighbourhood of a centre at the origin (rel = pos), padding rows
    repeating the cloud's first point (which leaves the max unchanged) -> (B, 1, C_out), or None
    where the kernel does not apply (training, autograd on, sizes, device)."""
    if mlp.training or torch.is_grad_enabled():
        return None
    b, n = valid.shape
    counts = valid.sum(1)
    nbr = torch.minimum(torch.arange(n)[None], counts[:, None] - 1) + (torch.arange(b) * n)[:, None]
    got = _pointnet_eval(mlp, x, pos, pos.new_zeros(b, 3), nbr, torch.arange(b))
    return None if got is None else got[:, None]
