"""Depth, object-id and RGB images of a World seen by one `Camera`, in Taichi kernels.

What is drawn: the kinematic tools by sphere tracing their SDFs (`fluidsim.sdf.ShapeTable`, the
geometry the solver collides with; rays skip a tool whose bounding box they miss), the floating
ball as an analytic sphere, the fluid particles as spheres of `particle_radius` (so water hides
what is behind it), and optionally the floor plane y = 0. Nothing else (the world box is invisible).

Outputs, all (H, W) with row 0 at the top (pixel convention of `fluidsim.camera`):
- depth: float32, metres along the optical axis (camera z) of the surface seen at the pixel
  centre; background pixels (no surface within `far`) hold `BACKGROUND_DEPTH` = 0.
- ids: int32 object ids: `ID_BACKGROUND` = 0, `ID_FLOOR` = 1, `ID_FLUID` = 2, `ID_BALL` = 3, and
  tool k (World tool index) = `tool_id(k)` = 4 + k.
- rgb: uint8 (H, W, 3), Lambert + ambient shading under a fixed light, one colour per object.

Video frames (`video_frame`) come in one of `VIDEO_STYLES`: "solid", the rgb image above, or
"liquid" (`fluidsim.liquid`): the water as a smooth refracting surface, the tools as glass.

Stages (one kernel each): `splat_particles` (per particle: exact ray-sphere depth on the pixels its
silhouette covers, depth-tested with a 64-bit atomic min over (depth bits, particle index), so the
result does not depend on thread order), `trace_solids` (per pixel: floor, ball, then the tools,
each ray stopping at the water already splatted) and `compose` (per pixel: nearest of solid and
fluid, shading, writing the numpy outputs). `far` bounds the solids and the floor only.
Fields have a fixed capacity (max_width x max_height); the image size is a kernel argument, so
changing the resolution or the scene never recompiles.
"""

from dataclasses import dataclass

import numpy as np
import taichi as ti

from .camera import Camera
from .sdf import ShapeTable, vec3
from .shapes import Box, BoxContainer, MeshSDF, Shape, Sphere

ID_BACKGROUND, ID_FLOOR, ID_FLUID, ID_BALL, ID_TOOL0 = 0, 1, 2, 3, 4
BACKGROUND_DEPTH = 0.0
_NAMES = {ID_BACKGROUND: "background", ID_FLOOR: "floor", ID_FLUID: "fluid", ID_BALL: "ball"}

# Colours (linear 0..1): floor grey, fluid blue, ball orange, then one per tool index.
_BASE_COLOURS = [(0.62, 0.64, 0.66), (0.16, 0.45, 0.92), (0.98, 0.55, 0.10)]
_TOOL_COLOURS = [(0.85, 0.22, 0.22), (0.25, 0.72, 0.30), (0.62, 0.35, 0.80), (0.90, 0.80, 0.20),
                 (0.20, 0.75, 0.78), (0.85, 0.45, 0.65), (0.55, 0.45, 0.30), (0.45, 0.55, 0.60)]
_SKY = (0.80, 0.86, 0.92)
VIDEO_STYLES = ("liquid", "solid")   # the looks of `Renderer.video_frame`
_EMPTY_KEY = 0x7FFFFFFFFFFFFFFF  # no particle covers the pixel
_MAX_TRACE_STEPS = 128


def tool_id(k: int) -> int:
    """Object id of World tool index k in the id image."""
    return ID_TOOL0 + int(k)


def object_name(object_id: int) -> str:
    """Readable name of an object id ("tool 1", "fluid", ...)."""
    return _NAMES.get(int(object_id), f"tool {int(object_id) - ID_TOOL0}")


@dataclass
class Frame:
    """One rendered view. depth (H, W) float32 m (0 = background); ids (H, W) int32; rgb (H, W, 3)
    uint8 or None; `camera` that made it. Points are recovered with `camera.backproject`."""

    depth: np.ndarray
    ids: np.ndarray
    rgb: np.ndarray | None
    camera: Camera

    @property
    def sees_nothing(self) -> bool:
        """True when every pixel is background (the camera points away from the scene)."""
        return not np.any(self.ids != ID_BACKGROUND)

    def pixel_count(self, object_id: int) -> int:
        """How many pixels show `object_id`."""
        return int(np.count_nonzero(self.ids == object_id))


@ti.data_oriented
class Renderer:
    """Renders one World's solver (its tools, ball and particles). Reuse one per solver.

    world: a `fluidsim.World`; the renderer reads its solver's fields at every `render` call, so
    it stays valid across `world.clear()` and new scenes. max_width, max_height: capacity (pixels).
    particle_radius: radius (m) of the sphere drawn per fluid particle (default: half the rest
    spacing, the particle's own radius). floor: draw the plane y = 0. far: nothing beyond this
    distance (m) along a ray is drawn. hit_tolerance: sphere-tracing stop distance (m); a final
    Newton step on the SDF along the ray then lands on the surface (exact for planes).
    """

    def __init__(self, world, max_width: int = 256, max_height: int = 256, particle_radius: float | None = None,
                 floor: bool = True, far: float = 10.0, hit_tolerance: float = 1e-4) -> None:
        for name, value in (("max_width", max_width), ("max_height", max_height)):
            if not (isinstance(value, (int, np.integer)) and value >= 1):
                raise ValueError(f"Renderer {name} must be a positive integer, got {value!r}")
        radius = 0.5 * world.cfg.spacing if particle_radius is None else float(particle_radius)
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"Renderer particle_radius must be positive, got {particle_radius!r}")
        if not (np.isfinite(far) and far > 0):
            raise ValueError(f"Renderer far must be positive, got {far!r}")
        self.world = world
        self.shapes: ShapeTable = world.solver.shapes
        self.positions = world.solver.x        # particle positions; the first num_particles are live
        self.ball = world.solver.ball
        self.max_width, self.max_height = int(max_width), int(max_height)
        self.particle_radius = radius
        self.floor = bool(floor)
        self.far = float(far)
        self.hit_tolerance = float(hit_tolerance)
        shape = (self.max_height, self.max_width)
        self.solid_depth = ti.field(ti.f32, shape=shape)   # camera z of the nearest solid (far if none)
        self.solid_id = ti.field(ti.i32, shape=shape)
        self.solid_normal = ti.Vector.field(3, ti.f32, shape=shape)  # world frame
        self.fluid_key = ti.field(ti.i64, shape=shape)     # (depth bits << 32) | particle index
        self.bound_lo = ti.Vector.field(3, ti.f32, shape=self.shapes.max_tools)  # local-frame AABB
        self.bound_hi = ti.Vector.field(3, ti.f32, shape=self.shapes.max_tools)
        n_colours = ID_TOOL0 + max(len(_TOOL_COLOURS), self.shapes.max_tools)
        self.palette = ti.Vector.field(3, ti.f32, shape=n_colours)
        colours = [_SKY] + _BASE_COLOURS + [_TOOL_COLOURS[k % len(_TOOL_COLOURS)]
                                            for k in range(n_colours - ID_TOOL0)]
        self.palette.from_numpy(np.asarray(colours, np.float32))
        self._bounds_for: tuple = ()
        self._liquid = None   # the liquid-style renderer, built on first use
        self.fluid_key.from_numpy(np.full(shape, _EMPTY_KEY, np.int64))  # `compose` resets what a frame used

    # --- host side ------------------------------------------------------------------------------
    def check_camera(self, camera, caller: str) -> None:
        """Refuse what is not a Camera, or a camera larger than this renderer's image buffers."""
        if not isinstance(camera, Camera):
            raise TypeError(f"{caller} expects a fluidsim.camera.Camera, got {type(camera).__name__}")
        if camera.width > self.max_width or camera.height > self.max_height:
            raise ValueError(f"camera is {camera.width}x{camera.height} pixels, more than this renderer's capacity "
                             f"{self.max_width}x{self.max_height}; build the Renderer with larger max_width/max_height")

    def render(self, camera: Camera, rgb: bool = True, fluid: bool = True) -> Frame:
        """Render the world as `camera` sees it now. rgb=False skips the colour image; fluid=False
        leaves the particles out (solids are seen through the water)."""
        self.check_camera(camera, "Renderer.render")
        w, h = camera.width, camera.height
        self._upload_bounds()
        world = self.world
        rot = camera.rotation_world_to_camera.astype(np.float32)
        pos = np.asarray(camera.position, np.float32)
        f = np.float32(camera.focal)
        cx, cy = camera.principal_point
        r_cw = ti.Matrix(rot.tolist())
        eye = ti.Vector(pos.tolist())
        self.splat_particles(world.num_particles if fluid else 0, w, h, r_cw, eye, f, cx, cy, self.particle_radius)
        self.trace_solids(w, h, r_cw, eye, f, cx, cy, int(self.floor), self.far, self.hit_tolerance)
        depth = np.empty((h, w), np.float32)
        ids = np.empty((h, w), np.int32)
        colour = np.empty((h, w, 3), np.uint8) if rgb else np.empty((1, 1, 3), np.uint8)
        self.compose(w, h, r_cw, eye, f, cx, cy, self.particle_radius, int(rgb), depth, ids, colour)
        return Frame(depth=depth, ids=ids, rgb=colour if rgb else None, camera=camera)

    def video_frame(self, camera: Camera, style: str = "liquid") -> np.ndarray:
        """(H, W, 3) uint8 RGB of the world as `camera` sees it, in a style of VIDEO_STYLES."""
        if style == "solid":
            return self.render(camera, rgb=True).rgb
        if style == "liquid":
            if self._liquid is None:
                from .liquid import LiquidRenderer
                self._liquid = LiquidRenderer(self)
            return self._liquid.render(camera)
        raise ValueError(f"unknown video style {style!r}; valid styles: {', '.join(VIDEO_STYLES)}")

    def _upload_bounds(self) -> None:
        tools = tuple(self.world.tools)
        # Holding the shapes themselves (not their ids) so a freed shape's id cannot be reused.
        if len(tools) != len(self._bounds_for) or any(a is not b for a, b in zip(tools, self._bounds_for)):
            lo = np.zeros((self.shapes.max_tools, 3), np.float32)
            hi = np.zeros((self.shapes.max_tools, 3), np.float32)
            for k, shape in enumerate(tools):
                lo[k], hi[k] = local_bounds(shape)
            self.bound_lo.from_numpy(lo)
            self.bound_hi.from_numpy(hi)
            self._bounds_for = tools

    # --- device side ----------------------------------------------------------------------------
    @ti.func
    def pixel_ray(self, u, v, f, cx, cy):
        """Camera-frame direction through the centre of pixel (u, v), scaled to z = 1."""
        return vec3((ti.cast(u, ti.f32) + 0.5 - cx) / f, (ti.cast(v, ti.f32) + 0.5 - cy) / f, 1.0)

    @ti.func
    def ray_sphere(self, o, d, c, r):
        """Entry and exit distances of the unit ray o + t d through sphere (c, r); entry > exit if missed."""
        oc = o - c
        b = oc.dot(d)
        disc = b * b - (oc.norm_sqr() - r * r)
        t0, t1 = 1.0, -1.0
        if disc >= 0.0:
            s = ti.sqrt(disc)
            t0, t1 = -b - s, -b + s
        return t0, t1

    @ti.func
    def ray_box_local(self, k, o, d):
        """Entry and exit distances of the unit world ray o + t d through tool k's local AABB (slabs)."""
        rot_t = self.shapes.rot[k].transpose()
        ol = rot_t @ (o - self.shapes.pos[k])
        dl = rot_t @ d
        t0, t1 = -1e30, 1e30
        for a in ti.static(range(3)):
            lo, hi = self.bound_lo[k][a], self.bound_hi[k][a]
            if ti.abs(dl[a]) < 1e-12:
                if ol[a] < lo or ol[a] > hi:
                    t0, t1 = 1.0, -1.0
            else:
                inv = 1.0 / dl[a]
                ta, tb = (lo - ol[a]) * inv, (hi - ol[a]) * inv
                t0 = ti.max(t0, ti.min(ta, tb))
                t1 = ti.min(t1, ti.max(ta, tb))
        return t0, t1

    @ti.kernel
    def trace_solids(self, w: ti.i32, h: ti.i32, r_cw: ti.types.matrix(3, 3, ti.f32), eye: ti.types.vector(3, ti.f32),
                     f: ti.f32, cx: ti.f32, cy: ti.f32, floor: ti.i32, far: ti.f32, tol: ti.f32):
        """Nearest solid per pixel: floor plane, analytic ball, then sphere tracing of each tool."""
        for v, u in ti.ndrange(h, w):
            d_cam = self.pixel_ray(u, v, f, cx, cy)
            inv_len = 1.0 / d_cam.norm()
            d = (r_cw.transpose() @ d_cam) * inv_len  # unit world direction
            best_t = far                               # distance along the unit ray
            key = self.fluid_key[v, u]
            if key != ti.i64(_EMPTY_KEY):  # no solid behind the water can show: stop there
                best_t = ti.min(best_t, ti.bit_cast(ti.cast(key >> 32, ti.i32), ti.f32) / inv_len)
            best_id = ID_BACKGROUND
            best_n = vec3(0.0, 0.0, 0.0)
            if floor != 0 and eye[1] > 0.0 and d[1] < 0.0:
                t = -eye[1] / d[1]
                if t < best_t:
                    best_t, best_id, best_n = t, ID_FLOOR, vec3(0.0, 1.0, 0.0)
            if self.ball.active[None] != 0:
                c = self.ball.center[None]
                t0, t1 = self.ray_sphere(eye, d, c, self.ball.radius[None])
                if t0 <= t1 and t0 > 0.0 and t0 < best_t:
                    best_t, best_id = t0, ID_BALL
                    best_n = (eye + t0 * d - c).normalized()
            for k in range(self.shapes.count[None]):
                t0, t1 = self.ray_box_local(k, eye, d)
                t_end = ti.min(t1, best_t)
                t = ti.max(t0, 0.0)
                if t0 <= t1 and t < t_end:
                    hit = 0
                    s = 0.0
                    for _ in range(_MAX_TRACE_STEPS):
                        s = self.shapes.sdf(k, eye + t * d)
                        if s < tol:
                            hit = 1
                            break
                        t += s
                        if t >= t_end:
                            break
                    if hit == 0 and t < t_end and s < 10.0 * tol:
                        hit = 1  # ran out of steps right at a grazing surface
                    if hit != 0:
                        # Newton steps along the ray onto the zero level set (exact for planes);
                        # skipped at grazing incidence, where the traced point is already within tol.
                        s, n = self.shapes.sdf_normal(k, eye + t * d)
                        for _ in range(2):
                            cos = n.dot(d)
                            if cos < -0.05:
                                t -= s / cos
                                s, n = self.shapes.sdf_normal(k, eye + t * d)
                        if t < best_t:
                            best_t, best_id, best_n = t, ID_TOOL0 + k, n
            self.solid_depth[v, u] = best_t * inv_len  # camera z = distance x cos(angle to the axis)
            self.solid_id[v, u] = best_id
            self.solid_normal[v, u] = best_n

    @ti.kernel
    def splat_particles(self, n: ti.i32, w: ti.i32, h: ti.i32, r_cw: ti.types.matrix(3, 3, ti.f32),
                        eye: ti.types.vector(3, ti.f32), f: ti.f32, cx: ti.f32, cy: ti.f32, radius: ti.f32):
        """Each particle's sphere: exact depth at the pixel centres inside its silhouette, depth-tested."""
        for i in range(n):
            c = r_cw @ (self.positions[i] - eye)   # camera frame
            dist2 = c.norm_sqr()
            if c[2] > radius and dist2 > radius * radius:
                # Silhouette bounds from the tangent lines in the xz and yz planes (exact for a sphere).
                u_lo, u_hi = self.tangent_range(c[0], c[2], radius, f, cx)
                v_lo, v_hi = self.tangent_range(c[1], c[2], radius, f, cy)
                u0 = ti.max(ti.cast(ti.floor(u_lo - 0.5), ti.i32), 0)
                u1 = ti.min(ti.cast(ti.ceil(u_hi - 0.5), ti.i32), w - 1)
                v0 = ti.max(ti.cast(ti.floor(v_lo - 0.5), ti.i32), 0)
                v1 = ti.min(ti.cast(ti.ceil(v_hi - 0.5), ti.i32), h - 1)
                c2r = dist2 - radius * radius
                for v in range(v0, v1 + 1):
                    for u in range(u0, u1 + 1):
                        d = self.pixel_ray(u, v, f, cx, cy)
                        a = d.norm_sqr()
                        b = d.dot(c)
                        disc = b * b - a * c2r
                        if disc >= 0.0:
                            z = (b - ti.sqrt(disc)) / a  # d has z = 1, so the ray parameter is the depth
                            key = (ti.cast(ti.bit_cast(z, ti.i32), ti.i64) << 32) | ti.cast(i, ti.i64)
                            ti.atomic_min(self.fluid_key[v, u], key)

    @ti.func
    def tangent_range(self, x, z, r, f, c0):
        """Continuous pixel range covered by a circle (x, z, r) in one image axis (needs x^2+z^2 > r^2)."""
        dist = ti.sqrt(x * x + z * z)
        alpha = ti.atan2(x, z)
        beta = ti.asin(ti.min(r / dist, 1.0))
        lo = ti.max(alpha - beta, -1.5)  # clamp near +-90 degrees: the sphere is at the image edge
        hi = ti.min(alpha + beta, 1.5)
        return f * ti.tan(lo) + c0, f * ti.tan(hi) + c0

    @ti.kernel
    def compose(self, w: ti.i32, h: ti.i32, r_cw: ti.types.matrix(3, 3, ti.f32), eye: ti.types.vector(3, ti.f32),
                f: ti.f32, cx: ti.f32, cy: ti.f32, radius: ti.f32, want_rgb: ti.i32,
                depth: ti.types.ndarray(dtype=ti.f32, ndim=2), ids: ti.types.ndarray(dtype=ti.i32, ndim=2),
                rgb: ti.types.ndarray(dtype=ti.u8, ndim=3)):
        """Nearest of solid and fluid per pixel into the outputs; shading when asked."""
        light = vec3(0.35, 0.85, 0.40).normalized()
        for v, u in ti.ndrange(h, w):
            z = self.solid_depth[v, u]
            obj = self.solid_id[v, u]
            n = self.solid_normal[v, u]
            key = self.fluid_key[v, u]
            self.fluid_key[v, u] = ti.i64(_EMPTY_KEY)  # ready for the next frame's splat
            if key != ti.i64(_EMPTY_KEY):
                zf = ti.bit_cast(ti.cast(key >> 32, ti.i32), ti.f32)
                if obj == ID_BACKGROUND or zf < z:
                    i = ti.cast(key & ti.i64(0xFFFFFFFF), ti.i32)
                    z, obj = zf, ID_FLUID
                    hit_cam = zf * self.pixel_ray(u, v, f, cx, cy)
                    n = r_cw.transpose() @ ((hit_cam - r_cw @ (self.positions[i] - eye)) / radius)
            if obj == ID_BACKGROUND:
                z = ti.cast(BACKGROUND_DEPTH, ti.f32)
            depth[v, u] = z
            ids[v, u] = obj
            if want_rgb != 0:
                col = self.palette[obj]
                if obj != ID_BACKGROUND:
                    shade = 0.35 + 0.65 * ti.max(n.dot(light), 0.0)
                    if obj == ID_FLOOR:  # 0.1 m checker, so the floor reads as a plane
                        p = eye + z * (r_cw.transpose() @ self.pixel_ray(u, v, f, cx, cy))
                        cell = ti.cast(ti.floor(p[0] * 10.0), ti.i32) + ti.cast(ti.floor(p[2] * 10.0), ti.i32)
                        if cell % 2 != 0:
                            shade *= 0.85
                    col = col * shade
                for ch in ti.static(range(3)):
                    rgb[v, u, ch] = ti.cast(ti.min(ti.max(col[ch], 0.0), 1.0) * 255.0 + 0.5, ti.u8)


def local_bounds(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (lo, hi) in the shape's own frame that contains the solid, with slack for
    float32 poses and the voxel SDF of meshes; rays that miss it skip the tool."""
    if isinstance(shape, BoxContainer):
        half = shape.outer_half
        lo, hi = np.array([-half[0], 0.0, -half[2]]), np.array([half[0], shape.height, half[2]])
    elif isinstance(shape, Box):
        hi = np.asarray(shape.half_extents, float)
        lo = -hi
    elif isinstance(shape, Sphere):
        hi = np.full(3, shape.radius)
        lo = -hi
    elif isinstance(shape, MeshSDF):
        lo, hi = np.asarray(shape.mesh.bounds[0], float), np.asarray(shape.mesh.bounds[1], float)
        lo, hi = lo - shape.voxel_size, hi + shape.voxel_size
    else:
        r = shape.bounding_radius()
        lo, hi = np.full(3, -r), np.full(3, r)
    slack = 1e-3 + 1e-3 * float(np.max(hi - lo))
    return lo - slack, hi + slack


_RENDERERS: dict = {}


def renderer_for(world, max_width: int = 256, max_height: int = 256, **options) -> Renderer:
    """The Renderer of `world`'s solver for this capacity and options, built once and reused
    (World shares one solver per capacity set, so this also shares kernels across Worlds)."""
    key = (id(world.solver), int(max_width), int(max_height), tuple(sorted(options.items())))
    r = _RENDERERS.get(key)
    if r is None or r.world.solver is not world.solver:
        r = _RENDERERS[key] = Renderer(world, max_width, max_height, **options)
    r.world = world
    return r
