"""Neighbour search on a uniform grid by counting sort (deterministic, overflow-checked).

Cells are cubes of side h / `cells_per_h` over the world box, so every neighbour of a particle lies
within `cells_per_h` cells of its own on each axis. Only the box of cells the particles occupy this
build is indexed (found with integer atomic min/max), so the serial prefix sum costs the fluid's
extent, not the world's. Each build: count particles per cell (integer atomics, order-free),
prefix-sum serially, scatter particle indices serially (so the order inside a cell is the particle
order), then list each particle's neighbours within h in a fixed cell order. Lists longer than
`max_neighbors` set an overflow flag that the World turns into an error.

Padding: each list is filled up to a multiple of `pad_width` entries with a sentinel particle (an
index whose state the solver keeps far from everything, so every kernel term of it is exactly
zero). On the CPU, LLVM's loop vectorizer turns the solver's neighbour loops into 8-wide vector
code, with a scalar remainder for the last `length % 8` entries; padded to a multiple of 8 the
lists never take that remainder (2x per pass, measured). The loops run to `length(i)`, which is
bounded by the list capacity, a compile-time constant below 128: with that bound LLVM knows the trip
count is small and does not interleave the vector body 4 times (a body that would only run for
lengths of 32 and more, so lists of ~21 real neighbours would need padding to 32; with padding to 8
instead, 0.93-1.19e6 -> 1.23-1.25e6 particle-substeps/s at 5k, alternating runs). On GPUs the width
is 1 (no padding): a thread per particle gains nothing from it.
"""

import numpy as np
import taichi as ti

from .backend import serial_short_loops

MAX_PAD_WIDTH = 32
"""Largest list padding accepted; list capacities are multiples of it."""
CPU_PAD_WIDTH = 8
"""The CPU's list padding: LLVM's vector width for f32 (see the module docstring)."""


@ti.data_oriented
class NeighborGrid:
    def __init__(self, max_particles: int, max_neighbors: int, domain_lo, domain_hi, kernel_radius: float,
                 cells_per_h: int = 2, sentinel: int = -1):
        self.reach = int(cells_per_h)
        self.cell_size = float(kernel_radius) / self.reach
        self.lo = np.asarray(domain_lo, np.float32)
        self.dims = np.maximum(1, np.ceil((np.asarray(domain_hi) - self.lo) / self.cell_size).astype(int))
        self.num_cells = int(np.prod(self.dims))
        self.max_neighbors = max_neighbors
        # list capacity: max_neighbors rounded up so a padded list always fits
        self.list_capacity = -(-max_neighbors // MAX_PAD_WIDTH) * MAX_PAD_WIDTH
        self.sentinel = int(sentinel)
        self.serial_short = serial_short_loops()
        self.cell_of = ti.field(ti.i32, shape=max_particles)
        self.cell_count = ti.field(ti.i32, shape=self.num_cells)
        self.cell_start = ti.field(ti.i32, shape=self.num_cells + 1)
        self.sorted_ids = ti.field(ti.i32, shape=max_particles)
        self.sorted_pos = ti.Vector.field(3, ti.f32, shape=max_particles)  # positions in cell order
        self.count = ti.field(ti.i32, shape=max_particles)     # list length, padding included
        self.ids = ti.field(ti.i32, shape=(max_particles, self.list_capacity))
        self.pad_width = ti.field(ti.i32, shape=())
        self.pad_width[None] = 1
        self.overflow = ti.field(ti.i32, shape=())
        self.max_seen = ti.field(ti.i32, shape=())
        self.box_lo = ti.Vector.field(3, ti.i32, shape=())   # occupied cell box, this build
        self.box_hi = ti.Vector.field(3, ti.i32, shape=())
        self.grid_lo = ti.Vector(list(self.lo))
        self.grid_dims = ti.Vector([int(d) for d in self.dims])

    def set_pad_width(self, width: int) -> None:
        """Pad every list to a multiple of `width` (1: no padding) with the sentinel index."""
        if width not in (1, 2, 4, 8, 16, 32) or (width > 1 and self.sentinel < 0):
            raise ValueError(f"pad width must be a power of two <= {MAX_PAD_WIDTH} with a sentinel, got {width}")
        self.pad_width[None] = width

    @ti.func
    def length(self, i):
        """Length of particle i's list (padding included). The bound by the list capacity is a no-op
        that tells LLVM the loop is short (see the module docstring): loop to this, not to count."""
        return ti.min(self.count[i], self.list_capacity)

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
        # The short stages run serially on the CPU (see backend.serial_short_loops).
        ti.loop_config(serialize=True)
        for _ in range(1):
            self.box_lo[None] = self.grid_dims
            self.box_hi[None] = -ti.Vector([1, 1, 1])
        ti.loop_config(serialize=self.serial_short)
        for i in range(n):
            c = self.cell_coord(pos[0, i])
            ti.atomic_min(self.box_lo[None], c)
            ti.atomic_max(self.box_hi[None], c)
        lo = self.box_lo[None]
        ext = self.box_hi[None] - lo + 1
        cells = ext[0] * ext[1] * ext[2]
        ti.loop_config(serialize=self.serial_short)
        for c in range(cells):
            self.cell_count[c] = 0
        ti.loop_config(serialize=self.serial_short)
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
        last = self.list_capacity - 1
        for i in range(n):
            # Values from outside this loop are read from memory where used, and the stores below
            # keep LLVM from hoisting those reads out of the candidate loop: local copies.
            h2 = h * h
            box_lo = self.box_lo[None]
            box_ext = self.box_hi[None] - box_lo + 1
            p = pos[0, i]
            c0 = self.cell_coord(p) - box_lo
            z_lo, z_hi = ti.max(c0[2] - self.reach, 0), ti.min(c0[2] + self.reach, box_ext[2] - 1)
            k = 0
            # Cells along z are consecutive in the sorted order: contiguous ranges in a fixed order.
            width = 2 * self.reach + 1
            for column in range(width * width):
                cx = c0[0] + column // width - self.reach
                cy = c0[1] + column % width - self.reach
                if 0 <= cx < box_ext[0] and 0 <= cy < box_ext[1]:
                    row = (cx * box_ext[1] + cy) * box_ext[2]
                    for s in range(self.cell_start[row + z_lo], self.cell_start[row + z_hi + 1]):
                        # Branch-free append (1.5x faster than a branch that mispredicts): every
                        # candidate is written, the cursor advances only for a neighbour. Past the
                        # capacity it writes the last slot again; the overflow flag reports that.
                        j = self.sorted_ids[s]
                        self.ids[i, ti.min(k, last)] = j
                        r = p - self.sorted_pos[s]
                        k += ti.select((r[0] * r[0] + r[1] * r[1] + r[2] * r[2] < h2) & (j != i), 1, 0)
            if k > self.max_neighbors:
                self.overflow[None] = 1
            ti.atomic_max(self.max_seen[None], k)
            real = ti.min(k, self.max_neighbors)
            pad = self.pad_width[None]
            padded = (real + pad - 1) // pad * pad
            for s in range(real, padded):
                self.ids[i, s] = self.sentinel
            self.count[i] = padded
