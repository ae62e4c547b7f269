"""fluidsim.render + fluidsim.pointcloud on real scenes: geometry of the depth image, occlusion,
segmentation, the cloud variants and bad input. One World and one 128x128 Renderer for the file."""
import numpy as np
import pytest

from fluidsim.camera import Camera
from fluidsim.config import SimConfig
from fluidsim.pointcloud import CloudSpec, EmptyToolError, build_cloud, observe, tool_keypoints_local
from fluidsim.render import ID_BACKGROUND, ID_BALL, ID_FLOOR, ID_FLUID, Renderer, renderer_for, tool_id
from fluidsim.shapes import Box, BoxContainer, Sphere
from fluidsim.transforms import make_pose, transform_points
from fluidsim.world import World

BIG = 100_000  # max_points that keeps every point


@pytest.fixture(scope="module")
def world():
    return World(SimConfig())


@pytest.fixture(scope="module")
def renderer(world):
    return Renderer(world, 128, 128)


@pytest.fixture
def scene(world):
    world.clear()
    return world


def _rng():
    return np.random.default_rng(0)


def test_sphere_points_lie_on_its_surface(scene, renderer):
    """Every tool point of a posed Sphere is within one pixel's footprint (depth / f) of its surface;
    the silhouette covers the projected disc's pixel count to within its perimeter (pixel-centre sampling)."""
    centre, radius = np.array([0.1, 0.4, -0.1]), 0.1
    scene.add_tool(Sphere(radius), make_pose(rotation=(0.3, -0.2, 0.5), position=centre))
    cam = Camera((0.6, 0.9, 0.9), tuple(centre))
    cloud, frame = observe(renderer, cam, CloudSpec(objects=(tool_id(0),), max_points=BIG), _rng())
    err = np.abs(np.linalg.norm(cloud.points - centre, axis=1) - radius)
    _, z = cam.project(cloud.points)
    assert np.all(err <= cam.pixel_footprint(z))
    assert err.max() < 2e-4  # far tighter in fact: sphere-tracing tolerance 1e-4 at grazing pixels
    dist = np.linalg.norm(centre - cam.position)
    disc_px = np.pi * (cam.focal * radius / np.sqrt(dist ** 2 - radius ** 2)) ** 2
    assert abs(len(cloud) - disc_px) < 2 * np.pi * np.sqrt(disc_px / np.pi)


def test_plane_depth_is_exact(scene, renderer):
    """Floor seen straight down from 1.3 m: every pixel's depth is 1.3 (float32 exact: one division).
    A Box face facing the camera at 0.95 m: depth 0.95 to 2 float32 ulps (sphere tracing + a Newton step)."""
    down = Camera((0.1, 1.3, 0.05), (0.1, 0.0, 0.05), up=(0, 0, -1))
    frame = renderer.render(down, rgb=False)
    assert np.all(frame.ids == ID_FLOOR)
    np.testing.assert_array_equal(frame.depth, np.float32(1.3))
    scene.add_tool(Box((0.2, 0.2, 0.05)), make_pose(position=(0, 0.5, 0)))
    cam = Camera((0.0, 0.5, 1.0), (0.0, 0.5, 0.0))
    frame = renderer.render(cam, rgb=False)
    face = frame.ids == tool_id(0)
    assert face.sum() > 1000
    np.testing.assert_allclose(frame.depth[face], 0.95, rtol=2 * np.finfo(np.float32).eps)


def test_oblique_plane_depth_matches_ray_plane_intersection(scene, renderer):
    """Floor seen obliquely: the depth of every floor pixel equals the analytic ray/plane depth to 1e-6
    relative (float32 arithmetic over a few operations)."""
    cam = Camera((0.7, 1.1, 0.4), (0.0, 0.0, 0.0))
    frame = renderer.render(cam, rgb=False)
    floor = frame.ids == ID_FLOOR
    d_world = cam.pixel_directions_camera() @ cam.rotation_world_to_camera  # z = 1 rays in world axes
    expect = -cam.position[1] / d_world[..., 1]
    np.testing.assert_allclose(frame.depth[floor], expect[floor], rtol=1e-6)
    assert np.all(d_world[~floor][..., 1] >= -1e-3)  # only rays above the horizon miss the floor
    assert np.all(frame.depth[frame.ids == ID_BACKGROUND] == 0.0)


def test_hidden_objects_give_no_points(scene, renderer):
    """A ball behind a box, and a tool behind a block of water, give no pixels; each is seen without its occluder."""
    cam = Camera((0.0, 0.3, 1.2), (0.0, 0.3, 0.0))
    scene.add_ball(0.03, 0.5, (0.0, 0.3, -0.2))
    spec = CloudSpec(objects=(tool_id(0), ID_BALL), max_points=BIG)
    scene.add_tool(Box((0.1, 0.1, 0.02)), make_pose(position=(0.0, 0.3, 0.2)))
    cloud, _ = observe(renderer, cam, spec, _rng())
    assert cloud.visible_counts[1] == 0 and np.all(cloud.classes == 0)
    scene.clear()
    scene.add_ball(0.03, 0.5, (0.0, 0.3, -0.2))
    scene.add_tool(Box((0.1, 0.1, 0.02)), make_pose(position=(0.3, 0.3, 0.2)))  # moved aside
    cloud, _ = observe(renderer, cam, spec, _rng())
    assert cloud.visible_counts[1] > 20

    scene.clear()
    scene.add_tool(Box((0.04, 0.04, 0.04)), make_pose(position=(0.0, 0.1, -0.25)))
    cam = Camera((0.0, 0.8, 0.9), (0.0, 0.1, -0.25))
    frame = renderer.render(cam, rgb=False)
    assert (frame.ids == tool_id(0)).sum() > 50
    scene.add_fluid_block((-0.15, 0.0, -0.15), (0.15, 0.3, 0.15))
    frame = renderer.render(cam, rgb=False)
    assert (frame.ids == tool_id(0)).sum() == 0 and (frame.ids == ID_FLUID).sum() > 1000
    with pytest.raises(EmptyToolError, match="no point of the tool"):
        build_cloud(frame, CloudSpec(objects=(tool_id(0), ID_FLUID)), _rng())


def _surface_distance(world, obj, pts, particle_radius):
    """|distance| of world points to object `obj`'s surface (numpy references)."""
    if obj == ID_FLOOR:
        return np.abs(pts[:, 1])
    if obj == ID_BALL:
        return np.abs(np.linalg.norm(pts - world.ball_position(), axis=1) - world.ball_radius)
    if obj == ID_FLUID:
        x = world.particle_positions().astype(np.float64)
        d2 = ((pts[:, None, :] - x[None]) ** 2).sum(-1)
        return np.abs(np.sqrt(d2.min(1)) - particle_radius)
    k = obj - tool_id(0)
    pose = world.tool_pose(k)
    return np.abs(world.tools[k].sdf((pts - pose[:3, 3]) @ pose[:3, :3]))


def test_each_point_has_the_class_of_the_surface_it_lies_on(scene, renderer):
    """Scene with a cup, a sphere tool, the ball, water and the floor: every point is within one pixel
    footprint of its own class's surface, and (away from contact lines) no other surface is nearer."""
    scene.add_tool(BoxContainer(0.16, 0.16, 0.25, 0.02), make_pose(position=(0.0, 0.0, 0.0)))
    scene.add_tool(Sphere(0.06), make_pose(position=(0.25, 0.15, 0.1)))
    scene.add_ball(0.04, 0.5, (-0.2, 0.05, 0.15))
    scene.add_fluid_block((-0.08, 0.02, -0.08), (0.08, 0.15, 0.08))
    cam = Camera((0.5, 0.8, 0.6), (0.0, 0.1, 0.0))
    objects = (tool_id(0), tool_id(1), ID_BALL, ID_FLUID, ID_FLOOR)
    cloud, frame = observe(renderer, cam, CloudSpec(objects=objects, max_points=3000), _rng())
    assert np.all(cloud.visible_counts > 20)
    pts = cloud.points.astype(np.float64)
    dists = np.stack([_surface_distance(scene, o, pts, renderer.particle_radius) for o in objects], 1)
    _, z = cam.project(pts)
    own = dists[np.arange(len(pts)), cloud.classes]
    assert np.all(own <= cam.pixel_footprint(z))
    nearest = np.argmin(dists, axis=1)
    assert np.mean(nearest == cloud.classes) > 0.98  # ties only where two surfaces touch
    for c, obj in enumerate(objects):  # the id image and the cloud agree
        assert cloud.visible_counts[c] == np.sum(frame.ids == obj)


SKY = Camera((0.0, 0.5, 0.0), (0.3, 1.5, 0.2))           # looks up, away from every object
TOOL_AND_WATER = CloudSpec(objects=(tool_id(0), ID_FLUID))


def _sky_frame(scene, renderer):
    scene.add_tool(Sphere(0.05), make_pose(position=(0, 0.2, 0)))
    return renderer.render(SKY, rgb=False)


def test_a_camera_that_sees_nothing_says_so(scene, renderer):
    frame = _sky_frame(scene, renderer)
    assert np.all(frame.ids == ID_BACKGROUND) and np.all(frame.depth == 0.0) and frame.sees_nothing
    with pytest.raises(EmptyToolError, match="sees nothing"):
        build_cloud(frame, TOOL_AND_WATER, _rng())


def test_an_empty_tool_is_a_flag_where_allowed(scene, renderer):
    frame = _sky_frame(scene, renderer)
    cloud = build_cloud(frame, CloudSpec(objects=(tool_id(0), ID_FLUID), allow_empty_tool=True), _rng())
    assert not cloud.tool_visible and len(cloud) == 0 and cloud.features().shape == (0, 5)


def test_a_tool_behind_the_camera_is_an_empty_tool(scene, renderer):
    scene.add_tool(Sphere(0.05), make_pose(position=(0, 0.2, 0)))
    behind = Camera((0.0, 0.2, -1.0), (0.0, 0.2, -2.0))
    with pytest.raises(EmptyToolError, match="floor"):
        build_cloud(renderer.render(behind, rgb=False), TOOL_AND_WATER, _rng())


@pytest.mark.parametrize("camera, error, message", [
    (Camera((0, 1, 1), (0, 0, 0), width=256, height=64), ValueError, "capacity"),
    ("camera", TypeError, "Camera"),
])
def test_render_refuses_a_bad_camera(scene, renderer, camera, error, message):
    with pytest.raises(error, match=message):
        renderer.render(camera)


def test_a_renderer_needs_a_positive_size(world):
    with pytest.raises(ValueError, match="max_width"):
        Renderer(world, 0, 64)


@pytest.mark.parametrize("spec, rng, with_world, error, message", [
    (TOOL_AND_WATER, 0, False, TypeError, "Generator"),
    (CloudSpec(objects=(tool_id(0), tool_id(2))), None, True, ValueError, "has 1 tool"),
    (CloudSpec(objects=(tool_id(0),), tool_mode="full"), None, False, ValueError, "needs the world"),
])
def test_build_cloud_refuses_bad_arguments(scene, renderer, world, spec, rng, with_world, error, message):
    frame = _sky_frame(scene, renderer)
    with pytest.raises(error, match=message):
        build_cloud(frame, spec, _rng() if rng is None else rng, *([world] if with_world else []))


def _pour_scene(world):
    world.add_tool(BoxContainer(0.14, 0.14, 0.25, 0.02), make_pose(rotation=(0, 0, 0.4), position=(0.0, 0.0, 0.0)))
    world.add_tool(BoxContainer(0.16, 0.16, 0.3, 0.02), make_pose(position=(0.35, 0.0, 0.0)))
    world.add_fluid_block((-0.06, 0.03, -0.06), (0.06, 0.2, 0.06))
    return Camera((0.2, 0.9, 0.8), (0.15, 0.1, 0.0))


def test_render_is_deterministic_and_rgb_is_coloured_per_object(scene, renderer):
    """Two renders are bit-identical; objects differ in chromaticity by > 0.1 (palette colours differ by >= 0.3)."""
    cam = _pour_scene(scene)
    a, b = renderer.render(cam), renderer.render(cam)
    for x, y in ((a.depth, b.depth), (a.ids, b.ids), (a.rgb, b.rgb)):
        np.testing.assert_array_equal(x, y)
    assert a.rgb.shape == (128, 128, 3) and a.rgb.dtype == np.uint8 and a.depth.dtype == np.float32
    hues = {}
    for obj in (ID_FLOOR, ID_FLUID, tool_id(0), tool_id(1)):
        px = a.rgb[a.ids == obj].astype(float)
        assert len(px) > 30
        hues[obj] = px.mean(0) / px.mean()  # chromaticity: independent of shading
    keys = list(hues)
    for i in range(len(keys)):
        for j in range(i + 1, len(keys)):
            assert np.abs(hues[keys[i]] - hues[keys[j]]).max() > 0.1
    small = renderer.render(Camera(cam.position, cam.look_at, width=64, height=32), rgb=False)
    assert small.depth.shape == (32, 64)
    assert renderer_for(scene, 128, 128) is renderer_for(scene, 128, 128)


def test_cloud_variants(scene, renderer):
    """Ground-truth water, keypoints, the full tool, noise, subsampling and non-segmented features.
    Tolerances: 1e-6 m where points pass through float32; noise std within 5% (6000 draws, ~1% error)."""
    cam = _pour_scene(scene)
    objects = (tool_id(0), tool_id(1), ID_FLUID)
    base = CloudSpec(objects=objects)
    frame = renderer.render(cam, rgb=False)
    cloud = build_cloud(frame, base, _rng(), world=scene)
    assert len(cloud) == 2000 and cloud.visible_counts.sum() > 2000 and cloud.tool_visible
    assert np.all(np.diff(cloud.classes) >= 0)  # grouped by class
    assert len(np.unique(cloud.points, axis=0)) == len(cloud)  # no repeated point
    np.testing.assert_array_equal(cloud.points, build_cloud(frame, base, _rng()).points)  # seeded

    gt = build_cloud(frame, CloudSpec(objects=objects, water_from_particles=True, max_points=BIG), _rng(), scene)
    assert gt.visible_counts[2] == scene.num_particles
    np.testing.assert_array_equal(gt.points[gt.classes == 2], scene.particle_positions())

    kp = build_cloud(frame, CloudSpec(objects=objects, tool_mode="keypoints", max_points=50), _rng(), scene)
    tool_kp = kp.tool_points()
    assert len(tool_kp) == 10 and len(kp) == 50  # keypoints survive subsampling
    local = tool_keypoints_local(scene.tools[0], 10)
    np.testing.assert_allclose(tool_kp, transform_points(scene.tool_pose(0), local), atol=1e-6)  # float32 storage
    assert np.abs(scene.tools[0].sdf(local)).max() < 1e-9  # keypoints lie on the cup's surface

    full_spec = CloudSpec(objects=objects, tool_mode="full", max_points=BIG)
    full = build_cloud(frame, full_spec, _rng(), scene)
    pose = scene.tool_pose(0)
    tool_local = (full.tool_points().astype(np.float64) - pose[:3, 3]) @ pose[:3, :3]
    assert np.abs(scene.tools[0].sdf(tool_local)).max() < 1e-6  # on the surface (float32 storage)
    assert full.visible_counts[0] > 3 * cloud.visible_counts[0]  # inside walls and far side too
    moved = build_cloud(renderer.render(Camera((0.9, 0.3, -0.5), (0, 0.1, 0)), rgb=False), full_spec, _rng(), scene)
    assert moved.visible_counts[0] == full.visible_counts[0]  # independent of the view

    sigma = 0.005
    noisy = build_cloud(frame, CloudSpec(objects=objects, noise_sigma=sigma), _rng(), scene)
    delta = noisy.points.astype(np.float64) - cloud.points  # same subsample (noise is drawn after it)
    assert abs(delta.std() / sigma - 1) < 0.05  # 6000 draws: std of the estimate ~1%
    assert abs(delta.mean()) < 5 * sigma / np.sqrt(delta.size)

    fps = build_cloud(frame, CloudSpec(objects=objects, sampling="fps", max_points=500), _rng(), scene)
    assert len(fps) == 500 and len(np.unique(fps.points, axis=0)) == 500
    feats = cloud.features()
    assert feats.shape == (2000, 6) and np.all(feats[:, 3:].sum(1) == 1)
    np.testing.assert_array_equal(feats[np.arange(2000), 3 + cloud.classes], 1)
    assert cloud.features(segmented=False).shape == (2000, 3)


def test_fluid_false_sees_the_solids_through_the_water(scene, renderer):
    """With fluid=False no pixel shows water, and the pixels the water covered show what is
    behind it (the cups, the floor), as the same view of the scene without particles would."""
    cam = _pour_scene(scene)
    with_water = renderer.render(cam, rgb=False)
    without = renderer.render(cam, rgb=False, fluid=False)
    assert with_water.pixel_count(ID_FLUID) > 50 and without.pixel_count(ID_FLUID) == 0
    covered = with_water.ids == ID_FLUID
    # the water sits in a cup on the floor: behind every water pixel there is a solid, farther away
    assert np.all(without.ids[covered] != ID_BACKGROUND)
    assert np.all(without.depth[covered] >= with_water.depth[covered])
