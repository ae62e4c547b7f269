"""fluidsim.liquid (the liquid style of video frames) on a scene with a known answer: a block of
water inside a translucent box, seen from the front; the observations it must leave untouched;
the video settings of a task config."""
import numpy as np
import pytest

import tasks
from fluidsim.camera import Camera
from fluidsim.configtools import ConfigError
from fluidsim.liquid import LiquidLook
from fluidsim.render import ID_FLUID, Renderer, tool_id
from fluidsim.shapes import BoxContainer
from fluidsim.transforms import make_pose
from tasks.observation import make_video_camera

# The camera looks along -z at the block's centre height from in front of the box: every ray
# that meets the block enters it through its front face (z = BLOCK_HI[2]), so the block's
# projection is the front face's rectangle.
CAM = Camera((0.0, 0.1, 0.9), (0.0, 0.1, 0.0), fov_y_deg=45.0, width=160, height=120)
CELLS = np.array([8, 6, 8])             # the block in lattice cells (particles per axis)


@pytest.fixture(scope="module")
def renderer(world):
    return Renderer(world, CAM.width, CAM.height)


def _box_scene(world, water: bool):
    """The box (tool 0, inner 0.2 x 0.2, 0.25 high) and, if `water`, the block inside it;
    -> (lo, hi) of the block's spheres (m)."""
    world.clear()
    world.add_tool(BoxContainer(0.2, 0.2, 0.25, 0.02), make_pose(position=(0.0, 0.0, 0.0)))
    s = world.cfg.spacing
    lo = np.array([-CELLS[0] / 2 * s, 0.03, -CELLS[2] / 2 * s])
    hi = lo + CELLS * s
    if water:
        assert world.add_fluid_block(lo, hi) == int(np.prod(CELLS))
    return lo, hi


def _front_rect(lo, hi, grow_px: float):
    """Pixel mask of the block's projection (its front face), grown by grow_px (< 0 shrinks)."""
    corners = np.array([[lo[0], lo[1], hi[2]], [hi[0], hi[1], hi[2]]])
    uv, _ = CAM.project(corners)
    u0, u1 = sorted(uv[:, 0])
    v0, v1 = sorted(uv[:, 1])
    uc = np.arange(CAM.width) + 0.5
    vc = np.arange(CAM.height) + 0.5
    return (((uc >= u0 - grow_px) & (uc <= u1 + grow_px))[None, :]
            & ((vc >= v0 - grow_px) & (vc <= v1 + grow_px))[:, None])


def _water_coloured(rgb) -> np.ndarray:
    """Pixels whose colour is the water's: blue well above red, and above green (the sky is
    blue-grey, b - r ~ 18; the floor grey; the box's glass pinkish)."""
    r, g, b = (rgb[..., c].astype(int) for c in range(3))
    return (b - r > 60) & (b > g)


def test_water_fills_the_blocks_projection_and_nothing_else(world, renderer):
    """The water's pixels cover the projection of the block (shrunk by one pixel for the pixel
    grid) and stay within it grown by what the look widens the water by: the splat radius minus
    the particle radius (the smoothing never moves the water's outline), plus 1.5 pixels."""
    lo, hi = _box_scene(world, water=True)
    rgb = renderer.video_frame(CAM, "liquid")
    water = _water_coloured(rgb)
    inside = _front_rect(lo, hi, -1.0)
    assert water[inside].mean() > 0.99
    look = LiquidLook()
    z = CAM.position[2] - hi[2]
    grow = CAM.focal * renderer.particle_radius * (look.splat_scale - 1.0) / z + 1.5
    assert not water[~_front_rect(lo, hi, grow)].any()
    mean = rgb[inside].reshape(-1, 3).mean(0)
    assert mean[2] > mean[1] > mean[0]             # blue, then green: water's colour


def test_the_box_does_not_hide_the_water(world, renderer):
    """The observation renderer sees the box's front wall where the block is (an opaque solid);
    the liquid frame shows the water there, through the glass."""
    lo, hi = _box_scene(world, water=True)
    frame = renderer.render(CAM, rgb=False)
    inside = _front_rect(lo, hi, -1.0)
    assert np.all(frame.ids[inside] == tool_id(0))
    assert _water_coloured(renderer.video_frame(CAM, "liquid"))[inside].mean() > 0.99
    assert not _water_coloured(renderer.video_frame(CAM, "solid"))[inside].any()


def test_an_empty_box_shows_no_water_but_its_glass(world, renderer):
    """No particle: no water-coloured pixel; where the box is (its pixels in the observation
    renderer's ids) the frame differs from the same view without the box: the glass shows."""
    _box_scene(world, water=False)
    rgb = renderer.video_frame(CAM, "liquid")
    assert not _water_coloured(rgb).any()
    walls = renderer.render(CAM, rgb=False).ids == tool_id(0)
    world.clear()
    bare = renderer.video_frame(CAM, "liquid")
    differs = np.abs(rgb.astype(int) - bare.astype(int)).max(-1) > 8
    assert walls.sum() > 1000 and differs[walls].mean() > 0.9


def test_frames_are_deterministic_and_buffers_are_cleared(world, renderer):
    """The same scene renders to the same bytes: twice in a row, and after frames of another
    size and of other water in between (the splat buffers of a frame are cleared by the next)."""
    _box_scene(world, water=True)
    first = renderer.video_frame(CAM, "liquid")
    assert np.array_equal(first, renderer.video_frame(CAM, "liquid"))
    world.add_fluid_block((-0.3, 0.3, -0.05), (0.3, 0.4, 0.05))        # more water, a wider view
    renderer.video_frame(CAM.resized(100, 60), "liquid")
    _box_scene(world, water=True)
    assert np.array_equal(first, renderer.video_frame(CAM, "liquid"))


def test_liquid_frames_leave_the_observations_as_they_were(world, renderer):
    """Depth and ids of the observation camera are bit-identical whether or not liquid frames
    were drawn in between, and with a renderer of another capacity (an Observer's grows to its
    video size)."""
    _box_scene(world, water=True)
    obs_cam = Camera((0.1, 0.8, 0.25), (0.0, 0.1, 0.0), width=64, height=64)   # into the box
    before = renderer.render(obs_cam, rgb=False)
    renderer.video_frame(CAM, "liquid")
    after = renderer.render(obs_cam, rgb=False)
    other = Renderer(world, 64, 64).render(obs_cam, rgb=False)
    assert before.pixel_count(ID_FLUID) > 100 and before.pixel_count(tool_id(0)) > 100
    for frame in (after, other):
        np.testing.assert_array_equal(frame.depth, before.depth)
        np.testing.assert_array_equal(frame.ids, before.ids)


def test_an_unknown_style_or_a_camera_too_large_is_refused(world, renderer):
    _box_scene(world, water=False)
    with pytest.raises(ValueError, match="unknown video style 'cartoon'; valid styles: liquid, solid"):
        renderer.video_frame(CAM, "cartoon")
    with pytest.raises(ValueError, match="more than this renderer's capacity 160x120"):
        renderer.video_frame(CAM.resized(320, 240), "liquid")
    with pytest.raises(ValueError, match="LiquidLook splat_scale must be finite"):
        LiquidLook(splat_scale=float("nan"))


def test_the_video_style_and_size_leave_a_tasks_observations_as_they_were():
    """PourWater with today's liquid 640x480 videos and with the solid 256x256 ones observes the
    same clouds, rendering frames or not; only env.render() differs."""
    small = {"scene.footprint_particles": [4, 5], "scene.column_factors": [3.5], "horizon": 2}
    solid = {"observation.video_camera.style": "solid", "observation.video_camera.width": 256,
             "observation.video_camera.height": 256}
    envs = [tasks.make("PourWater-3D", render_mode="rgb_array", **small),
            tasks.make("PourWater-3D", render_mode="rgb_array", **small, **solid)]
    seen = []
    for env in envs:
        obs, _ = env.reset(seed=3)
        frame = env.render()
        step = env.step(np.array([0.004, 0.006, 0.01], np.float32))[0]
        seen.append((obs, step, frame.shape))
    assert seen[0][2] == (480, 640, 3) and seen[1][2] == (256, 256, 3)
    for key in ("points", "classes", "tool_pose", "state"):
        for i in (0, 1):
            np.testing.assert_array_equal(seen[0][i][key], seen[1][i][key])


# --- the video settings of a task config ----------------------------------------------------------
OBS = tasks.task_config("PourWater-3D")["observation"]


def _with_video(**changes) -> dict:
    return {**OBS, "video_camera": {**OBS["video_camera"], **changes}}


def test_the_default_video_is_640x480_liquid():
    for task in ("PourWater-3D", "ScoopBall-4D", "PourWater-6D", "ScoopBall-6D"):
        camera, style = make_video_camera(tasks.task_config(task)["observation"])
        assert (camera.width, camera.height, style) == (640, 480, "liquid")


@pytest.mark.parametrize("changes, message", [
    ({"width": 641}, r"'observation.video_camera.width' must be an even number of pixels in \[16, 4096\], got 641"),
    ({"height": 0}, r"'observation.video_camera.height' must be an even number"),
    ({"height": 8192}, r"'observation.video_camera.height' must be an even number"),
    ({"width": "wide"}, r"'observation.video_camera.width' must be an even number"),
    ({"style": "cartoon"}, r"'observation.video_camera.style' must be one of liquid, solid, got 'cartoon'"),
    ({"look_at": OBS["video_camera"]["position"]},
     r"'observation.video_camera' is not a camera that can render: .*equals its position"),
    ({"fov_y_deg": 180.0}, r"'observation.video_camera' is not a camera that can render: .*fov_y_deg"),
], ids=["odd", "zero", "huge", "text", "style", "no_direction", "fov"])
def test_a_video_setting_that_cannot_be_rendered_names_itself(changes, message):
    with pytest.raises(ConfigError, match=message):
        make_video_camera(_with_video(**changes))


def test_a_bad_video_setting_stops_the_task_before_anything_runs():
    with pytest.raises(ConfigError, match="observation.video_camera.style"):
        tasks.make("PourWater-3D", **{"observation.video_camera.style": "cartoon"})
