"""PointNet++ parts and networks: sizes, module tree, padding, per-cloud sampling, no-skip ablation."""
import contextlib

import numpy as np
import pytest
import torch

torch.set_num_threads(1)   # small tensors; and on a busy 2-vCPU machine a spinning 2nd thread slows every op

from tfn.networks import (Hierarchy, PointNet2Classification, PointNet2Segmentation, build_plan,
                          collate_plans, count_parameters)
from tfn.pointops import ball_query, farthest_point_sample, knn_weights

PAPER_TREE = """\
  (sa1_module): SAModule(
    (conv): PointNetConv(local_nn=MLP(5, 64, 64, 128), global_nn=None)
  )
  (sa2_module): SAModule(
    (conv): PointNetConv(local_nn=MLP(131, 128, 128, 256), global_nn=None)
  )
  (sa3_module): GlobalSAModule(
    (nn): MLP(259, 256, 512, 1024)
  )
  (fp3_module): FPModule(
    (nn): MLP(1280, 256, 256)
  )
  (fp2_module): FPModule(
    (nn): MLP(384, 256, 128)
  )
  (fp1_module): FPModule(
    (nn): MLP(130, 128, 128, 128)
  )
  (mlp): MLP(128, 128, 128, 3)"""

SMALL = Hierarchy(neighbors1=16, neighbors2=16)


def _native_if(use: bool, *kernels):
    """The named native kernel families on (use) or switched off for the block."""
    from tfn import native

    return contextlib.nullcontext() if use else native.disabled(*kernels)


def _clouds(sizes, c=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    n = max(sizes)
    pos = torch.rand(len(sizes), n, 3, generator=g) * 0.5
    cls = torch.randint(0, c, (len(sizes), n), generator=g)
    return pos, torch.nn.functional.one_hot(cls, c).float(), torch.tensor(sizes)


def test_module_tree_and_parameter_count():
    net = PointNet2Segmentation(in_features=2)
    assert PAPER_TREE in repr(net)
    assert 1.35e6 < count_parameters(net) < 1.45e6            # paper: "approximately 1.4M"
    cls_net = PointNet2Classification(in_features=2, out_channels=6)
    assert 1.35e6 < count_parameters(cls_net) < 1.5e6         # paper: "almost the same number"
    assert "MLP(1024, 512, 256, 6)" in repr(cls_net)


def test_output_shapes():
    pos, x, counts = _clouds([100, 70], c=3)
    seg = PointNet2Segmentation(3, hierarchy=SMALL).eval()
    cls = PointNet2Classification(3, hierarchy=SMALL).eval()
    with torch.no_grad():
        assert seg(pos, x, counts).shape == (2, 100, 3)
        assert cls(pos, x, counts).shape == (2, 6)


@pytest.mark.parametrize("bad, match", [("features", "input channels"), ("pos", "pos must be"),
                                        ("counts", "counts")])
def test_bad_network_input_raises(bad, match):
    pos, x, counts = _clouds([100, 70], c=3)
    if bad == "features":
        x = x[..., :2]
    elif bad == "pos":
        pos = pos[..., :2]
    else:
        counts = torch.tensor([101, 5])
    seg = PointNet2Segmentation(3, hierarchy=SMALL).eval()
    with torch.no_grad(), pytest.raises(ValueError, match=match):
        seg(pos, x, counts)


def _fps_reference(pts, m):
    idx = [0]
    d = np.full(len(pts), np.inf)
    for _ in range(m - 1):
        d = np.minimum(d, ((pts - pts[idx[-1]]) ** 2).sum(1))
        idx.append(int(d.argmax()))
    return idx


def test_sampling_and_neighbours_per_cloud_never_touch_padding():
    pos, _, counts = _clouds([50, 31, 8])
    pos[1, 31:] = 1e6                                         # padding far away: must never be picked
    pos[2, 8:] = 0.25
    idx, s = farthest_point_sample(pos, counts, 0.5)
    assert s.tolist() == [25, 16, 4]                          # ceil(ratio * n) per cloud, as PyG
    for b, n in enumerate(counts.tolist()):
        assert idx[b, :s[b]].tolist() == _fps_reference(pos[b, :n].numpy().astype(np.float64), int(s[b]))
        assert int(idx[b].max()) < n
    centres = torch.stack([pos[b, idx[b]] for b in range(3)])
    nbr = ball_query(pos, counts, centres, s, radius=0.2, k=6)
    for b, n in enumerate(counts.tolist()):
        p = pos[b, :n]
        for i in range(int(s[b])):
            d = (p - centres[b, i]).norm(dim=1)
            inside = set(torch.nonzero(d <= 0.2).flatten().tolist())
            got = set(nbr[b, i].tolist())
            assert got <= inside and len(got) == min(6, len(inside))
            assert int(nbr[b, i, 0]) == int(idx[b, i])      # nearest first: the centre itself
            if len(inside) > 6:                               # the k nearest
                assert max(d[list(got)]) <= sorted(d[list(inside)].tolist())[5] + 1e-7
    kidx, w = knn_weights(centres, s, pos, counts, 3)
    assert int(kidx[2, :8].max()) < 4 and torch.allclose(w[:, :8].sum(-1), torch.ones(3, 8))


def test_first_found_neighbours_are_the_reference_kernels_rule():
    """selection="first" keeps the first k points of the ball in index order (so the set follows
    the point order), "nearest" the k nearest whatever the order; padding is never picked."""
    pos, _, counts = _clouds([60, 40])
    pos[1, 40:] = 0.0                                         # padding inside every ball: never picked
    idx, s = farthest_point_sample(pos, counts, 0.25)
    centres = torch.stack([pos[b, idx[b]] for b in range(2)])
    first = ball_query(pos, counts, centres, s, radius=0.3, k=5, selection="first")
    nearest = ball_query(pos, counts, centres, s, radius=0.3, k=5)
    crowded = 0
    for b, n in enumerate(counts.tolist()):
        for i in range(int(s[b])):
            d = (pos[b, :n] - centres[b, i]).norm(dim=1)
            inside = torch.nonzero(d <= 0.3).flatten().tolist()     # ascending indices
            want = inside[:5] + [inside[0]] * (5 - len(inside[:5]))
            assert first[b, i].tolist() == want
            crowded += len(inside) > 5 and set(want) != set(nearest[b, i].tolist())
    assert crowded > 0                                        # the two rules do differ somewhere
    # reversing the cloud's order: the nearest set maps onto itself, the first-found set does not
    rev = pos[0, :60].flip(0)[None]
    c0 = centres[:1, :1]
    n_fwd = set(ball_query(pos[:1], counts[:1], c0, torch.tensor([1]), 0.3, 5)[0, 0].tolist())
    n_rev = {59 - j for j in ball_query(rev, counts[:1], c0, torch.tensor([1]), 0.3, 5)[0, 0].tolist()}
    assert n_fwd == n_rev
    f_rev = {59 - j for j in ball_query(rev, counts[:1], c0, torch.tensor([1]), 0.3, 5, "first")[0, 0].tolist()}
    inside0 = torch.nonzero((pos[0, :60] - c0[0, 0]).norm(dim=1) <= 0.3).flatten().tolist()
    assert f_rev == set(inside0[-5:])
    with pytest.raises(ValueError, match="neighbour selection must be one of"):
        ball_query(pos, counts, centres, s, radius=0.3, k=5, selection="random")


def test_batched_equals_alone_and_padding_is_ignored():
    """Eval mode: a cloud in a padded batch gives its alone-output; tolerance 1e-5 for the
    different summation order of batched matmuls."""
    torch.manual_seed(0)
    pos, x, counts = _clouds([120, 77, 40], c=2, seed=1)
    pos[1, 77:] = float("nan")                                # padding is never read
    x[1, 77:] = float("nan")
    for net in (PointNet2Segmentation(2, hierarchy=SMALL), PointNet2Classification(2, hierarchy=SMALL)):
        net.eval()
        with torch.no_grad():
            out = net(pos, x, counts)
            assert torch.isfinite(out).all()
            for b, n in enumerate(counts.tolist()):
                alone = net(pos[b:b + 1, :n], x[b:b + 1, :n], counts[b:b + 1])
                got = out[b, :n] if out.ndim == 3 else out[b]
                torch.testing.assert_close(got, alone[0], atol=1e-5, rtol=1e-4)


def test_cached_plan_gives_identical_result():
    """A plan computed per cloud then collated = the plan of the batch: outputs bitwise equal."""
    pos, x, counts = _clouds([90, 60], seed=2)
    net = PointNet2Segmentation(2, hierarchy=SMALL).eval()
    plans = [build_plan(pos[b:b + 1, :n], counts[b:b + 1], SMALL) for b, n in enumerate(counts.tolist())]
    with torch.no_grad():
        a = net(pos, x, counts)
        b = net(pos, x, counts, collate_plans(plans))
    assert torch.equal(a, b)


def test_no_skip_network_gives_every_point_the_same_flow():
    """Without skip connections all points of a cloud share one feature: equal up to float rounding (1e-6)."""
    pos, x, counts = _clouds([80, 50], seed=3)
    net = PointNet2Segmentation(2, hierarchy=SMALL, skip_connections=False).eval()
    assert "MLP(1024, 256, 256)" in repr(net) and "MLP(128, 128, 128, 128)" in repr(net)
    with torch.no_grad():
        out = net(pos, x, counts)
    for b, n in enumerate(counts.tolist()):
        torch.testing.assert_close(out[b, :n], out[b, :1].expand(n, 3), atol=1e-6, rtol=1e-5)
    skip = PointNet2Segmentation(2, hierarchy=SMALL).eval()
    with torch.no_grad():
        assert (skip(pos, x, counts)[0, :80].std(0) > 1e-4).all()


@pytest.mark.parametrize("sizes", [[80], [80, 80], [80, 50]])
def test_no_skip_network_inference_equals_its_reference_path(sizes):
    """The inference path (eval, no grad) of the No Skip network equals the eval-mode path with
    autograd (1e-6: float rounding), with and without padding, and for a single cloud (as a
    rollout asks), where the global feature reaches every point as a broadcast view."""
    pos, x, counts = _clouds(sizes, seed=3)
    net = PointNet2Segmentation(2, hierarchy=SMALL, skip_connections=False).eval()
    with torch.no_grad():
        fast = net(pos, x, counts)
    torch.testing.assert_close(fast, net(pos, x, counts).detach(), atol=1e-6, rtol=1e-5)


def test_training_mode_batchnorm_ignores_padding():
    """Training-mode BatchNorm statistics come from real points only: adding padding rows to a
    batch leaves the output unchanged (1e-5: summation order)."""
    torch.manual_seed(0)
    pos, x, counts = _clouds([64, 64], seed=4)
    net = PointNet2Segmentation(2, hierarchy=SMALL, dropout=0.0).train()
    out = net(pos, x, counts)
    pos_pad = torch.cat([pos, torch.full((2, 30, 3), 5.0)], 1)
    x_pad = torch.cat([x, torch.ones(2, 30, 2)], 1)
    out_pad = net(pos_pad, x_pad, counts)
    torch.testing.assert_close(out_pad[:, :64], out, atol=1e-5, rtol=1e-4)


def test_native_kernels_match_pytorch_reference():
    """The C kernels give the indices of the PyTorch code (random clouds: no distance ties), and
    interpolation weights equal to float32 rounding (1e-6)."""
    from tfn import native
    if native.library() is None:
        pytest.skip("no C compiler: the PyTorch path is the only one")
    pos, x, counts = _clouds([300, 170], seed=5)
    plans = {}
    for use in (True, False):
        with _native_if(use, "pointops"):
            plans[use] = build_plan(pos, counts, Hierarchy(neighbors1=32, neighbors2=16))
    for key, value in plans[True].items():
        if value.is_floating_point():
            torch.testing.assert_close(value, plans[False][key], atol=1e-6, rtol=1e-5)
        else:
            assert torch.equal(value, plans[False][key]), key


def test_max_over_neighbours_gradient_with_repeated_neighbours():
    """Repeated filler neighbours (exact ties) share the gradient: each source point's total equals
    max(dim)'s pick-one gradient."""
    from tfn.fused import max_over_neighbours
    from tfn.pointops import batched_gather
    feats = torch.randn(1, 5, 4, dtype=torch.float64, requires_grad=True)
    nbr = torch.tensor([[[0, 1, 1, 1], [2, 3, 4, 2]]])
    for f in (max_over_neighbours, lambda h: h.max(dim=-2).values):
        feats.grad = None
        f(batched_gather(feats, nbr)).sum().backward()
        if f is max_over_neighbours:
            ours = feats.grad.clone()
    torch.testing.assert_close(ours, feats.grad)


def test_max_over_neighbours_gradcheck():
    """The custom max backward (ties shared) passes gradcheck on tie-free double input."""
    from tfn.fused import max_over_neighbours
    x = torch.randn(2, 3, 5, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(max_over_neighbours, (x,))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_native_max_over_k_matches_torch_max(dtype):
    """The C max kernel gives torch.max(dim)'s values and indices exactly (the first index
    attaining the maximum), NaN included (it propagates), for both compute dtypes."""
    from tfn import native
    if native.library() is None:
        pytest.skip("no C compiler: the PyTorch path is the only one")
    g = torch.Generator().manual_seed(3)
    x = torch.randn(37, 19, 24, generator=g).to(dtype)
    x[:, 11] = x[:, 4]                      # exact ties: the lower index must win
    x[5, 7, 3] = float("nan")
    y, arg = native.max_over_k(x)
    ref = x.max(dim=-2)
    assert bool(y.isnan()[5, 3]) and int(arg[5, 3]) == 7
    torch.testing.assert_close(y, ref.values, rtol=0, atol=0, equal_nan=True)
    assert torch.equal(arg.long(), ref.indices)


@pytest.mark.parametrize("bf16", [False, True])
def test_inference_path_equals_the_autograd_eval_path(bf16):
    """Under no_grad in eval the network groups neighbourhoods in cache-sized blocks, caches
    its BatchNorm-folded weights and folds the feature propagation's first BatchNorm into its
    Linear (bias on the coarse level); that is the same function as eval with autograd on (float32:
    1e-5, rounding of a different summation blocking; bf16: 2e-2 of the output scale), and the
    cache follows a parameter update."""
    from tfn import modules
    torch.manual_seed(0)
    net = PointNet2Segmentation(2, 3, SMALL)
    for m in net.modules():
        if isinstance(m, modules.MLP):
            m.compute_dtype = torch.bfloat16 if bf16 else torch.float32
    pos, x, counts = _clouds([300, 170], seed=2)
    net.train()
    net(pos, x, counts)                        # some non-trivial running statistics
    net.eval()
    old = modules.PointNetConv.INFERENCE_BLOCK_ELEMENTS
    modules.PointNetConv.INFERENCE_BLOCK_ELEMENTS = 100 * 128    # several blocks per cloud
    try:
        for _ in range(2):
            with torch.no_grad():
                fast = net(pos, x, counts)
            reference = net(pos, x, counts).detach()
            tol = 2e-2 * float(reference.abs().max()) if bf16 else 1e-5
            torch.testing.assert_close(fast, reference, atol=tol, rtol=0)
            with torch.no_grad():                # an optimiser-like in-place update
                for p in net.parameters():
                    p.mul_(1.01)
    finally:
        modules.PointNetConv.INFERENCE_BLOCK_ELEMENTS = old


@pytest.mark.parametrize("dtype,cout", [(torch.float32, 40), (torch.float32, 64), (torch.bfloat16, 40),
                                        (torch.bfloat16, 64)])
def test_fused_linear_max_matches_dense_product_then_max(dtype, cout):
    """max_k(x W^T) without the (M, K, C_out) product: the same maxima and the same gradients as
    the dense product followed by max(dim). float32: 1e-5 relative (summation order; with 64
    outputs the register kernel, fused multiply-adds, 13 rows: a padded 6-row tile). bf16 with 40
    outputs (blocked matmuls + C max): equal maxima; with 64 (the register kernel, float32 sums
    rounded once, 13 rows: a padded 4-row tile) against the float32 product: maxima within one bf16
    rounding (2^-8 relative), gradients 1e-2 of the scale (bf16 rounding of the gradients)."""
    from tfn import fused, native
    if native.library() is None:
        pytest.skip("no C compiler: the PyTorch path is the only one")
    g = torch.Generator().manual_seed(4)
    old = fused._LinearMaxOverNeighbours.BLOCK_ELEMENTS
    fused._LinearMaxOverNeighbours.BLOCK_ELEMENTS = 2000     # several forward blocks
    try:
        x = torch.randn(50, 13, 24, generator=g).to(dtype).requires_grad_()
        w = torch.randn(cout, 24, generator=g).to(dtype).requires_grad_()
        grad = torch.randn(50, cout, generator=g).to(dtype)
        y = fused.linear_max_over_neighbours(x, w)
        y.backward(grad)
        gx, gw = x.grad.clone(), w.grad.clone()
        register_kernel = cout == 64 and dtype == torch.bfloat16 and native.linear_max(
            x.detach(), native.vnni_pairs(w), 1) is not None            # this CPU has AVX512-BF16
        if register_kernel:      # its argmax is the float32 sums' one: the reference is float32
            x, w, grad = (t.detach().float().requires_grad_(t.requires_grad) for t in (x, w, grad))
        else:
            x.grad = w.grad = None
        y_ref = torch.nn.functional.linear(x, w).max(dim=-2).values
        y_ref.backward(grad)
    finally:
        fused._LinearMaxOverNeighbours.BLOCK_ELEMENTS = old
    if register_kernel:
        torch.testing.assert_close(y.float(), y_ref.detach(), rtol=2 ** -8, atol=0)
    elif dtype == torch.float32 and cout % 16 == 0:
        torch.testing.assert_close(y, y_ref, rtol=1e-5, atol=1e-5 * float(y_ref.detach().abs().max()))
    else:
        assert torch.equal(y, y_ref)
    rtol = 1e-5 if dtype == torch.float32 else 1e-2
    torch.testing.assert_close(gx.float(), x.grad.float(), rtol=rtol, atol=rtol * float(x.grad.abs().max()))
    torch.testing.assert_close(gw.float(), w.grad.float(), rtol=rtol, atol=rtol * float(w.grad.abs().max()))


def test_native_ball_query_with_distance_ties():
    """On a coarse lattice many distances tie exactly: the C ball query must still return the k
    nearest in the order (distance, index), the nearest first and the others by index, as a float32
    reference computed the same way (differences summed x, y, z) picks them. Exact indices."""
    from tfn import native
    if native.library() is None:
        pytest.skip("no C compiler: the PyTorch path is the only one")
    rng = np.random.default_rng(7)
    for n, k, radius in ((700, 64, 0.25), (300, 20, 0.5), (90, 64, 0.3), (40, 5, 1.0)):
        pts = (rng.integers(0, 6, (n, 3)) * 0.1).astype(np.float32)      # 216 sites: duplicates too
        centres = pts[rng.choice(n, 50)]
        idx, d2 = native.knn(pts, centres, k, radius * radius, index_order=True)
        for q, c in enumerate(centres):
            diff = pts - c
            d = (diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]) + diff[:, 2] * diff[:, 2]
            inside = np.flatnonzero(d <= np.float32(radius * radius))
            chosen = inside[np.lexsort((inside, d[inside]))][:k]            # (distance, index) order
            m = len(chosen)
            assert idx[q, 0] == chosen[0]
            assert idx[q, 1:m].tolist() == sorted(chosen[1:].tolist())
            assert np.array_equal(d2[q, :m], d[idx[q, :m]])
            assert (idx[q, m:] == chosen[0]).all() and np.isinf(d2[q, m:]).all()


def test_native_first_found_ball_query_matches_the_pytorch_rule(monkeypatch):
    """The C kernel's first-found mode and the PyTorch code pick the same indices, ties and
    duplicate points included (the same float32 distances: differences summed x, y, z)."""
    from tfn import native, pointops
    if native.library() is None:
        pytest.skip("no C compiler: the PyTorch path is the only one")
    rng = np.random.default_rng(8)
    for n, k, radius in ((700, 64, 0.25), (300, 20, 0.5), (40, 5, 1.0)):
        pts = torch.from_numpy((rng.integers(0, 6, (n, 3)) * 0.1).astype(np.float32))
        centres = pts[rng.choice(n, 50)]
        native_idx = pointops._first_within(centres, pts, k, radius * radius)
        with monkeypatch.context() as patch:
            patch.setattr(pointops, "_native_ok", lambda t: False)
            torch_idx = pointops._first_within(centres, pts, k, radius * radius)
        assert torch.equal(native_idx, torch_idx)


@pytest.mark.parametrize("n, m, start", [(1500, 450, 0), (1500, 1000, 17), (60, 60, 5)])
def test_native_fps_matches_the_numpy_rule_with_ties(n, m, start):
    """On a lattice (exact distance ties everywhere, duplicate points) the C farthest point
    sampling picks exactly the indices of fluidsim's numpy definition: ties to the lowest index
    (the vectorised argmax included), never a chosen index again, also once every occupied site
    is taken (m = 1000 > 729 sites) and up to m = n."""
    from fluidsim.pointcloud import farthest_point_indices
    from tfn import native
    if native.library() is None:
        pytest.skip("no C compiler: the numpy rule is the only one")
    pts = (np.random.default_rng(3).integers(0, 9, (n, 3)) * 0.05).astype(np.float32)   # 729 sites
    got = native.fps(pts, m, start)
    np.testing.assert_array_equal(got, farthest_point_indices(pts, m, start))
    assert got[0] == start and len(np.unique(got)) == m


def test_farthest_point_sample_is_the_same_with_and_without_the_c_kernel():
    """tfn.pointops.farthest_point_sample gives the same padded indices through the C kernel and
    through fluidsim's numpy fallback (a batch with a padded cloud)."""
    from tfn import native, pointops
    if native.library() is None:
        pytest.skip("no C compiler: the numpy rule is the only one")
    pos, _, counts = _clouds([300, 170], seed=6)
    got = {}
    for use in (True, False):
        with _native_if(use, "pointops"):
            got[use] = pointops.farthest_point_sample(pos, counts, 0.3)
    assert torch.equal(got[True][0], got[False][0]) and torch.equal(got[True][1], got[False][1])


@pytest.mark.parametrize("k, r2, index_order", [(64, 0.04, True), (3, -1.0, False)])
def test_native_knn_is_independent_of_threads(k, r2, index_order):
    """The C neighbour search split over 2 or 3 threads returns exactly the single-thread arrays
    (each query is computed alone), for a ball query and for a k-NN, on a lattice (ties)."""
    from tfn import native
    if native.library() is None:
        pytest.skip("no C compiler: the PyTorch path is the only one")
    rng = np.random.default_rng(3)
    pts = (rng.integers(0, 9, (1500, 3)) * 0.05).astype(np.float32)      # 729 sites: duplicates too
    queries = pts[rng.choice(1500, 700)]
    one = native.knn(pts, queries, k, r2, index_order, threads=1)
    for threads in (2, 3):
        many = native.knn(pts, queries, k, r2, index_order, threads=threads)
        assert np.array_equal(one[0], many[0]) and np.array_equal(one[1], many[1])


def _randomise_batch_norm(net, seed):
    g = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.copy_(torch.rand(m.num_features, generator=g) - 0.5)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.bias.data.copy_(torch.rand(m.num_features, generator=g) * 0.4 - 0.2)


def _set_compute_dtype(net, dtype):
    for m in net.modules():
        if hasattr(m, "compute_dtype"):
            m.compute_dtype = dtype


@pytest.mark.parametrize("module", ["sa1_module", "sa2_module", "sa3_module"])
def test_fused_pointnet_inference_matches_float32(module):
    """The native eval pass of a PointNet layer (one neighbourhood at a time). float32: equal to
    the PyTorch float32 path within 1e-5 of the output's scale (summation order, fused
    multiply-adds). bf16 (layers 2-3; AVX512-BF16 builds): as close to the float32 network as the
    PyTorch bf16 path is: bf16 keeps 8 significant bits, so each rounding is up to 0.4% and three
    layers give ~1% of the output's scale; allowed: 3% of the scale, and at most twice the PyTorch
    bf16 path's largest error. Padded centres (NaN padding points) and neighbour counts that are
    not a multiple of the kernels' row tiles (4 and 6) are included."""
    from tfn import native
    if native.library() is None:
        pytest.skip("no C compiler: the PyTorch path is the only one")
    torch.manual_seed(0)
    h = Hierarchy(neighbors1=6, neighbors2=10)
    net = PointNet2Segmentation(3, hierarchy=h).eval()
    _randomise_batch_norm(net, 1)
    pos, x, counts = _clouds([160, 97], c=3, seed=4)
    pos[1, 97:] = float("nan")
    x[1, 97:] = float("nan")
    plan = build_plan(pos.nan_to_num(), counts, h)
    v1 = torch.arange(plan["idx1"].shape[1])[None] < plan["counts1"][:, None]
    v2 = torch.arange(plan["idx2"].shape[1])[None] < plan["counts2"][:, None]
    results = {}
    with torch.no_grad():
        for name, dtype, fused in (("fp32", torch.float32, False), ("torch", torch.bfloat16, False),
                                   ("fused", torch.bfloat16, True), ("fused_fp32", torch.float32, True)):
            _set_compute_dtype(net, dtype)
            with _native_if(fused, "fused_inference"):
                pos0, x0 = pos.nan_to_num(), x.nan_to_num()
                x1, pos1 = net.sa1_module(x0, pos0, plan["idx1"], plan["nbr1"], v1)
                x2, pos2 = net.sa2_module(x1, pos1, plan["idx2"], plan["nbr2"], v2)
                if module == "sa1_module":
                    out, valid = x1, v1
                elif module == "sa2_module":
                    out, valid = x2, v2
                else:                                   # the global layer: one row per cloud
                    out, valid = net.sa3_module(x2, pos2, v2)[:, 0], torch.ones(2, dtype=torch.bool)
            results[name] = out.float()
    ref = results["fp32"]
    scale = float(ref[valid].abs().max())
    err_torch = float((results["torch"] - ref)[valid].abs().max())
    err_fused = float((results["fused"] - ref)[valid].abs().max())
    assert torch.isfinite(results["fused"]).all()
    assert (results["fused"][~valid] == 0).all()
    assert err_fused <= 0.03 * scale and err_fused <= 2 * err_torch + 1e-3 * scale, (err_fused, err_torch, scale)
    err_fp32 = float((results["fused_fp32"] - ref)[valid].abs().max())
    assert err_fp32 <= 1e-5 * scale and (results["fused_fp32"][~valid] == 0).all(), (err_fp32, scale)


@pytest.mark.parametrize("bf16", [False, True], ids=["fp32", "bf16"])
def test_fused_pointnet_inference_is_independent_of_threads(bf16):
    """Every centre is computed alone: 1, 2 or 3 threads (split over centres, or over output
    columns for a single centre, the global layer's case) give bit-identical outputs, equal to a
    float32 evaluation of the same function: float32 within 1e-5 of its scale (summation order,
    fused multiply-adds); bf16 within 1% (inputs of layers 2-3 rounded to bf16 as the kernel does,
    the hidden layer and the output rounded). 13 neighbours: partial register tiles."""
    from tfn import native
    if native.library() is None:
        pytest.skip("no C compiler: the PyTorch path is the only one")
    g = torch.Generator().manual_seed(3)
    n, s, k, c1 = 300, 50, 13, 16
    c2, c3 = (64, 128) if bf16 else (32, 48)
    pos = torch.rand(n, 3, generator=g)
    nbr = torch.randint(0, n, (s, k), generator=g)
    centres = pos[nbr[:, 0]].contiguous()
    w2, w3 = torch.randn(c2, c1, generator=g), torch.randn(c3, c2, generator=g)
    if bf16:
        w2, w3 = w2.bfloat16().float(), w3.bfloat16().float()
    pack = native.vnni_pairs if bf16 else native.panels16
    args = (torch.arange(s), nbr, pos, centres, torch.randn(n, c1, generator=g), torch.randn(3, c1, generator=g),
            pack(w2.bfloat16() if bf16 else w2), torch.randn(c2, generator=g),
            pack(w3.bfloat16() if bf16 else w3), torch.randn(c3, generator=g))
    outs = [native.pointnet_max(*args, threads=t) for t in (1, 2, 3)]
    if outs[0] is None:
        pytest.skip("this CPU/compiler has no AVX512-BF16: the PyTorch path is used")
    assert torch.equal(outs[0], outs[1]) and torch.equal(outs[0], outs[2])
    for t in (2, 3):
        one = native.pointnet_max(torch.tensor([5]), *args[1:], threads=t)
        assert torch.equal(one[0], outs[0][5])
    rounded = (lambda t: t.bfloat16().float()) if bf16 else (lambda t: t)
    h1 = rounded(torch.relu(args[4][nbr] + (pos[nbr] - centres[:, None]) @ args[5]))
    h2 = rounded(torch.relu(h1 @ w2.t() + args[7]))
    ref = (h2 @ w3.t()).amax(1) + args[9]
    tol = (1e-2 if bf16 else 1e-5) * float(ref.abs().max())
    torch.testing.assert_close(outs[0].float(), ref, rtol=0, atol=tol)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_fused_batch_norm_relu_matches_pytorch(dtype):
    """Training BatchNorm + ReLU (native, fused) against nn.functional.batch_norm then relu: the
    output, the input/weight/bias gradients and the running statistics. float32: 1e-5 of the scale
    (summation order); bf16: 1e-2 of the scale (outputs and gradients are rounded to bf16, 2^-8,
    once here and once in PyTorch); the rows split over three threads."""
    from tfn import fused, native
    if native.library() is None:
        pytest.skip("no C compiler: the PyTorch path is the only one")
    g = torch.Generator().manual_seed(5)
    m, c = 6001, 48
    z = (torch.randn(m, c, generator=g) * 2 + 1).to(dtype)
    gy = torch.randn(m, c, generator=g).to(dtype)
    results = []
    for use in (True, False):
        bn = torch.nn.BatchNorm1d(c)
        bn.weight.data = torch.rand(c, generator=torch.Generator().manual_seed(1)) + 0.5
        bn.bias.data = torch.rand(c, generator=torch.Generator().manual_seed(2)) - 0.5
        zz = z.clone().requires_grad_()
        threads = torch.get_num_threads()
        torch.set_num_threads(3)                 # the native passes split the rows over 3 threads
        try:
            with _native_if(use, "bn_relu"):
                y = fused.batch_norm_relu_train(zz, bn)
                y.backward(gy)
        finally:
            torch.set_num_threads(threads)
        results.append([t.detach().float() for t in (y, zz.grad, bn.weight.grad, bn.bias.grad,
                                                      bn.running_mean, bn.running_var)])
    tol = 1e-5 if dtype == torch.float32 else 1e-2
    for name, ours, ref in zip(("y", "dz", "dgamma", "dbeta", "running_mean", "running_var"), *results):
        scale = float(ref.abs().max())
        assert float((ours - ref).abs().max()) <= tol * scale, name


@pytest.mark.parametrize("k, cout", [(13, 32), (64, 16)])
def test_fused_batch_norm_relu_linear_max_matches_pytorch(k, cout):
    """The last hidden BatchNorm + ReLU inside the fused last Linear + max (training, float32)
    against batch_norm, relu, linear and max(dim) in PyTorch: the output, the gradients of z,
    gamma, beta and w, and the running statistics, to 1e-5 of each one's scale (float32
    summation order). K = 13 leaves a partial register tile; the neighbourhoods split over three
    threads; a channel whose pre-activations are all negative checks the ReLU mask."""
    from tfn import fused, native
    if native.library() is None:
        pytest.skip("no C compiler: the PyTorch path is the only one")
    g = torch.Generator().manual_seed(6)
    m, c = 701, 24
    z = torch.randn(m, k, c, generator=g) * 2 + 0.5
    w = torch.randn(cout, c, generator=g)
    gy = torch.randn(m, cout, generator=g)
    results = []
    for use in (True, False):
        bn = torch.nn.BatchNorm1d(c)
        bn.weight.data = torch.rand(c, generator=torch.Generator().manual_seed(1)) + 0.5
        bn.bias.data = torch.rand(c, generator=torch.Generator().manual_seed(2)) - 0.5
        bn.bias.data[3] = -50.0                       # channel 3 never passes the ReLU
        zz, ww = z.clone().requires_grad_(), w.clone().requires_grad_()
        threads = torch.get_num_threads()
        torch.set_num_threads(3)
        try:
            if use:
                y = fused.bn_relu_linear_max(zz, bn, ww)
                assert y is not None
            else:
                h = torch.relu(torch.nn.functional.batch_norm(zz.reshape(-1, c), bn.running_mean, bn.running_var,
                                                              bn.weight, bn.bias, True, bn.momentum, bn.eps))
                y = (h.reshape(m, k, c) @ ww.t()).max(dim=1).values
            y.backward(gy)
        finally:
            torch.set_num_threads(threads)
        results.append([t.detach() for t in (y, zz.grad, bn.weight.grad, bn.bias.grad, ww.grad,
                                              bn.running_mean, bn.running_var)])
    names = ("y", "dz", "dgamma", "dbeta", "dw", "running_mean", "running_var")
    for name, ours, ref in zip(names, *results):
        assert float((ours - ref).abs().max()) <= 1e-5 * float(ref.abs().max()), name
    assert float(results[0][1][..., 3].abs().max()) == 0.0          # no gradient through a dead ReLU


def test_fused_batch_norm_relu_linear_max_declines_what_it_does_not_cover():
    from tfn import fused
    bn = torch.nn.BatchNorm1d(8)
    assert fused.bn_relu_linear_max(torch.randn(4, 5, 8), bn, torch.randn(20, 8)) is None      # C_out % 16
    assert fused.bn_relu_linear_max(torch.randn(4, 5, 8).double(), bn, torch.randn(16, 8).double()) is None


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_native_grouped_first_layer_matches_gather_and_matmul(dtype):
    """z = p[j] + r (pos_j - c_i) on the neighbour rows of some centres (natively, rows split over
    three threads) against gather + matmul in float64: values and the gradients of p (a scatter)
    and r. float32: 1e-5 of the scale (summation order); bf16 output/gradient: 2^-8 relative per
    element (one rounding) and 1e-2 of the scale for the gradients summed from bf16 rows."""
    from tfn import fused, native
    if native.library() is None:
        pytest.skip("no C compiler: the PyTorch path is the only one")
    g = torch.Generator().manual_seed(8)
    np_, nc, k, c = 200, 40, 7, 32
    pos = torch.rand(np_, 3, generator=g)
    centres = torch.rand(nc, 3, generator=g)
    nbr = torch.randint(0, np_, (nc, k), generator=g)
    rows = torch.tensor([0, 3, 4, 9, 17, 18, 30, 39])
    p = torch.randn(np_, c, generator=g, requires_grad=True)
    r = torch.randn(c, 3, generator=g, requires_grad=True)
    grad = torch.randn(len(rows), k, c, generator=g).to(dtype)
    threads = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        z = fused._GroupedFirstLayer.apply(p, r, pos, centres, nbr, rows, dtype)
        z.backward(grad)
    finally:
        torch.set_num_threads(threads)
    p64, r64 = p.detach().double().requires_grad_(), r.detach().double().requires_grad_()
    rel = (pos[nbr[rows]] - centres[rows][:, None]).double()
    ref = p64[nbr[rows]] + rel @ r64.t()
    ref.backward(grad.double())
    assert z.dtype == dtype and z.shape == (len(rows), k, c)
    if dtype == torch.float32:
        torch.testing.assert_close(z.double(), ref.detach(), rtol=0, atol=1e-5 * float(ref.detach().abs().max()))
        tol = 1e-5
    else:
        torch.testing.assert_close(z.double(), ref.detach(), rtol=2 ** -8, atol=1e-6)
        tol = 1e-2
    for ours, want in ((p.grad, p64.grad), (r.grad, r64.grad)):
        torch.testing.assert_close(ours.double(), want, rtol=0, atol=tol * float(want.abs().max()))


@pytest.mark.parametrize("bad", ["nbr", "rows"])
def test_native_grouped_first_layer_rejects_indices_out_of_range(bad):
    from tfn import native
    if native.library() is None:
        pytest.skip("no C compiler: the PyTorch path is the only one")
    pos, centres = torch.rand(20, 3), torch.rand(5, 3)
    nbr, rows = torch.randint(0, 20, (5, 4)), torch.arange(5)
    if bad == "nbr":
        nbr = nbr + 20
    else:
        rows = rows + 1
    with pytest.raises(ValueError, match=f"{bad} indices"):
        native.grouped_affine(torch.randn(20, 8), torch.randn(8, 3), pos, centres, nbr, rows, torch.float32, 1)
