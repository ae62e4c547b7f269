"""The weighted Procrustes layer: accuracy, gradients, degenerate input."""
import numpy as np
import pytest
import torch

torch.set_num_threads(1)   # small tensors; and on a busy 2-vCPU machine a spinning 2nd thread slows every op
from scipy.spatial.transform import Rotation

from tfn.geometry import motion_to_action, action_to_motion, so3_exp, so3_log
from tfn.svd import special_polar, weighted_procrustes


def _random_case(seed, b=6, n=40, noise=0.0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(b, n, 3, generator=g, dtype=dtype)
    rot = torch.tensor(Rotation.random(b, random_state=seed).as_matrix(), dtype=dtype)
    t = torch.randn(b, 3, generator=g, dtype=dtype)
    q = p @ rot.transpose(1, 2) + t[:, None] + noise * torch.randn(b, n, 3, generator=g, dtype=dtype)
    w = torch.rand(b, n, generator=g, dtype=dtype)
    return p, q, w, rot, t


def test_matches_scipy_align_vectors_float64():
    """Noisy weighted fit vs scipy: both solve the same least squares exactly, so 1e-9 (float64 round-off)."""
    p, q, w, _, _ = _random_case(0, noise=0.05)
    rot, t, deg = weighted_procrustes(p, q, w)
    assert not deg.any()
    for i in range(len(p)):
        wi = w[i].numpy()
        cp = (wi[:, None] * p[i].numpy()).sum(0) / wi.sum()
        cq = (wi[:, None] * q[i].numpy()).sum(0) / wi.sum()
        ref, _ = Rotation.align_vectors(q[i].numpy() - cq, p[i].numpy() - cp, weights=wi)
        np.testing.assert_allclose(rot[i].numpy(), ref.as_matrix(), atol=1e-9)
        np.testing.assert_allclose(t[i].numpy(), cq - ref.as_matrix() @ cp, atol=1e-9)


def test_exact_recovery_float32_and_proper_rotation():
    """Noise-free float32 input: float32 centring/covariance limits accuracy to ~1e-5."""
    p, q, w, rot_gt, t_gt = _random_case(1, dtype=torch.float32)
    rot, t, _ = weighted_procrustes(p, q, w)
    assert rot.dtype == torch.float32
    torch.testing.assert_close(rot, rot_gt, atol=1e-5, rtol=0)
    torch.testing.assert_close(t, t_gt, atol=1e-5, rtol=0)
    # a mirrored target: the best proper rotation, det +1 (reflection corrected)
    mirrored = q * torch.tensor([1.0, 1.0, -1.0])
    rot_m, _, _ = weighted_procrustes(p, mirrored, w)
    torch.testing.assert_close(torch.linalg.det(rot_m), torch.ones(len(p)), atol=1e-5, rtol=0)


def test_mask_excludes_points():
    """Points with weight 0 (non-tool, padding) do not change the result (they hold garbage here)."""
    p, q, w, rot_gt, t_gt = _random_case(2)
    w[:, 20:] = 0
    q[:, 20:] = 1e3 * torch.randn_like(q[:, 20:])
    rot, t, _ = weighted_procrustes(p, q, w)
    torch.testing.assert_close(rot, rot_gt, atol=1e-9, rtol=0)


def test_gradcheck_double():
    p, q, w, _, _ = _random_case(3, b=3, n=8, noise=0.1)
    q.requires_grad_(True)
    w.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q, w: weighted_procrustes(p, q, w)[:2], (q, w))
    h = torch.randn(4, 3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(special_polar, (h,))


def test_gradcheck_repeated_singular_values():
    """H with s = (2, 1, 1) and s = (1, 1, 1) (zero flow on a symmetric tool): torch.linalg.svd's
    backward gives inf/nan there; the polar-factor backward is finite and correct."""
    u = torch.tensor(Rotation.random(2, random_state=4).as_matrix())
    h = u @ torch.diag_embed(torch.tensor([[2.0, 1.0, 1.0], [1.0, 1.0, 1.0]], dtype=torch.float64)) @ u[[1, 0]]
    h.requires_grad_(True)
    assert torch.autograd.gradcheck(special_polar, (h,))
    cube = torch.tensor([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=torch.float32)[None]
    flow = torch.zeros_like(cube, requires_grad=True)
    rot, t, deg = weighted_procrustes(cube, cube + flow, torch.ones(1, 8))
    (rot.sum() + t.sum()).backward()
    assert not deg.any() and torch.isfinite(flow.grad).all()
    torch.testing.assert_close(rot[0], torch.eye(3))


@pytest.mark.parametrize("case", ["empty", "one", "two", "collinear"])
def test_degenerate_inputs_defined_and_flagged(case):
    """Degenerate clouds: R = I, t = the mean flow (0 if empty), flagged; values and grads finite."""
    pts = torch.randn(1, 10, 3)
    w = torch.zeros(1, 10)
    if case == "one":
        w[0, 3] = 1
    elif case == "two":
        w[0, :2] = 1
    elif case == "collinear":
        pts = torch.linspace(0, 1, 10)[None, :, None] * torch.tensor([1.0, 2.0, 3.0])
        w[:] = 1
    flow = (0.01 * torch.randn(1, 10, 3)).requires_grad_(True)
    rot, t, deg = weighted_procrustes(pts, pts + flow, w)
    assert deg.all()
    torch.testing.assert_close(rot[0], torch.eye(3))
    expected = torch.zeros(3) if case == "empty" else (flow[0] * w[0, :, None]).sum(0) / w.sum()
    torch.testing.assert_close(t[0], expected.detach(), atol=1e-6, rtol=0)
    (rot.sum() + t.sum()).backward()
    assert torch.isfinite(flow.grad).all()


@pytest.mark.parametrize("points_shape, weights_shape, match", [((2, 5, 2), (2, 5), "B, N, 3"),
                                                               ((2, 5, 3), (2, 4), "weights")])
def test_shape_errors(points_shape, weights_shape, match):
    with pytest.raises(ValueError, match=match):
        weighted_procrustes(torch.zeros(points_shape), torch.zeros(points_shape), torch.ones(weights_shape))


def test_action_conversions_round_trip():
    """exp/log vs scipy, and about-pivot <-> about-origin round trip, in float64 (1e-12)."""
    rv = torch.tensor(Rotation.random(50, random_state=5).as_rotvec())
    rv[:5] *= 1e-7                                            # tiny per-step rotations
    rv[5:8] = rv[5:8] / rv[5:8].norm(dim=1, keepdim=True) * (np.pi - 1e-4)   # near half turns
    torch.testing.assert_close(so3_exp(rv), torch.tensor(Rotation.from_rotvec(rv.numpy()).as_matrix()),
                               atol=1e-12, rtol=0)
    torch.testing.assert_close(so3_log(so3_exp(rv)), rv, atol=1e-8, rtol=0)
    action = torch.cat([torch.randn(50, 3, dtype=torch.float64) * 1e-3, rv], 1)
    pivot = torch.randn(50, 3, dtype=torch.float64)
    rot, t0 = action_to_motion(action, pivot)
    torch.testing.assert_close(motion_to_action(rot, t0, pivot), action, atol=1e-8, rtol=0)
    # the convention: q -> exp(r)(q - pivot) + pivot + t
    q = torch.randn(50, 3, dtype=torch.float64)
    want = (so3_exp(rv) @ (q - pivot)[..., None]).squeeze(-1) + pivot + action[:, :3]
    torch.testing.assert_close((rot @ q[..., None]).squeeze(-1) + t0, want, atol=1e-12, rtol=0)


@pytest.mark.parametrize("angle", [0.0, 1e-5, 1e-3, 0.5])
def test_so3_log_has_a_finite_gradient_down_to_the_identity(angle):
    """The rotation vector of a near-identity rotation and its gradient are finite and right
    (the MSE-after-SVD loss differentiates through it at the tiny per-step rotations)."""
    from tfn.geometry import so3_exp, so3_log
    rv = torch.tensor([0.0, 0.0, angle], dtype=torch.float64)
    rot = so3_exp(rv).clone().requires_grad_()
    out = so3_log(rot)
    torch.testing.assert_close(out.detach(), rv, atol=1e-9, rtol=1e-6)
    out.sum().backward()
    assert torch.isfinite(rot.grad).all()
    # d rz / d R[1, 0] is about 1/2 near the identity (vee / 2)
    assert abs(float(rot.grad[1, 0]) - 0.5) < 0.05
