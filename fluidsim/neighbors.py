"""Neighbour search on a uniform grid by counting sort (deterministic, overflow-checked).

Cells are cubes of side h (the kernel radius) over the world box, so every neighbour of a particle
lies in the 27 cells around it. Each build: count particles per cell (integer atomics, order-free),
prefix-sum the counts serially, scatter particle indices serially (so the order inside a cell is
the particle order), then list each particle's neighbours within h in a fixed cell order. Lists
longer than `max_neighbors` set an overflow flag that the World turns into an error.
"""

import numpy as np
import taichi as ti


@ti.data_oriented
class NeighborGrid:
    def __init__(self, max_particles: int, max_neighbors: int, domain_lo, domain_hi, cell_size: float):
        self.cell_size = float(cell_size)
        self.lo = np.asarray(domain_lo, np.float32)
        self.dims = np.maximum(1, np.ceil((np.asarray(domain_hi) - self.lo) / cell_size).astype(int))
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
        self.grid_lo = ti.Vector(list(self.lo))
        self.grid_dims = ti.Vector([int(d) for d in self.dims])

    @ti.func
    def cell_coord(self, p):
        c = ti.cast(ti.floor((p - self.grid_lo) / self.cell_size), ti.i32)
        return ti.max(ti.min(c, self.grid_dims - 1), 0)

    @ti.func
    def cell_index(self, c):
        return (c[0] * self.grid_dims[1] + c[1]) * self.grid_dims[2] + c[2]

    @ti.kernel
    def build(self, pos: ti.template(), n: ti.i32, h: ti.f32):
        """Neighbour lists for positions pos[0, :n] (a 2-row field: the solver's prediction buffers)."""
        for c in self.cell_count:
            self.cell_count[c] = 0
        for i in range(n):
            cell = self.cell_index(self.cell_coord(pos[0, i]))
            self.cell_of[i] = cell
            ti.atomic_add(self.cell_count[cell], 1)
        ti.loop_config(serialize=True)
        for c in range(self.num_cells):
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
            c0 = self.cell_coord(p)
            z_lo, z_hi = ti.max(c0[2] - 1, 0), ti.min(c0[2] + 1, self.grid_dims[2] - 1)
            k = 0
            # Cells along z are consecutive in the sorted order: 9 contiguous ranges, fixed order.
            for dx, dy in ti.static(ti.ndrange((-1, 2), (-1, 2))):
                cx, cy = c0[0] + dx, c0[1] + dy
                if 0 <= cx < self.grid_dims[0] and 0 <= cy < self.grid_dims[1]:
                    row = (cx * self.grid_dims[1] + cy) * self.grid_dims[2]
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
