"""Video frames with water that looks like water: screen-space fluid rendering, tools as glass.

Only video frames use this (`Renderer.video_frame(camera, style="liquid")`); the observation
images (depth, ids, clouds) come from `Renderer.render`, which this module never changes.

What a frame shows: the water as one smooth surface, tinted by how much water a ray crosses,
reflecting the sky at grazing angles, with a highlight, and refracting what lies behind it; the
tools (cups, ladle) as tinted glass, so the water inside them shows; the ball and the floor
opaque. Stages, one Taichi kernel each, on fields of the Renderer's capacity (the image size and
the particle count are kernel arguments, so a new resolution or scene never recompiles):

1. `splat`: each particle is a sphere of `splat_scale` x its radius. Per pixel its silhouette
   covers: the nearest sphere's depth (an atomic min: exact whatever the thread order) and the
   summed chord length through the spheres, the water's thickness (integer micrometre steps, so
   the sum is the same whatever the order of the atomic adds); and the pixel box of all of them,
   outside which the later stages skip the water.
2. `smooth`, along the rows then along the columns: a bilateral filter of the depth (weights by
   image distance and by depth difference, so separate sheets of water stay apart) and a Gaussian
   of the thickness. The filter width is a world length (`smoothing` particle radii) projected at
   each pixel's depth, so the look does not depend on the resolution.
3. `background`, once per camera: the floor (a checker fading into haze) or the sky per pixel.
4. `trace`: per pixel, only where a ray can meet something that moves (the pixel rectangles that
   the tools' and the ball's bounding boxes project to, the water's box): the ball, and every
   passage of the ray through a tool's solid: exact ray-box and ray-sphere intervals for boxes,
   the walls of containers and spheres; sphere tracing in and out of the SDF for meshes (compiled
   only for scenes that have one). A passage is a glass layer of opacity
   1 - (1 - glass_alpha) exp(-glass_density x path length) raised by Fresnel reflection: a wall
   seen face-on is faint, its rim and edges, seen along the wall, are darker outlines. The layers
   before the water and those behind it are blended separately (their mean colour over what they
   let through, which needs no sorting); those behind, over the opaque scene, are what the water
   refracts. Pixels without water are final here.
5. `shade`, the water's pixels: the normal from the smoothed depth's differences (the one-sided
   difference of smaller depth step, so edges keep their normals), the background behind the water
   sampled at an offset along the normal (refraction) and attenuated by Beer-Lambert absorption of
   the thickness, mixed with the water's own colour by its thickness, Schlick-Fresnel reflection
   of the sky, a Blinn-Phong highlight; the glass before the water over it.

Units: metres, world frame y-up; pixels as in `fluidsim.camera` (row 0 at the top). Colours are
display RGB in 0..1.
"""

import math
from dataclasses import dataclass, fields

import numpy as np
import taichi as ti

from .camera import Camera
from .render import ID_TOOL0, local_bounds
from .sdf import rotate, rotate_back, vec3
from .shapes import KIND_BOX, KIND_CONTAINER, KIND_SPHERE, MeshSDF

_FAR = 1e30                 # depth of a pixel no particle covers
_THICKNESS_UNIT = 1e-6      # m per integer step of the thickness buffer
_MAX_TRACE_STEPS = 160      # sphere-tracing steps per tool and pixel
# where the kernels find the look's numbers in `look_values` (vectors take 3 slots)
(_ABSORPTION, _WATER_COLOUR, _SCATTERING, _MIN_OPACITY, _REFRACTION, _SPECULAR, _SHININESS, _GLASS_ALPHA,
 _GLASS_DENSITY, _GLASS_TINT, _TOLERANCE, _LOOK_SIZE) = 0, 3, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15
_SKY_HORIZON = (0.86, 0.89, 0.93)
_SKY_ZENITH = (0.56, 0.70, 0.88)
_FLOOR_HAZE = 8.0           # m: the floor is half the horizon's colour this far away
_LIGHT = tuple(float(x) for x in np.array([0.35, 0.85, 0.40]) / np.linalg.norm([0.35, 0.85, 0.40]))


@dataclass(frozen=True)
class LiquidLook:
    """The parameters of the liquid style (lengths in metres or particle radii, as named).

    splat_scale: sphere drawn per particle / the particle's radius (> 1 closes the gaps between
    particles). smoothing: std of the depth filter, in particle radii. depth_falloff: depth
    difference (particle radii) beyond which a neighbour is not averaged in. max_filter_px: the
    filter's half-width cap in pixels. absorption: Beer-Lambert coefficients (1/m) per RGB channel
    of what is seen through the water. water_colour, scattering (1/m): the water's own colour and
    how fast it covers the background with thickness. min_opacity: the water's opacity at zero
    thickness (a thin stream still shows). refraction: how far (m, at the water) the background
    shifts per unit of normal tilt. specular, shininess: the highlight. glass_alpha: opacity of a
    glass layer of zero thickness; glass_density (1/m): its growth with the path through the wall;
    glass_tint: 0 white glass .. 1 the tool's colour. trace_tolerance: sphere-tracing hit distance.
    """

    splat_scale: float = 2.0
    smoothing: float = 2.4
    depth_falloff: float = 4.0
    max_filter_px: int = 12
    absorption: tuple[float, float, float] = (6.0, 1.8, 0.7)
    water_colour: tuple[float, float, float] = (0.12, 0.42, 0.82)
    scattering: float = 2.5
    min_opacity: float = 0.2
    refraction: float = 0.02
    specular: float = 0.8
    shininess: float = 120.0
    glass_alpha: float = 0.10
    glass_density: float = 9.0
    glass_tint: float = 0.45
    trace_tolerance: float = 1e-3

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if len(values) != (3 if isinstance(f.default, tuple) else 1) or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0
                    for v in values):
                raise ValueError(f"LiquidLook {f.name} must be {'3 ' if isinstance(f.default, tuple) else ''}"
                                 f"finite number(s) >= 0, got {value!r}")
        if self.splat_scale <= 0 or self.depth_falloff <= 0 or self.trace_tolerance <= 0:
            raise ValueError("LiquidLook splat_scale, depth_falloff and trace_tolerance must be positive")
        if self.glass_alpha > 1 or self.min_opacity > 1 or self.glass_tint > 1:
            raise ValueError("LiquidLook glass_alpha, min_opacity and glass_tint must lie in [0, 1]")


@ti.data_oriented
class LiquidRenderer:
    """Liquid-style RGB frames of the world a `fluidsim.render.Renderer` draws, at its capacity.

    It reads the Renderer's scene (tool table and bounds, particles, ball, palette) and uses its
    ray helpers; build one per Renderer (`Renderer.video_frame` does) and reuse it.
    """

    def __init__(self, renderer, look: LiquidLook | None = None) -> None:
        self.base = renderer
        self.look = look or LiquidLook()
        shape = (renderer.max_height, renderer.max_width)
        self.depth = ti.field(ti.f32, shape=(3,) + shape)       # 0 splatted, 1 row-filtered, 2 smooth
        self.thickness = ti.field(ti.f32, shape=(3,) + shape)   # same layers; layer 0 unused
        self.thickness_raw = ti.field(ti.i32, shape=shape)      # summed chords, _THICKNESS_UNIT steps
        self.behind = ti.Vector.field(3, ti.f32, shape=shape)   # what the water at a pixel refracts
        self.front = ti.Vector.field(4, ti.f32, shape=shape)    # glass before the water: rgb, transmittance
        self.water_seen = ti.field(ti.i32, shape=shape)
        self.water_box = ti.field(ti.i32, shape=4)              # u0, u1, v0, v1 of the splatted pixels
        self.backdrop = ti.Vector.field(4, ti.f32, shape=shape)  # floor or sky: rgb, ray distance
        self._backdrop_for = None                               # the (view, size, floor, far) it shows
        look = self.look
        self.look_values = ti.field(ti.f32, shape=_LOOK_SIZE)   # the look's numbers the kernels read
        self.look_values.from_numpy(np.array(
            [*look.absorption, *look.water_colour, look.scattering, look.min_opacity, look.refraction,
             look.specular, look.shininess, look.glass_alpha, look.glass_density, look.glass_tint,
             look.trace_tolerance], np.float32))
        self.depth.fill(_FAR)  # `trace` resets what a frame used

    def render(self, camera: Camera) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the world as `camera` sees it now, in the liquid style."""
        base = self.base
        base.check_camera(camera, "LiquidRenderer.render")
        w, h = camera.width, camera.height
        base._upload_bounds()
        look = self.look
        view = np.zeros(16, np.float32)                          # R_cw row-major, eye, f, cx, cy
        view[:9] = camera.rotation_world_to_camera.reshape(-1)
        view[9:12] = camera.position
        view[12], (view[13], view[14]) = camera.focal, camera.principal_point
        radius = base.particle_radius * look.splat_scale
        self.splat(base.world.num_particles, w, h, view, radius)
        sigma = look.smoothing * base.particle_radius
        falloff = look.depth_falloff * base.particle_radius
        for axis in (0, 1):
            self.smooth(w, h, axis, float(camera.focal), sigma, falloff, int(look.max_filter_px))
        rgb = np.empty((h, w, 3), np.uint8)
        backdrop = (view.tobytes(), w, h, base.floor, base.far)
        if backdrop != self._backdrop_for:
            self.background(w, h, view, int(base.floor), base.far)
            self._backdrop_for = backdrop
        meshes = any(isinstance(tool, MeshSDF) for tool in base.world.tools)
        self.trace(w, h, view, self._rects(camera), rgb, meshes)
        self.shade(w, h, view, rgb)
        return rgb

    def _rects(self, camera: Camera) -> np.ndarray:
        """(max_tools + 1, 4) int32 pixel rectangles (u0, u1, v0, v1) outside which rays miss
        tool k (row k: its bounding box's projection) or the ball (the last row; empty without
        one); the whole image where the box reaches behind the camera."""
        world, base = self.base.world, self.base
        rects = np.zeros((base.shapes.max_tools + 1, 4), np.int32)
        rects[:, 0] = rects[:, 2] = 1          # empty: u0 > u1
        corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
        boxes = []
        for k, shape in enumerate(world.tools):
            lo, hi = local_bounds(shape)
            pose = world.tool_pose(k)
            boxes.append((k, (lo + corners * (hi - lo)) @ pose[:3, :3].T + pose[:3, 3]))
        if world.has_ball:
            r = 1.01 * world.ball_radius
            boxes.append((base.shapes.max_tools, world.ball_position() + (2 * corners - 1) * r))
        for k, points in boxes:
            uv, z = camera.project(points)
            if np.all(z > 1e-6):
                u0, v0 = np.floor(uv.min(0)).astype(int) - 1
                u1, v1 = np.ceil(uv.max(0)).astype(int) + 1
                rects[k] = np.clip([u0, u1, v0, v1], -1, max(camera.width, camera.height) + 1)
            else:
                rects[k] = (0, camera.width - 1, 0, camera.height - 1)
        return rects

    # --- device side ----------------------------------------------------------------------------
    @ti.func
    def sky(self, d):
        """Sky colour seen along the unit world direction d: horizon below, zenith above."""
        s = ti.min(ti.max(1.6 * d[1], 0.0), 1.0)
        return vec3(*_SKY_HORIZON) * (1.0 - s) + vec3(*_SKY_ZENITH) * s

    @ti.func
    def schlick(self, f0, cos):
        """Schlick's Fresnel reflectance at incidence cosine `cos` for normal reflectance f0."""
        m = 1.0 - cos
        m2 = m * m
        return f0 + (1.0 - f0) * m2 * m2 * m

    @ti.func
    def light(self):
        """Unit direction toward the light (world), the solid style's."""
        return vec3(*_LIGHT)

    @ti.func
    def camera(self, view: ti.template()):
        """(R_cw, eye, f, cx, cy) from the packed view (see `render`)."""
        r_cw = ti.Matrix([[view[0], view[1], view[2]], [view[3], view[4], view[5]], [view[6], view[7], view[8]]])
        return r_cw, vec3(view[9], view[10], view[11]), view[12], view[13], view[14]

    @ti.func
    def look3(self, i):
        return vec3(self.look_values[i], self.look_values[i + 1], self.look_values[i + 2])

    @ti.kernel
    def splat(self, n: ti.i32, w: ti.i32, h: ti.i32, view: ti.types.ndarray(dtype=ti.f32, ndim=1), radius: ti.f32):
        """Per particle sphere: nearest depth and summed chord length on the pixels it covers, and
        the pixel box of them all (the later passes skip the pixels outside it)."""
        self.water_box[0], self.water_box[1], self.water_box[2], self.water_box[3] = w, -1, h, -1
        for i in range(n):
            r_cw, eye, f, cx, cy = self.camera(view)
            c = r_cw @ (self.base.positions[i] - eye)   # camera frame
            dist2 = c.norm_sqr()
            if c[2] > radius and dist2 > radius * radius:
                u_lo, u_hi = self.base.tangent_range(c[0], c[2], radius, f, cx)
                v_lo, v_hi = self.base.tangent_range(c[1], c[2], radius, f, cy)
                u0 = ti.max(ti.cast(ti.floor(u_lo - 0.5), ti.i32), 0)
                u1 = ti.min(ti.cast(ti.ceil(u_hi - 0.5), ti.i32), w - 1)
                v0 = ti.max(ti.cast(ti.floor(v_lo - 0.5), ti.i32), 0)
                v1 = ti.min(ti.cast(ti.ceil(v_hi - 0.5), ti.i32), h - 1)
                c2r = dist2 - radius * radius
                if u0 <= u1 and v0 <= v1:
                    ti.atomic_min(self.water_box[0], u0)
                    ti.atomic_max(self.water_box[1], u1)
                    ti.atomic_min(self.water_box[2], v0)
                    ti.atomic_max(self.water_box[3], v1)
                for v in range(v0, v1 + 1):
                    for u in range(u0, u1 + 1):
                        d = self.base.pixel_ray(u, v, f, cx, cy)
                        a = d.norm_sqr()
                        b = d.dot(c)
                        disc = b * b - a * c2r
                        if disc >= 0.0:
                            z = (b - ti.sqrt(disc)) / a
                            if z < self.depth[0, v, u]:    # the atomic only where this sphere may be nearer
                                ti.atomic_min(self.depth[0, v, u], z)
                            chord = 2.0 * ti.sqrt(disc / a)   # m: the ray's path through the sphere
                            ti.atomic_add(self.thickness_raw[v, u], ti.cast(chord / _THICKNESS_UNIT + 0.5, ti.i32))

    @ti.func
    def in_water_box(self, u, v):
        return self.water_box[0] <= u <= self.water_box[1] and self.water_box[2] <= v <= self.water_box[3]

    @ti.kernel
    def smooth(self, w: ti.i32, h: ti.i32, axis: ti.i32, f: ti.f32, sigma: ti.f32, falloff: ti.f32,
               max_px: ti.i32):
        """One pass of the separable filters along image `axis` (0: rows, from the splat; 1: columns)."""
        src, dst = axis, axis + 1
        for v, u in ti.ndrange(h, w):
            if self.in_water_box(u, v):
                zc = self.depth[src, v, u]
                z_out, t_out = ti.cast(_FAR, ti.f32), 0.0
                if zc < _FAR:
                    s_px = ti.max(f * sigma / zc, 0.5)
                    r = ti.min(ti.cast(2.0 * s_px, ti.i32) + 1, max_px)
                    inv_f2 = 1.0 / (falloff * falloff)
                    # Gaussian weights exp(-k^2 / (2 s^2)) by recurrence: g(k+1) = g(k) q(k), q(k+1) = q(k) q2
                    q2 = ti.exp(-1.0 / (s_px * s_px))
                    g, q = 1.0, ti.exp(-0.5 / (s_px * s_px))
                    zsum, wsum, tsum, gsum = 0.0, 0.0, 0.0, 0.0
                    for k in range(r + 1):
                        for side in ti.static((1, -1)):
                            uu, vv = u + side * k * (1 - axis), v + side * k * axis
                            if (k > 0 or side == 1) and 0 <= uu < w and 0 <= vv < h:
                                gsum += g                        # no water outside the box: thickness 0
                                if self.in_water_box(uu, vv):
                                    z = self.depth[src, vv, uu]
                                    if axis == 0:
                                        tsum += g * ti.cast(self.thickness_raw[vv, uu], ti.f32) * _THICKNESS_UNIT
                                    else:
                                        tsum += g * self.thickness[src, vv, uu]
                                    if z < _FAR:   # range weight (1 - x^2)^2 for x = dz / falloff < 1
                                        x2 = ti.min((z - zc) * (z - zc) * inv_f2, 1.0)
                                        wgt = g * (1.0 - x2) * (1.0 - x2)
                                        zsum += wgt * z
                                        wsum += wgt
                        g *= q
                        q *= q2
                    z_out, t_out = zsum / wsum, tsum / gsum
                self.depth[dst, v, u] = z_out
                self.thickness[dst, v, u] = t_out

    @ti.func
    def slab(self, o, inv_d, centre, half):
        """Entry and exit distances of the ray o + t d (inv_d = 1 / d per axis, inf where d is 0)
        through the box (centre, half), and the outward normal where it enters (one frame);
        entry > exit if it misses."""
        t0, t1 = -1e30, 1e30
        n = vec3(0.0, 0.0, 0.0)
        for a in ti.static(range(3)):
            ta, tb = (centre[a] - half[a] - o[a]) * inv_d[a], (centre[a] + half[a] - o[a]) * inv_d[a]
            near = ti.min(ta, tb)
            if near > t0:
                t0 = near
                n = vec3(0.0, 0.0, 0.0)
                n[a] = -1.0 if inv_d[a] > 0 else 1.0
            t1 = ti.min(t1, ti.max(ta, tb))
        return t0, t1, n

    @ti.func
    def glass_layer(self, k, t_in, t_out, n, d):
        """(premultiplied colour, opacity) of one passage of the ray (unit world direction d)
        through tool k from t_in to t_out, entering through a surface of world normal n."""
        cos = ti.min(ti.abs(n.dot(d)), 1.0)
        alpha0, tint = self.look_values[_GLASS_ALPHA], self.look_values[_GLASS_TINT]
        a = 1.0 - (1.0 - alpha0) * ti.exp(-self.look_values[_GLASS_DENSITY] * (t_out - t_in))
        a += (1.0 - a) * self.schlick(0.04, cos)                  # more reflection at grazing angles
        light = self.light()
        spec = ti.abs(n.dot((light - d).normalized()))
        for _ in ti.static(range(6)):                            # spec^64: a tight highlight
            spec *= spec
        colour = vec3(1.0, 1.0, 1.0) * (1.0 - tint) + self.base.palette[ID_TOOL0 + k] * tint
        return a * colour * (0.55 + 0.45 * ti.abs(n.dot(light))) + 0.5 * spec, a

    @ti.func
    def add_layer(self, acc, c, a, behind):
        """acc (2 x 5: per side r, g, b, sum of opacities, transmittance) with a layer of
        premultiplied colour c and opacity a added to the side before (behind = 0) or after the water."""
        out = acc
        for side in ti.static(range(2)):
            on = (1.0 - behind) if side == 0 else behind
            for ch in ti.static(range(3)):
                out[side, ch] += on * c[ch]
            out[side, 3] += on * a
            out[side, 4] *= 1.0 - on * a
        return out

    @ti.func
    def glass(self, k, eye, d, t_opaque, t_water, meshes: ti.template()):
        """Tool k's glass on the ray before t_opaque, split at t_water: per side (before, after)
        the sum of the layers' premultiplied colours, the sum of their opacities and the product
        of their transmittances (2 x 5). Passages are exact for boxes, the walls of containers
        (one passage per wall) and spheres; meshes are sphere traced in and out of their SDF
        within their bounding box, in the kernel compiled with `meshes` (scenes without a mesh
        run the one without that code, which is faster for it)."""
        shapes = self.base.shapes
        tol = self.look_values[_TOLERANCE]
        acc = ti.Matrix([[0.0, 0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0, 1.0]])
        kind = shapes.kind[k]
        if kind == KIND_CONTAINER or kind == KIND_BOX or kind == KIND_SPHERE:
            prm = shapes.prm[k]
            rot = shapes.rot[k]
            ol = rotate_back(rot, eye - shapes.pos[k])           # the ray in the tool's frame
            dl = rotate_back(rot, d)
            inv_d = vec3(1.0, 1.0, 1.0) / ti.select(ti.abs(dl) < 1e-12, 1e-12, dl)
            parts = 1
            if kind == KIND_CONTAINER:
                parts = 5
            for part in range(parts):
                centre, half = vec3(0.0, 0.0, 0.0), vec3(prm[0], prm[1], prm[2])
                if kind == KIND_CONTAINER:                       # floor, walls -x, +x, -z, +z
                    hx, hz, height, wall = prm[0], prm[1], prm[2], prm[3]
                    ox, oz, hw = hx + wall, hz + wall, 0.5 * (height - wall)
                    centre, half = vec3(0.0, 0.5 * wall, 0.0), vec3(ox, 0.5 * wall, oz)
                    if part == 1 or part == 2:
                        centre = vec3((ox - 0.5 * wall) * (2 * part - 3), wall + hw, 0.0)
                        half = vec3(0.5 * wall, hw, oz)
                    elif part >= 3:
                        centre = vec3(0.0, wall + hw, (oz - 0.5 * wall) * (2 * part - 7))
                        half = vec3(hx, hw, 0.5 * wall)
                a0, a1, nl = 1.0, -1.0, vec3(0.0, 0.0, 0.0)
                if kind == KIND_SPHERE:
                    a0, a1 = self.base.ray_sphere(ol, dl, centre, prm[0])
                    nl = (ol + a0 * dl).normalized()
                else:
                    a0, a1, nl = self.slab(ol, inv_d, centre, half)
                if a0 < 0.0:
                    a0, nl = 0.0, -dl                            # starts inside: faces the camera
                a1 = ti.min(a1, t_opaque)
                if a0 < a1:
                    c, a = self.glass_layer(k, a0, a1, rotate(rot, nl), d)
                    acc = self.add_layer(acc, c, a, ti.select(a0 < t_water, 0.0, 1.0))
        elif ti.static(meshes):
            t0, t1 = self.base.ray_box_local(k, eye, d)
            t_lo, t_hi = ti.max(t0, 0.0), ti.min(t1, t_opaque)
            if t0 > t1:                                          # misses the bounding box
                t_hi = t_lo
            gap = 6.0 * tol                                      # passages closer than this are one
            t = t_lo
            state = 0                                            # 0 outside, 1 inside, 2 just left
            t_in, t_out = t, t
            n_in = -d
            for _ in range(_MAX_TRACE_STEPS):
                done = t >= t_hi
                s = 1.0
                if not done:
                    s = shapes.sdf(k, eye + t * d)
                if state == 1 and (s > -tol or done):
                    state, t_out = 2, ti.min(t, t_hi)
                elif state != 1 and not done and s < tol:
                    if state == 0:
                        t_in = t
                        s_in, n_hit = shapes.sdf_normal(k, eye + t * d)
                        n_in = n_hit
                        if t <= t_lo:
                            n_in = -d
                    state = 1
                if state == 2 and (done or t - t_out > gap):
                    state = 0
                    c, a = self.glass_layer(k, t_in, t_out, n_in, d)
                    acc = self.add_layer(acc, c, a, ti.select(t_in < t_water, 0.0, 1.0))
                if done:
                    break
                t += ti.max(ti.abs(s), tol)
        return acc

    @ti.kernel
    def background(self, w: ti.i32, h: ti.i32, view: ti.types.ndarray(dtype=ti.f32, ndim=1), floor: ti.i32,
                   far: ti.f32):
        """Per pixel, what lies behind everything that moves: the floor (its ray distance and
        colour) or the sky (distance `far`). The same for every frame of one camera."""
        for v, u in ti.ndrange(h, w):
            r_cw, eye, f, cx, cy = self.camera(view)
            d_cam = self.base.pixel_ray(u, v, f, cx, cy)
            inv_len = 1.0 / d_cam.norm()
            d = (r_cw.transpose() @ d_cam) * inv_len            # unit world direction
            t_floor = far
            colour = self.sky(d)
            if floor != 0 and eye[1] > 0.0 and d[1] < 0.0:
                t = -eye[1] / d[1]                               # the floor reaches the horizon
                t_floor = t
                p = eye + t * d
                cell = ti.cast(ti.floor(p[0] * 10.0), ti.i32) + ti.cast(ti.floor(p[2] * 10.0), ti.i32)
                # the 0.1 m checker fades where a pixel covers a good part of a cell (no moire)
                footprint = t * inv_len / (f * ti.max(-d[1], 1e-3))
                contrast = ti.min(ti.max(2.0 - footprint / 0.02, 0.0), 1.0)
                odd = ti.cast(cell & 1, ti.f32)                  # 1 on the darker squares
                shade = (0.35 + 0.65 * self.light()[1]) * (0.925 - 0.075 * contrast * (2.0 * odd - 1.0))
                haze = t / (t + _FLOOR_HAZE)
                colour = self.base.palette[1] * shade * (1.0 - haze) + vec3(*_SKY_HORIZON) * haze
            self.backdrop[v, u] = ti.Vector([colour[0], colour[1], colour[2], t_floor])

    @ti.kernel
    def trace(self, w: ti.i32, h: ti.i32, view: ti.types.ndarray(dtype=ti.f32, ndim=1),
              rects: ti.types.ndarray(dtype=ti.i32, ndim=2), rgb: ti.types.ndarray(dtype=ti.u8, ndim=3),
              meshes: ti.template()):
        """Per pixel: the backdrop, the ball, the tools' glass before and behind the water.
        rects[k]: the pixel rectangle (u0, u1, v0, v1) outside which rays miss tool k (k <
        max_tools) or the ball (k = max_tools). Writes the pixels without water into rgb and
        clears the splat buffers (`smooth` has read them)."""
        n_tools = self.base.shapes.count[None]
        for v, u in ti.ndrange(h, w):
            back = self.backdrop[v, u]
            colour = vec3(back[0], back[1], back[2])
            t_opaque = back[3]
            in_box = self.in_water_box(u, v)
            ball = self.base.shapes.max_tools
            in_ball = rects[ball, 0] <= u <= rects[ball, 1] and rects[ball, 2] <= v <= rects[ball, 3]
            in_tool = False
            for k in range(n_tools):
                if rects[k, 0] <= u <= rects[k, 1] and rects[k, 2] <= v <= rects[k, 3]:
                    in_tool = True
            seen = 0
            behind = colour
            if in_box or in_ball or in_tool:
                r_cw, eye, f, cx, cy = self.camera(view)
                d_cam = self.base.pixel_ray(u, v, f, cx, cy)
                inv_len = 1.0 / d_cam.norm()
                d = (r_cw.transpose() @ d_cam) * inv_len        # unit world direction
                if in_ball:
                    c = self.base.ball.center[None]
                    t0, t1 = self.base.ray_sphere(eye, d, c, self.base.ball.radius[None])
                    if t0 <= t1 and t0 > 0.0 and t0 < t_opaque:
                        t_opaque = t0
                        n = (eye + t0 * d - c).normalized()
                        hv = (self.light() - d).normalized()
                        colour = self.base.palette[3] * (0.35 + 0.65 * ti.max(n.dot(self.light()), 0.0)) \
                            + 0.35 * ti.max(n.dot(hv), 0.0) ** 40
                # the water's front surface, seen unless the opaque scene is nearer
                t_water = ti.cast(_FAR, ti.f32)
                if in_box:
                    zw = self.depth[2, v, u]
                    if zw < _FAR and zw / inv_len < t_opaque:
                        t_water = zw / inv_len
                # the tools' glass before the opaque scene, before and behind the water
                acc = ti.Matrix([[0.0, 0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0, 1.0]])
                if in_tool:
                    for k in range(n_tools):
                        if rects[k, 0] <= u <= rects[k, 1] and rects[k, 2] <= v <= rects[k, 3]:
                            a = self.glass(k, eye, d, t_opaque, t_water, meshes)
                            for side in ti.static(range(2)):
                                for ch in ti.static(range(4)):
                                    acc[side, ch] += a[side, ch]
                                acc[side, 4] *= a[side, 4]
                # Layers in any order: their mean colour covers what they hide by 1 - their
                # transmittance (weighted-average blending; exact for one layer, close for similar ones).
                for side in ti.static(range(2)):
                    if acc[side, 3] > 0.0:
                        scale = (1.0 - acc[side, 4]) / acc[side, 3]
                        for ch in ti.static(range(3)):
                            acc[side, ch] *= scale
                behind = vec3(acc[1, 0], acc[1, 1], acc[1, 2]) + acc[1, 4] * colour
                if t_water < _FAR:                               # `shade` draws the water's pixels
                    seen = 1
                    self.front[v, u] = ti.Vector([acc[0, 0], acc[0, 1], acc[0, 2], acc[0, 4]])
                else:                                            # no water: all the glass is behind it
                    behind = vec3(acc[0, 0], acc[0, 1], acc[0, 2]) + acc[0, 4] * behind
            self.behind[v, u] = behind
            self.water_seen[v, u] = seen
            if seen == 0:
                self.write_rgb(rgb, v, u, behind)
            if in_box:                                           # ready for the next frame's splat
                self.depth[0, v, u] = _FAR
                self.thickness_raw[v, u] = 0

    @ti.func
    def water_point(self, u, v, f, cx, cy):
        """Camera-frame point of the smoothed water surface at pixel (u, v) (z = _FAR if none)."""
        return self.depth[2, v, u] * self.base.pixel_ray(u, v, f, cx, cy)

    @ti.func
    def surface_step(self, u, v, du, dv, w, h, f, cx, cy):
        """One-sided difference of the water surface at (u, v) along (du, dv): the side of smaller
        depth step, so a pixel at the water's edge takes its normal from the water, not the gap."""
        p = self.water_point(u, v, f, cx, cy)
        step = vec3(0.0, 0.0, 0.0)
        best = ti.cast(_FAR, ti.f32)
        for side in ti.static((1, -1)):
            uu, vv = u + side * du, v + side * dv
            if self.in_water_box(uu, vv) and self.depth[2, vv, uu] < _FAR:
                q = self.water_point(uu, vv, f, cx, cy)
                dz = ti.abs(q[2] - p[2])
                if dz < best:
                    best = dz
                    step = (q - p) * side
        if best >= _FAR:                                         # no water beside: face the camera
            step = vec3(du * p[2] / f, dv * p[2] / f, 0.0)
        return step

    @ti.kernel
    def shade(self, w: ti.i32, h: ti.i32, view: ti.types.ndarray(dtype=ti.f32, ndim=1),
              rgb: ti.types.ndarray(dtype=ti.u8, ndim=3)):
        """The water's pixels: the water over what it refracts, the glass in front of it."""
        for v, u in ti.ndrange(h, w):
            if self.water_seen[v, u] != 0:
                r_cw, eye, f, cx, cy = self.camera(view)
                lv = ti.static(self.look_values)
                zc = self.depth[2, v, u]
                dx = self.surface_step(u, v, 1, 0, w, h, f, cx, cy)
                dy = self.surface_step(u, v, 0, 1, w, h, f, cx, cy)
                n_cam = -dx.cross(dy).normalized()               # toward the camera
                n = r_cw.transpose() @ n_cam
                d = (r_cw.transpose() @ self.base.pixel_ray(u, v, f, cx, cy)).normalized()
                cos = ti.min(ti.max(-n.dot(d), 0.0), 1.0)
                thick = self.thickness[2, v, u]
                # refraction: the background shifted along the normal's image-plane tilt
                shift = lv[_REFRACTION] * f / zc
                su = ti.min(ti.max(ti.cast(ti.round(u + n_cam[0] * shift), ti.i32), 0), w - 1)
                sv = ti.min(ti.max(ti.cast(ti.round(v + n_cam[1] * shift), ti.i32), 0), h - 1)
                seen_through = self.behind[sv, su] * ti.exp(-self.look3(_ABSORPTION) * thick)
                lit = self.look3(_WATER_COLOUR) * (0.55 + 0.45 * ti.max(n.dot(self.light()), 0.0))
                body = 1.0 - (1.0 - lv[_MIN_OPACITY]) * ti.exp(-lv[_SCATTERING] * thick)
                water = seen_through * (1.0 - body) + lit * body
                fresnel = self.schlick(0.02, cos)
                reflected = self.sky(d - 2.0 * d.dot(n) * n)
                hv = (self.light() - d).normalized()
                water = water * (1.0 - fresnel) + reflected * fresnel \
                    + lv[_SPECULAR] * ti.max(n.dot(hv), 0.0) ** lv[_SHININESS]
                fr = self.front[v, u]
                self.write_rgb(rgb, v, u, vec3(fr[0], fr[1], fr[2]) + fr[3] * water)

    @ti.func
    def write_rgb(self, rgb: ti.template(), v, u, colour):
        for ch in ti.static(range(3)):
            rgb[v, u, ch] = ti.cast(ti.min(ti.max(colour[ch], 0.0), 1.0) * 255.0 + 0.5, ti.u8)
