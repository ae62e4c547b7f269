"""Neighbour search on a uniform grid by counting sort (deterministic, overflow-checked).

Cells are cubes of side h / `cells_per_h` over the world box, so every neighbour of a particle lies
within `cells_per_h` cells of its own on each axis. Only the box of cells the particles occupy this
build is indexed (found with integer atomic min/max), so the serial prefix sum costs the fluid's
extent, not the world's. Each build: count particles per cell (integer atomics, order-free),
prefix-sum serially, scatter particle indices serially (so the order inside a cell is the particle
order), then list each particle's neighbours within h in a fixed cell order. Lists longer than
`max_neighbors` set an overflow flag that the World turns into an error.
"""

import numpy as np
import taichi as ti


@ti.data_oriented
class NeighborGrid:
    def __init__(self, max_particles: int, max_neighbors: int, domain_lo, domain_hi, kernel_radius: float,
                 cells_per_h: int = 2):
        self.reach = int(cells_per_h)
        self.cell_size = float(kernel_radius) / self.reach
        self.lo = np.asarray(domain_lo, np.float32)
        self.dims = np.maximum(1, np.ceil((np.asarray(domain_hi) - self.lo) / self.cell_size).astype(int))
        self.num_cells = int(np.prod(self.dims))
        self.max_neighbors = max_neighbors
        self.cell_of = ti.field(ti.i32, shape=max_particles)
        self.cell_count = ti.field(ti.i32, shape=self.num_cells)
        self.cell_start = ti.field(ti.i32, shape=self.num_cells + 1)
        self.sorted_ids = ti.field(ti.i32, shape=max_particles)
        self.sorted_pos = ti.Vector.field(3, ti.f32, shape=max_particles)  # positions in cell order
        self.count = ti.field(ti.i32, shape=max_particles)
        self.ids = ti.field(ti.i32, shape=(max_particles, max_neighbors))
        self.overflow = ti.field(ti.i32, shape=())
        self.max_seen = ti.field(ti.i32, shape=())
        self.box_lo = ti.Vector.field(3, ti.i32, shape=())   # occupied cell box, this build
        self.box_hi = ti.Vector.field(3, ti.i32, shape=())
        self.grid_lo = ti.Vector(list(self.lo))
        self.grid_dims = ti.Vector([int(d) for d in self.dims])

    @ti.func
    def cell_coord(self, p):
        c = ti.cast(ti.floor((p - self.grid_lo) / self.cell_size), ti.i32)
        return ti.max(ti.min(c, self.grid_dims - 1), 0)

    @ti.func
    def cell_index(self, c, lo, ext):
        """Index of cell c inside the occupied box starting at lo with extent ext (z fastest)."""
        r = c - lo
        return (r[0] * ext[1] + r[1]) * ext[2] + r[2]

    @ti.kernel
    def build(self, pos: ti.template(), n: ti.i32, h: ti.f32):
        """Neighbour lists for positions pos[0, :n] (a 2-row field: the solver's prediction buffers)."""
        self.build_lists(pos, n, h)

    @ti.func
    def build_lists(self, pos: ti.template(), n, h):
        """The stages of `build`, for inlining into a solver kernel."""
        for _ in range(1):
            self.box_lo[None] = self.grid_dims
            self.box_hi[None] = -ti.Vector([1, 1, 1])
        for i in range(n):
            c = self.cell_coord(pos[0, i])
            ti.atomic_min(self.box_lo[None], c)
            ti.atomic_max(self.box_hi[None], c)
        lo = self.box_lo[None]
        ext = self.box_hi[None] - lo + 1
        cells = ext[0] * ext[1] * ext[2]
        for c in range(cells):
            self.cell_count[c] = 0
        for i in range(n):
            cell = self.cell_index(self.cell_coord(pos[0, i]), lo, ext)
            self.cell_of[i] = cell
            ti.atomic_add(self.cell_count[cell], 1)
        ti.loop_config(serialize=True)
        for c in range(cells):
            if c == 0:
                self.cell_start[0] = 0
            self.cell_start[c + 1] = self.cell_start[c] + self.cell_count[c]
            self.cell_count[c] = 0  # reused as the fill cursor below
        ti.loop_config(serialize=True)
        for i in range(n):
            cell = self.cell_of[i]
            slot = self.cell_start[cell] + self.cell_count[cell]
            self.sorted_ids[slot] = i
            self.sorted_pos[slot] = pos[0, i]
            self.cell_count[cell] += 1
        h2 = h * h
        for i in range(n):
            p = pos[0, i]
            c0 = self.cell_coord(p) - lo
            z_lo, z_hi = ti.max(c0[2] - self.reach, 0), ti.min(c0[2] + self.reach, ext[2] - 1)
            k = 0
            # Cells along z are consecutive in the sorted order: contiguous ranges in a fixed order.
            width = 2 * self.reach + 1
            for column in range(width * width):
                cx = c0[0] + column // width - self.reach
                cy = c0[1] + column % width - self.reach
                if 0 <= cx < ext[0] and 0 <= cy < ext[1]:
                    row = (cx * ext[1] + cy) * ext[2]
                    for s in range(self.cell_start[row + z_lo], self.cell_start[row + z_hi + 1]):
                        if (p - self.sorted_pos[s]).norm_sqr() < h2:
                            j = self.sorted_ids[s]
                            if j != i:
                                if k < self.max_neighbors:
                                    self.ids[i, k] = j
                                k += 1
            if k > self.max_neighbors:
                self.overflow[None] = 1
            ti.atomic_max(self.max_seen[None], k)
            self.count[i] = ti.min(k, self.max_neighbors)
