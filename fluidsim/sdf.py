"""The Taichi side of the shapes: a fixed-capacity table of posed SDF tools, shared by the
solver (collisions) and the renderer (sphere tracing), so both see the same geometry.

Per tool k the table holds its kind and parameters (see `fluidsim.shapes`), and two poses: the
current one (end of the running substep) and the previous one (start of it), from which the
tool's displacement at any point follows. Mesh SDFs live in one flat voxel array.
Distances in metres, negative inside solids, world frame unless a name says local.
"""

import numpy as np
import taichi as ti

from .backend import initialized_arch
from .launch import FastKernel
from .shapes import KIND_BOX, KIND_CONTAINER, KIND_MESH, KIND_SPHERE, MeshSDF, Shape

vec3 = ti.types.vector(3, ti.f32)
_EYE4 = np.eye(4, dtype=np.float32)
BIG = 1e6


# Small vector helpers written out by component: Taichi's own `@`, `.transpose()` and `.norm()`
# are Python-level functions that its frontend expands again at every inlined call site, into many
# AST nodes per 3x3 product: a large share of what a new process would compile for the solver.
@ti.func
def rotate(m, v):
    """m @ v for a 3x3 matrix and a 3-vector."""
    return vec3(m[0, 0] * v[0] + m[0, 1] * v[1] + m[0, 2] * v[2],
                m[1, 0] * v[0] + m[1, 1] * v[1] + m[1, 2] * v[2],
                m[2, 0] * v[0] + m[2, 1] * v[1] + m[2, 2] * v[2])


@ti.func
def rotate_back(m, v):
    """m.T @ v for a 3x3 matrix and a 3-vector."""
    return vec3(m[0, 0] * v[0] + m[1, 0] * v[1] + m[2, 0] * v[2],
                m[0, 1] * v[0] + m[1, 1] * v[1] + m[2, 1] * v[2],
                m[0, 2] * v[0] + m[1, 2] * v[1] + m[2, 2] * v[2])


@ti.func
def dot(a, b):
    """a . b for 3-vectors."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@ti.func
def length(v):
    """Euclidean norm of a 3-vector."""
    return ti.sqrt(dot(v, v))


@ti.func
def cross(a, b):
    """a x b for 3-vectors."""
    return vec3(a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@ti.func
def sd_box(q, half):
    """Exact signed distance of local point q to an origin-centred box of half extents `half`."""
    d = ti.abs(q) - half
    return length(ti.max(d, 0.0)) + ti.min(ti.max(d[0], ti.max(d[1], d[2])), 0.0)


@ti.func
def box_sdf_grad(q, half):
    """sd_box and its gradient with respect to q (unit length; the face normal inside)."""
    d = ti.abs(q) - half
    sign = ti.select(q >= 0, 1.0, -1.0)
    outside = ti.max(d, 0.0)
    out_norm = length(outside)
    dist = out_norm + ti.min(ti.max(d[0], ti.max(d[1], d[2])), 0.0)
    g = vec3(0.0, 0.0, 0.0)
    if out_norm > 0:
        g = sign * outside / out_norm
    else:
        axis = 0
        if d[1] > d[axis]:
            axis = 1
        if d[2] > d[axis]:
            axis = 2
        g[axis] = sign[axis]
    return dist, g


@ti.func
def cell_corner(c, f):
    """Corner c (0..7, bits x y z) of a grid cell and its trilinear weights at fractions f."""
    dx, dy, dz = (c >> 2) & 1, (c >> 1) & 1, c & 1
    return (dx, dy, dz, dx * f[0] + (1 - dx) * (1.0 - f[0]), dy * f[1] + (1 - dy) * (1.0 - f[1]),
            dz * f[2] + (1 - dz) * (1.0 - f[2]))


@ti.data_oriented
class ShapeTable:
    """Fixed-capacity table of kinematic SDF tools (capacity `max_tools`, voxels `mesh_voxels`)."""

    def __init__(self, max_tools: int, mesh_voxels: int) -> None:
        self.max_tools = max_tools
        self.mesh_voxels = mesh_voxels
        self._upload_poses_fast = FastKernel(self._upload_poses, initialized_arch() == "cpu")  # per substep
        # The poses' upload buffer, identity in the unused slots, reused every substep.
        self._pose_buffer = np.tile(np.eye(4, dtype=np.float32), (2, max_tools, 1, 1))
        self.count = ti.field(ti.i32, shape=())
        self.kind = ti.field(ti.i32, shape=max_tools)
        self.prm = ti.Vector.field(8, ti.f32, shape=max_tools)
        self.mesh_offset = ti.field(ti.i32, shape=max_tools)
        self.mesh_dims = ti.Vector.field(3, ti.i32, shape=max_tools)
        self.rot = ti.Matrix.field(3, 3, ti.f32, shape=max_tools)
        self.pos = ti.Vector.field(3, ti.f32, shape=max_tools)
        self.rot_prev = ti.Matrix.field(3, 3, ti.f32, shape=max_tools)
        self.pos_prev = ti.Vector.field(3, ti.f32, shape=max_tools)
        self.voxels = ti.field(ti.f32, shape=mesh_voxels)
        self._mesh_layout: tuple = ()  # the meshes whose voxels are in storage, in order (kept alive)
        self._mesh_offsets: dict[int, int] = {}

    # --- host side --------------------------------------------------------------------------
    def clear(self) -> None:
        self.count[None] = 0

    def load(self, shapes: list[Shape]) -> None:
        """Upload kinds, parameters and mesh voxels of `shapes` (poses are set separately)."""
        if len(shapes) > self.max_tools:
            raise ValueError(f"{len(shapes)} tools exceed SimConfig.max_tools={self.max_tools}")
        self._layout_meshes([s for s in shapes if isinstance(s, MeshSDF)])
        kinds = np.zeros(self.max_tools, np.int32)
        prm = np.zeros((self.max_tools, 8), np.float32)
        offsets = np.zeros(self.max_tools, np.int32)
        dims = np.zeros((self.max_tools, 3), np.int32)
        for k, shape in enumerate(shapes):
            kinds[k] = shape.kind
            prm[k] = shape.params()
            if isinstance(shape, MeshSDF):
                offsets[k] = self._mesh_offsets[id(shape)]
                dims[k] = shape.dims
        self._upload_table(kinds, prm, offsets, dims, len(shapes))

    def _layout_meshes(self, meshes: list[MeshSDF]) -> None:
        """Place the voxels of every mesh in use one after another; upload only when that changes."""
        unique = list({id(m): m for m in meshes}.values())
        layout = tuple(unique)
        if len(layout) == len(self._mesh_layout) and all(a is b for a, b in zip(layout, self._mesh_layout)):
            return
        total = sum(int(np.prod(m.dims)) for m in unique)
        if total > self.mesh_voxels:
            names = ", ".join(repr(m.name) for m in unique)
            raise ValueError(f"MeshSDF {names} need {total} voxels, more than SimConfig.mesh_voxels="
                             f"{self.mesh_voxels}; raise it or coarsen the meshes")
        full = np.zeros(self.mesh_voxels, np.float32)
        offsets, cursor = {}, 0
        for m in unique:
            size = int(np.prod(m.dims))
            full[cursor:cursor + size] = m.values.reshape(-1)
            offsets[id(m)] = cursor
            cursor += size
        self.voxels.from_numpy(full)
        self._mesh_layout, self._mesh_offsets = layout, offsets

    def set_poses(self, poses_prev: np.ndarray, poses_cur: np.ndarray) -> None:
        """Poses (K, 4, 4) at the start and end of the coming substep, K = number of tools."""
        both = self._pose_buffer
        k = len(poses_cur)
        both[0, :k], both[1, :k] = poses_prev, poses_cur
        both[:, k:] = _EYE4  # slots a scene with more tools may have used
        self._upload_poses_fast(both)

    @ti.kernel
    def _upload_table(self, kinds: ti.types.ndarray(dtype=ti.i32, ndim=1), prm: ti.types.ndarray(dtype=ti.f32, ndim=2),
                      offsets: ti.types.ndarray(dtype=ti.i32, ndim=1), dims: ti.types.ndarray(dtype=ti.i32, ndim=2),
                      count: ti.i32):
        """Kinds, parameters and mesh layout of every tool slot in one kernel (four from_numpy calls
        would each compile a kernel of their own in a new process)."""
        ti.loop_config(serialize=True)
        for k in range(self.max_tools):
            self.kind[k] = kinds[k]
            self.mesh_offset[k] = offsets[k]
            for a in ti.static(range(8)):
                self.prm[k][a] = prm[k, a]
            for a in ti.static(range(3)):
                self.mesh_dims[k][a] = dims[k, a]
        self.count[None] = count

    @ti.kernel
    def _upload_poses(self, both: ti.types.ndarray(dtype=ti.f32, ndim=4)):
        ti.loop_config(serialize=True)  # a few tools: a parallel launch would cost more
        for k in range(self.max_tools):
            for a, b in ti.static(ti.ndrange(3, 3)):
                self.rot_prev[k][a, b] = both[0, k, a, b]
                self.rot[k][a, b] = both[1, k, a, b]
            for a in ti.static(range(3)):
                self.pos_prev[k][a] = both[0, k, a, 3]
                self.pos[k][a] = both[1, k, a, 3]

    @ti.kernel
    def eval_sdf(self, k: ti.i32, points: ti.types.ndarray(dtype=ti.f32, ndim=2),
                 out: ti.types.ndarray(dtype=ti.f32, ndim=1)):
        """Signed distance of each world point (M, 3) to tool k, as the solver sees it."""
        for m in range(points.shape[0]):
            out[m] = self.sdf(k, vec3(points[m, 0], points[m, 1], points[m, 2]))

    # --- device side ------------------------------------------------------------------------
    @ti.func
    def local_sdf_grad(self, k, q):
        """Signed distance of local point q to tool k (m) and its gradient (local frame, unit length
        except at degenerate points). One evaluation per kind: analytic for boxes and spheres, the
        derivative of the trilinear interpolant for meshes."""
        kind = self.kind[k]
        prm = self.prm[k]
        d = BIG
        g = vec3(0.0, 1.0, 0.0)
        if kind == KIND_CONTAINER or kind == KIND_BOX:
            # A box, or the container: its outer box less the cavity (open at the top),
            # max(d_outer, -d_cavity), the cavity first. A runtime loop over the boxes keeps one
            # copy of the box code in every kernel that inlines this.
            hx, hz, height, wall = prm[0], prm[1], prm[2], prm[3]
            big = height + 1.0
            container = kind == KIND_CONTAINER
            for part in range(2 if container else 1):
                centre = vec3(0.0, 0.0, 0.0)
                half = vec3(prm[0], prm[1], prm[2])
                if container and part == 0:
                    centre = vec3(0.0, wall + 0.5 * big, 0.0)
                    half = vec3(hx, 0.5 * big, hz)
                elif container:
                    centre = vec3(0.0, 0.5 * height, 0.0)
                    half = vec3(hx + wall, 0.5 * height, hz + wall)
                d_part, g_part = box_sdf_grad(q - centre, half)
                if not container:
                    d, g = d_part, g_part
                elif part == 0:
                    d, g = -d_part, -g_part
                    if d_part < 0 and q[1] <= height:
                        # inside the cavity below the rim the outer box's distance is negative,
                        # below -d_cavity >= 0 (the water in a cup): skip it
                        break
                elif not (d > d_part):
                    d, g = d_part, g_part
        elif kind == KIND_SPHERE:
            r = length(q)
            d = r - prm[0]
            if r > 1e-12:
                g = q / r
        elif kind == KIND_MESH:
            d, g = self.mesh_sdf_grad(k, q)
        return d, g

    @ti.func
    def local_sdf(self, k, q):
        """Signed distance of local point q to tool k (m); for meshes without the gradient, which
        sphere tracing (the renderers) does not need."""
        d = BIG
        if self.kind[k] == KIND_MESH:
            d = self.mesh_sdf(k, q)
        else:
            d, _ = self.local_sdf_grad(k, q)
        return d

    @ti.func
    def mesh_cell(self, k, q):
        """The grid cell of local point q in mesh tool k: its first voxel's index, the fractions
        within it, the grid coordinate before and after clamping to the grid, and the strides."""
        origin = vec3(self.prm[k][0], self.prm[k][1], self.prm[k][2])
        voxel = self.prm[k][3]
        dims = self.mesh_dims[k]
        g = (q - origin) / voxel
        hi = ti.cast(dims, ti.f32) - 1.0 - 1e-4
        gc = ti.max(ti.min(g, hi), 0.0)
        i0 = ti.cast(ti.floor(gc), ti.i32)
        f = gc - ti.cast(i0, ti.f32)
        sy, sx = dims[2], dims[1] * dims[2]
        first = self.mesh_offset[k] + i0[0] * sx + i0[1] * sy + i0[2]
        return first, f, g, gc, voxel, sx, sy

    @ti.func
    def mesh_sdf(self, k, q):
        """The trilinear lookup of mesh tool k at local point q (m), as mesh_sdf_grad's distance."""
        first, f, g, gc, voxel, sx, sy = self.mesh_cell(k, q)
        val = 0.0
        for c in range(8):
            dx, dy, dz, wx, wy, wz = cell_corner(c, f)
            val += wx * wy * wz * self.voxels[first + dx * sx + dy * sy + dz]
        return val + length((g - gc) * voxel)

    @ti.func
    def mesh_sdf_grad(self, k, q):
        first, f, g, gc, voxel, sx, sy = self.mesh_cell(k, q)
        val = 0.0
        grad = vec3(0.0, 0.0, 0.0)
        for c in range(8):  # the cell's corners (runtime loop: compact code in every caller)
            dx, dy, dz, wx, wy, wz = cell_corner(c, f)
            v = self.voxels[first + dx * sx + dy * sy + dz]
            val += wx * wy * wz * v
            grad += v * vec3((2 * dx - 1) * wy * wz, (2 * dy - 1) * wx * wz, (2 * dz - 1) * wx * wy)
        outside = (g - gc) * voxel
        dist_out = length(outside)
        n = grad / ti.max(length(grad), 1e-12)
        if dist_out > 1e-9:
            n += outside / dist_out
            n /= length(n)
        return val + dist_out, n

    @ti.func
    def to_local(self, k, p):
        return rotate_back(self.rot[k], p - self.pos[k])

    @ti.func
    def sdf_normal(self, k, p):
        """Signed distance of world point p to tool k at its current pose, and the outward normal
        (world frame)."""
        d, g = self.local_sdf_grad(k, self.to_local(k, p))
        return d, rotate(self.rot[k], g)

    @ti.func
    def sdf(self, k, p):
        """Signed distance of world point p to tool k at its current pose."""
        return self.local_sdf(k, self.to_local(k, p))

    @ti.func
    def normal(self, k, p):
        """Outward unit normal (world frame) at world point p."""
        _, n = self.sdf_normal(k, p)
        return n

    @ti.func
    def displacement(self, k, p):
        """How far the material point of tool k now at world p moved during this substep."""
        q = self.to_local(k, p)
        return p - (rotate(self.rot_prev[k], q) + self.pos_prev[k])
