"""Differentiable weighted Procrustes (Kabsch) layer: the rigid motion that best explains a flow.

Given points P (B, N, 3), their moved copies Q = P + F (B, N, 3) and weights w (B, N) >= 0 (the
tool mask), it returns R (B, 3, 3) in SO(3) and t (B, 3) minimising sum_i w_i ||R p_i + t - q_i||^2,
in the frame and units of P (world frame, metres in ToolFlowNet). No parameters.

The rotation is the special polar factor of the weighted cross-covariance H = sum w (p - cp)(q - cq)^T
(transposed), reflection-corrected by the sign of det. Its backward (class `_SpecialPolar`) is the
closed-form derivative of the polar factor, which divides by sums s_k + s_l of singular values only
(as in RoMa) and is therefore finite when singular values repeat (zero flow on a symmetric tool);
the sums are floored at a small fraction of the largest singular value.

Degenerate input has a defined result and a flag instead of NaN:
- fewer than `min_points` points with positive weight (an empty mask, one point): R = I, t = mean
  flow of the weighted points (0 if there are none);
- collinear points (second singular value tiny vs. the first): the rotation about the line is not
  determined, R = I and t = mean flow.
The SVD runs in float64 whatever the input dtype and outside autocast.
"""
from __future__ import annotations

import torch


class _SpecialPolar(torch.autograd.Function):
    """H (B, 3, 3) -> Omega = U diag(1, 1, d) V^T, d = sign det(U V^T), the nearest rotation to H."""

    @staticmethod
    def forward(ctx, h: torch.Tensor) -> torch.Tensor:
        u, s, vh = torch.linalg.svd(h)
        d = torch.sign(torch.linalg.det(u @ vh))
        d = torch.where(d == 0, torch.ones_like(d), d)
        u = torch.cat([u[..., :2], u[..., 2:] * d[..., None, None]], -1)      # U~ = U diag(1,1,d)
        s = torch.cat([s[..., :2], s[..., 2:] * d[..., None]], -1)            # S~ = S diag(1,1,d)
        omega = u @ vh
        ctx.save_for_backward(u, s, vh)
        return omega

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        u, s, vh = ctx.saved_tensors
        v = vh.transpose(-1, -2)
        g = u.transpose(-1, -2) @ grad @ v                                     # Gamma~ = U~^T Gamma V
        denom = s[..., :, None] + s[..., None, :]                              # s~_k + s~_l >= 0
        floor = (s[..., :1].abs() * 1e-9).clamp_min(1e-30)[..., None]
        y = (g - g.transpose(-1, -2)) / torch.maximum(denom, floor)
        return u @ y @ vh


def special_polar(h: torch.Tensor) -> torch.Tensor:
    """The rotation nearest to each 3x3 matrix h (B, 3, 3) (Frobenius), with a stable backward."""
    return _SpecialPolar.apply(h)


def weighted_procrustes(points: torch.Tensor, moved: torch.Tensor, weights: torch.Tensor,
                        min_points: int = 3, collinear_tol: float = 1e-6):
    """Best rigid motion moving `points` onto `moved`.

    Args:
        points: (B, N, 3) source points.
        moved: (B, N, 3) target points (points + flow), same frame and units.
        weights: (B, N) non-negative weights; 0 excludes a point (tool mask, padding).
        min_points: fewer points with positive weight than this is degenerate.
        collinear_tol: s2 / s1 of the source covariance below this is degenerate (a line).

    Returns:
        rot (B, 3, 3), trans (B, 3) with moved ~ rot @ p + trans, and degenerate (B,) bool.
        Outputs are in the dtype of `points`.
    """
    if points.shape != moved.shape or points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points and moved must both be (B, N, 3), got {tuple(points.shape)} "
                         f"and {tuple(moved.shape)}")
    if weights.shape != points.shape[:2]:
        raise ValueError(f"weights must be (B, N) = {tuple(points.shape[:2])}, got {tuple(weights.shape)}")
    out_dtype = points.dtype
    with torch.autocast(device_type=points.device.type, enabled=False):
        p = points.double()
        q = moved.double()
        w = weights.double().clamp_min(0)
        w_sum = w.sum(1)
        w_safe = w_sum.clamp_min(1e-30)[:, None]
        cp = (w[..., None] * p).sum(1) / w_safe
        cq = (w[..., None] * q).sum(1) / w_safe
        pc = p - cp[:, None]
        qc = q - cq[:, None]
        cov_pq = (w[..., None] * pc).transpose(1, 2) @ qc / w_safe[..., None]    # (B,3,3) sum w p q^T
        with torch.no_grad():
            count = (w > 0).sum(1)
            spread = torch.linalg.svdvals((w[..., None] * pc).transpose(1, 2) @ pc / w_safe[..., None])
            degenerate = (count < min_points) | (spread[:, 1] <= collinear_tol * spread[:, 0]) | \
                         (spread[:, 0] <= 1e-30)
        rot = special_polar(cov_pq.transpose(1, 2))                                # R = V D U^T
        eye = torch.eye(3, dtype=rot.dtype, device=rot.device).expand_as(rot)
        rot = torch.where(degenerate[:, None, None], eye, rot)
        trans = cq - (rot @ cp[..., None]).squeeze(-1)
    return rot.to(out_dtype), trans.to(out_dtype), degenerate
