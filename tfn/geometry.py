"""Rigid-motion helpers in the action convention of docs/interfaces.md (torch, batched).

An action is the per-inner-step SE(3) delta about the tool pivot, world frame:
`[dx, dy, dz, rx, ry, rz]` (metres, rotation vector in radians). A point q moves to
`exp(r) (q - pivot) + pivot + t`. The same motion written "about the origin" is `q -> R q + t0`
with `R = exp(r)` and `t0 = pivot + t - R pivot`. All functions take leading batch dimensions.
"""
from __future__ import annotations

import torch


def skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(v.shape[:-1] + (3, 3))


def so3_exp(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues: rotation vectors (..., 3) -> rotation matrices (..., 3, 3); exact near 0."""
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)[..., None]
    theta = theta2.clamp_min(1e-30).sqrt()
    small = theta2 < 1e-8
    # Taylor series below |theta| = 1e-4 (the closed forms lose all digits there)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-30))
    k = skew(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def so3_log(rot: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3), angle in [0, pi].

    Uses the antisymmetric part away from pi and the symmetric part near pi, so it is accurate
    for the tiny per-step rotations of the tasks and for half turns alike.
    """
    cos = ((rot.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    # small angles (1 - cos < 1e-7: cos == 1 in float32) take the series theta / (2 sin theta) =
    # 1/2 + theta^2 / 12 ~ 1/2 + (1 - cos) / 6 without acos, whose derivative is infinite at 1; the
    # other branch gets a harmless cos there, so no inf * 0 reaches the gradient
    small = (1 - cos) < 1e-7
    theta = torch.where(small, torch.zeros_like(cos), torch.acos(torch.where(small, torch.zeros_like(cos), cos)))
    vee = torch.stack([rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0],
                       rot[..., 1, 0] - rot[..., 0, 1]], -1)
    sin = torch.sin(theta)
    factor = torch.where(small, 0.5 + (1 - cos) / 6, theta / (2 * sin.clamp_min(1e-30)))
    rv = vee * factor[..., None]
    # near pi: axis from the largest column of a a^T (sign from the antisymmetric part)
    near_pi = theta > 3.0
    if bool(near_pi.any()):
        eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
        # (R + R^T) / 2 = cos I + (1 - cos) a a^T
        sym = ((rot + rot.transpose(-1, -2)) / 2 - cos[..., None, None] * eye) / (1 - cos).clamp_min(1e-12)[..., None, None]
        diag = sym.diagonal(dim1=-2, dim2=-1)
        col = diag.argmax(-1)
        axis = torch.gather(sym, -1, col[..., None, None].expand(sym.shape[:-1] + (1,))).squeeze(-1)
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        sign = torch.where((axis * vee).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(rot.dtype)
        rv = torch.where(near_pi[..., None], axis * sign * theta[..., None], rv)
    return rv


def action_to_motion(action: torch.Tensor, pivot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Action (..., 6) about `pivot` (..., 3) -> (R (..., 3, 3), t0 (..., 3)) with q -> R q + t0."""
    rot = so3_exp(action[..., 3:])
    t0 = pivot + action[..., :3] - (rot @ pivot[..., None]).squeeze(-1)
    return rot, t0


def motion_to_action(rot: torch.Tensor, t0: torch.Tensor, pivot: torch.Tensor) -> torch.Tensor:
    """(R, t0) of q -> R q + t0 re-expressed about `pivot`: the 6-vector action (..., 6)."""
    t = (rot @ pivot[..., None]).squeeze(-1) + t0 - pivot
    return torch.cat([t, so3_log(rot)], -1)


def apply_motion(rot: torch.Tensor, t0: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """points (..., N, 3) -> R p + t0 (..., N, 3)."""
    return points @ rot.transpose(-1, -2) + t0[..., None, :]
