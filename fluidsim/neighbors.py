"""Neighbour search on a uniform grid by counting sort (deterministic, overflow-checked).

Cells are cubes of side h / `cells_per_h` over the world box, so every neighbour of a particle lies
within `cells_per_h` cells of its own on each axis. Only the box of cells the particles occupy this
build is indexed (found with integer atomic min/max), so the serial prefix sum costs the fluid's
extent, not the world's. Each build: count particles per cell (integer atomics, order-free),
prefix-sum serially, scatter particle indices serially (so the order inside a cell is the particle
order), then list each particle's neighbours within h in a fixed cell order. Lists longer than
`max_neighbors` set an overflow flag that the World turns into an error.

The lists are built for groups of up to `LANES` particles of one cell together: the group reads each
candidate of the cells around its own once and tests it against all its particles at once (LLVM
turns the lanes into one 8-wide vector), so the candidate loops, whose short variable trip counts
cost more than their arithmetic, run once per group instead of once per particle. With cells of
side h (the default; ~6 particles each at rest density) a group checks 27 cells; one particle alone
with cells of h/2 would check 125 smaller ones, 94 candidates in 25 ranges, each range a loop of
its own (docs/performance.md has the timings). Every particle's list holds the same neighbours in
the same order whichever group it falls in: columns of cells in a fixed order, candidates in sorted
order.

Padding: each list is filled up to a multiple of `pad_width` entries with a sentinel particle (an
index whose state the solver keeps far from everything, so every kernel term of it is exactly
zero). On the CPU, LLVM's loop vectorizer turns the solver's neighbour loops into 8-wide vector
code, with a scalar remainder for the last `length % 8` entries; padded to a multiple of 8 the
lists never take that slower remainder. The loops run to `length(i)`, which is bounded by the list
capacity, a compile-time constant below 128: with that bound LLVM knows the trip count is small and
does not interleave the vector body 4 times (a body that would only run for lengths of 32 and more,
so lists of ~21 real neighbours would need padding to 32, most of it sentinel terms). On GPUs the
width is 1 (no padding): a thread per particle gains nothing from it.
"""

import numpy as np
import taichi as ti

from .backend import serial_short_loops

MAX_PAD_WIDTH = 8
"""Largest list padding accepted."""
LIST_CAPACITY_STEP = 32
"""List capacities are multiples of it (max_neighbors rounded up)."""
CPU_PAD_WIDTH = 8
"""The CPU's list padding: LLVM's vector width for f32 (see the module docstring)."""
LANES = 8
"""Particles of one cell whose lists are built together (see the module docstring)."""
FAR = 1e6
"""Coordinate (m) of an unused lane's position: no particle is within h of it."""


@ti.data_oriented
class NeighborGrid:
    def __init__(self, max_particles: int, max_neighbors: int, domain_lo, domain_hi, kernel_radius: float,
                 cells_per_h: int = 1, sentinel: int = -1):
        self.reach = int(cells_per_h)
        self.cell_size = float(kernel_radius) / self.reach
        self.lo = np.asarray(domain_lo, np.float32)
        self.dims = np.maximum(1, np.ceil((np.asarray(domain_hi) - self.lo) / self.cell_size).astype(int))
        self.num_cells = int(np.prod(self.dims))
        self.max_neighbors = max_neighbors
        # list capacity: max_neighbors rounded up so a padded list always fits
        self.list_capacity = -(-max_neighbors // LIST_CAPACITY_STEP) * LIST_CAPACITY_STEP
        self.sentinel = int(sentinel)
        self.serial_short = serial_short_loops()
        self.cell_of = ti.field(ti.i32, shape=max_particles)
        self.cell_count = ti.field(ti.i32, shape=self.num_cells)
        self.cell_start = ti.field(ti.i32, shape=self.num_cells + 1)
        self.sorted_ids = ti.field(ti.i32, shape=max_particles)
        self.sorted_pos = ti.Vector.field(3, ti.f32, shape=max_particles)  # positions in cell order
        self.count = ti.field(ti.i32, shape=max_particles)     # list length, padding included
        # Row max_particles is scratch: the unused lanes of a group write there (never read).
        self.scratch_row = max_particles
        self.ids = ti.field(ti.i32, shape=(max_particles + 1, self.list_capacity))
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
        if width not in (1, 2, 4, 8) or (width > 1 and self.sentinel < 0):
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
        self.build_lists(pos, n, h, False)

    @ti.func
    def build_lists(self, pos: ti.template(), n, h, serial: ti.template()):
        """The stages of `build`, for inlining into a solver kernel (`serial`: the list loop on one
        thread too)."""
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
        self.list_cell_groups(n, h, serial)

    @ti.func
    def list_cell_groups(self, n, h, serial: ti.template()):
        """Each particle's neighbours within h, for groups of up to LANES particles of one cell at a
        time (see the module docstring). A loop over the sorted slots, so each thread gets an equal
        share of particles; the first slot of each group does the group's work."""
        last = self.list_capacity - 1
        ti.loop_config(serialize=serial)
        for t in range(n):
            box_lo = self.box_lo[None]
            ext = self.box_hi[None] - box_lo + 1
            cell = self.cell_of[self.sorted_ids[t]]
            first = self.cell_start[cell]
            if (t - first) % LANES == 0:
                end = ti.min(self.cell_start[cell + 1], t + LANES)
                # The group's particles, one per lane; unused lanes take the scratch row and a
                # position far from everything (they find nothing and their writes are never read).
                lane_id = ti.Vector([self.scratch_row] * LANES)
                lane_k = ti.Vector([0] * LANES)
                px, py, pz = ti.Vector([FAR] * LANES), ti.Vector([FAR] * LANES), ti.Vector([FAR] * LANES)
                for u in ti.static(range(LANES)):
                    if t + u < end:
                        lane_id[u] = self.sorted_ids[t + u]
                        q = self.sorted_pos[t + u]
                        px[u], py[u], pz[u] = q[0], q[1], q[2]
                h2 = h * h
                cz = cell % ext[2]
                cy = (cell // ext[2]) % ext[1]
                cx = cell // (ext[2] * ext[1])
                z_lo, z_hi = ti.max(cz - self.reach, 0), ti.min(cz + self.reach, ext[2] - 1)
                width = 2 * self.reach + 1
                # Cells along z are consecutive in the sorted order: contiguous ranges in a fixed order.
                for column in range(width * width):
                    ox = cx + column // width - self.reach
                    oy = cy + column % width - self.reach
                    if 0 <= ox < ext[0] and 0 <= oy < ext[1]:
                        row = (ox * ext[1] + oy) * ext[2]
                        for s in range(self.cell_start[row + z_lo], self.cell_start[row + z_hi + 1]):
                            j = self.sorted_ids[s]
                            q = self.sorted_pos[s]
                            for u in ti.static(range(LANES)):
                                # Branch-free append: every candidate is written, a lane's cursor
                                # advances only for a neighbour. Past the capacity it writes the last
                                # slot again; the overflow flag reports that.
                                self.ids[lane_id[u], ti.min(lane_k[u], last)] = j
                                dx, dy, dz = px[u] - q[0], py[u] - q[1], pz[u] - q[2]
                                near = (dx * dx + dy * dy + dz * dz < h2) & (j != lane_id[u])
                                lane_k[u] += ti.select(near, 1, 0)
                most = 0
                for u in ti.static(range(LANES)):
                    if t + u < end:
                        most = ti.max(most, lane_k[u])
                        self.count[lane_id[u]] = ti.min(lane_k[u], self.max_neighbors)
                # Padding in runtime loops over the group, reading the counts back: one copy of its
                # code (LANES unrolled copies add to the first step's compile time). At most
                # MAX_PAD_WIDTH - 1 stores, branch-free: those past the padded length go to the
                # scratch row (a loop to the padded length is vectorised by LLVM: more code to load).
                pad = self.pad_width[None]
                for u in range(end - t):
                    i = self.sorted_ids[t + u]
                    real = self.count[i]
                    padded = (real + pad - 1) // pad * pad
                    for q in range(MAX_PAD_WIDTH - 1):
                        keep = real + q < padded
                        self.ids[ti.select(keep, i, self.scratch_row), ti.min(real + q, last)] = self.sentinel
                    self.count[i] = padded
                if most > self.max_neighbors:
                    self.overflow[None] = 1
                ti.atomic_max(self.max_seen[None], most)
