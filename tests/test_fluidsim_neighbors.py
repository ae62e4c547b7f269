"""The neighbour grid: lists hold exactly the particles within h, padded, and overflow is reported."""
import numpy as np
import pytest
import taichi as ti

from fluidsim import SimConfig
from fluidsim.backend import init_taichi
from fluidsim.neighbors import LANES, NeighborGrid

H = 0.033
"""Kernel radius (m) of the grids below: the default water's."""


def grid_and_positions(points, max_neighbors=96, cells_per_h=1, pad=8):
    """A NeighborGrid over the default world box and a 2-row position field holding `points`."""
    init_taichi()
    cfg = SimConfig()
    n = len(points)
    grid = NeighborGrid(n, max_neighbors, cfg.domain_lo, cfg.domain_hi, H, cells_per_h, sentinel=n)
    grid.set_pad_width(pad)
    pos = ti.Vector.field(3, ti.f32, shape=(2, n + 1))
    buf = np.zeros((2, n + 1, 3), np.float32)
    buf[0, :n] = points
    pos.from_numpy(buf)
    return grid, pos


def lists_of(grid, n):
    counts = grid.count.to_numpy()[:n]
    ids = grid.ids.to_numpy()[:n]
    return counts, ids


def clustered_cloud(rng):
    """Water-like particles (spacing 0.01815 m, jittered) in a block, plus clusters denser than water
    so that cells hold more than LANES and more than 2 LANES particles (groups of several rounds),
    and a few particles pressed against the world box's lower corner (clamped cells)."""
    s = 0.01815
    axes = [np.arange(k) * s for k in (14, 10, 14)]
    block = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3) + (0.0, 0.05, 0.0)
    block += rng.uniform(-0.3 * s, 0.3 * s, block.shape)
    lo = np.array(SimConfig().domain_lo)
    dense = []
    for centre, m in (((0.5, 0.5, 0.3), 3 * LANES), ((0.62, 0.2, -0.4), LANES + 1), ((0.3, 0.9, 0.1), 2)):
        inside = lo + (np.floor((np.array(centre) - lo) / H) + 0.5) * H   # the centre of a cell of side H
        dense.append(inside + rng.uniform(-0.45 * H, 0.45 * H, (m, 3)))
    corner = lo + rng.uniform(0.0, 0.4 * H, (12, 3))
    return np.concatenate([block, *dense, corner]).astype(np.float32)


def most_in_one_cell(points):
    cells = np.floor((points - np.array(SimConfig().domain_lo)) / H).astype(int)
    return np.unique(cells, axis=0, return_counts=True)[1].max()


def test_lists_hold_exactly_the_particles_within_h(rng):
    """Every list, for a jittered block of water, clusters of more than LANES particles per cell and
    particles in the world's corner, is the set of other particles within h, padded with the
    sentinel to a multiple of 8. Tolerance: pairs within 1e-4 h of the radius are not judged either
    way (the kernel's float32 sum of squares may round across it, legitimately)."""
    points = clustered_cloud(rng)
    assert most_in_one_cell(points) == 3 * LANES  # a cell whose group runs three rounds
    n = len(points)
    grid, pos = grid_and_positions(points)
    grid.build(pos, n, H)
    counts, ids = lists_of(grid, n)
    p = points.astype(np.float64)
    dist = np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1))
    np.fill_diagonal(dist, np.inf)
    assert grid.overflow[None] == 0
    assert np.all(counts % 8 == 0)
    longest = 0
    for i in range(n):
        row = ids[i, :counts[i]]
        real = row[row != n]
        assert np.all(row[len(real):] == n), f"particle {i}: sentinel padding not at the end"
        assert len(set(real.tolist())) == len(real), f"particle {i}: a neighbour listed twice"
        listed = set(real.tolist())
        sure = set(np.flatnonzero(dist[i] < H * (1 - 1e-4)).tolist())
        possible = set(np.flatnonzero(dist[i] < H * (1 + 1e-4)).tolist())
        assert sure <= listed <= possible, \
            f"particle {i}: missing {sorted(sure - listed)}, extra {sorted(listed - possible)}"
        assert counts[i] - len(real) < 8
        longest = max(longest, len(real))
    assert longest >= 3 * LANES - 1  # one near the middle of that cell lists all 23 others
    assert grid.max_seen[None] == longest


def test_lists_do_not_depend_on_storage_order_or_cell_size(rng):
    """The same particles stored in another order (and a grid of cells of h/2) give the same
    neighbour sets; the same build twice gives identical arrays (deterministic order)."""
    points = clustered_cloud(rng)
    n = len(points)
    perm = rng.permutation(n)
    grid, pos = grid_and_positions(points)
    grid.build(pos, n, H)
    counts, ids = lists_of(grid, n)
    grid.build(pos, n, H)
    again = lists_of(grid, n)
    assert np.array_equal(counts, again[0]) and np.array_equal(ids, again[1])
    reference = [frozenset(ids[i, :counts[i]].tolist()) - {n} for i in range(n)]
    for cells_per_h, order in ((1, perm), (2, np.arange(n))):
        other, other_pos = grid_and_positions(points[order], cells_per_h=cells_per_h)
        other.build(other_pos, n, H)
        c2, ids2 = lists_of(other, n)
        for slot in range(n):
            got = frozenset(order[j] for j in ids2[slot, :c2[slot]].tolist() if j != n)
            assert got == reference[order[slot]], f"cells_per_h {cells_per_h}, particle {order[slot]}"


def test_overflow_is_flagged_not_dropped():
    """More neighbours than max_neighbors sets the overflow flag and max_seen reports the true count
    (the World turns the flag into an error); the list itself keeps its capacity."""
    line = np.linspace(0, 0.5 * H, 40, dtype=np.float32)[:, None] * np.float32([1, 0, 0])
    cluster = np.full((40, 3), 0.3, np.float32) + line
    grid, pos = grid_and_positions(cluster, max_neighbors=32)
    grid.build(pos, len(cluster), H)
    assert grid.overflow[None] == 1
    assert grid.max_seen[None] == 39
    assert np.all(grid.count.to_numpy() <= grid.list_capacity)


def test_world_raises_on_overflow():
    """A World whose particles are packed far beyond water's density raises a RuntimeError naming
    max_neighbors instead of silently dropping neighbours."""
    from fluidsim import World

    w = World()
    pts = 0.3 + np.random.default_rng(1).uniform(0, 0.6 * H, (120, 3))
    w.add_particles(pts)
    with pytest.raises(RuntimeError, match="max_neighbors"):
        w.step()
    w.clear()
