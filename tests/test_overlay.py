"""tasks.overlay: cloud points and flow arrows land on the pixels the camera projects them to."""
import numpy as np
import pytest

from fluidsim.camera import Camera
from tasks.overlay import (CAPTION_BAND_ALPHA, CAPTION_HEIGHT, CLASS_COLORS, FLOW_COLORS, class_colors, nice_scale,
                           dot_radius, overlay_caption, overlay_cloud, overlay_flow, overlay_prediction, overlay_step)

# looks along -z at the origin from 1 m: world x -> image right, world y -> image up
CAM = Camera((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), fov_y_deg=60.0, width=64, height=48)
GREY = 200


def frame(h=48, w=64):
    return np.full((h, w, 3), GREY, np.uint8)


def pixel(cam, p):
    uv, _ = cam.project(np.asarray(p, float)[None])
    return int(np.floor(uv[0, 0])), int(np.floor(uv[0, 1]))


def is_color(img, color):
    return np.all(img == np.asarray(color, np.uint8), axis=-1)


def changed(img):
    return (img != GREY).any(-1)


# --- the cloud ------------------------------------------------------------------------------------
def test_cloud_points_land_on_their_projected_pixels_in_class_colours():
    pts = np.array([[0.1, 0.05, 0.0], [-0.2, -0.1, 0.0], [0.0, 0.0, 0.2]])
    cls = np.array([0, 1, 2])
    img = overlay_cloud(frame(), CAM, pts, cls, radius=0)
    for p, c in zip(pts, cls):
        u, v = pixel(CAM, p)
        assert tuple(img[v, u]) == tuple(CLASS_COLORS[c])
    assert changed(img).sum() == 3                               # one pixel each at radius 0


@pytest.mark.parametrize("near_first", [True, False])
def test_nearest_cloud_point_is_on_top_whatever_the_input_order(near_first):
    near, far = [0.0, 0.0, 0.2], [0.0, 0.0, -0.3]                # both project to the centre
    pts, cls = np.array([near, far]), np.array([2, 0])
    if not near_first:
        pts, cls = pts[::-1], cls[::-1]
    img = overlay_cloud(frame(), CAM, pts, cls, radius=3)
    u, v = pixel(CAM, near)
    assert tuple(img[v, u]) == tuple(CLASS_COLORS[2])


def test_cloud_disk_is_centred_on_the_point_and_spans_its_radius():
    u, v = pixel(CAM, [0.1, 0.05, 0.0])
    img = overlay_cloud(frame(), CAM, np.array([[0.1, 0.05, 0.0]]), [0], radius=2)
    rows, cols = np.nonzero(is_color(img, CLASS_COLORS[0]))
    assert rows.min() == v - 2 and rows.max() == v + 2 and cols.min() == u - 2 and cols.max() == u + 2
    assert is_color(img, CLASS_COLORS[0])[v, u - 2:u + 3].all() and is_color(img, CLASS_COLORS[0])[v - 2:v + 3, u].all()
    assert tuple(img[v + 2, u + 2]) == (GREY,) * 3               # a disk, not its bounding square


def test_cloud_radius_is_rounded_to_whole_pixels():
    p = np.array([[0.1, 0.05, 0.0]])
    assert np.all(overlay_cloud(frame(), CAM, p, [0], radius=1.6) == overlay_cloud(frame(), CAM, p, [0], radius=2))


def test_cloud_leaves_the_input_frame_untouched():
    src = frame()
    overlay_cloud(src, CAM, np.array([[0.0, 0.0, 0.0]]), [0], radius=2)
    assert np.all(src == GREY)


def test_cloud_alpha_blends_the_class_colour_over_the_frame():
    img = overlay_cloud(frame(), CAM, np.array([[0.0, 0.0, 0.0]]), [1], radius=0, alpha=0.5)
    u, v = pixel(CAM, [0.0, 0.0, 0.0])
    assert tuple(img[v, u]) == tuple(np.round((CLASS_COLORS[1].astype(float) + GREY) / 2).astype(int))


@pytest.mark.parametrize("point", [[0.0, 0.0, 2.0], [5.0, 0.0, 0.0]], ids=["behind_camera", "off_frame"])
def test_cloud_point_that_cannot_be_seen_draws_nothing(point):
    assert np.all(overlay_cloud(frame(), CAM, np.array([point]), [0]) == GREY)


# --- arrows ---------------------------------------------------------------------------------------
ARROW_P, ARROW_F = np.array([[-0.2, 0.0, 0.0]]), np.array([[0.02, 0.0, 0.0]])   # 0.4 m to the right at x20


def arrow_pixels(head=0.3, color=FLOW_COLORS["svd"]):
    img = overlay_flow(frame(), CAM, ARROW_P, ARROW_F, scale=20.0, color=color, head=head)
    (u0, v0), (u1, v1) = pixel(CAM, ARROW_P[0]), pixel(CAM, ARROW_P[0] + 20 * ARROW_F[0])
    assert v0 == v1 and u1 - u0 > 10
    return is_color(img, color), (u0, v0), u1


def test_arrow_shaft_runs_between_the_projected_ends():
    drawn, (u0, v0), u1 = arrow_pixels()
    assert drawn[v0, u0:u1 + 1].all()


def test_arrow_draws_nothing_beyond_its_ends():
    drawn, (u0, _), u1 = arrow_pixels()
    cols = np.nonzero(drawn)[1]
    assert cols.min() == u0 and cols.max() == u1


def test_arrowhead_is_a_triangle_at_the_tip():
    drawn, (_, v0), u1 = arrow_pixels()
    rows, cols = np.nonzero(drawn)
    off_shaft = rows != v0
    assert off_shaft.any() and np.abs(rows - v0).max() <= 8
    assert cols[off_shaft].min() >= u1 - 8                       # only near the tip
    assert drawn[v0 - 1, u1 - 3] and drawn[v0 + 1, u1 - 3]       # filled on both sides of the shaft


def test_head_zero_draws_the_shaft_only():
    drawn, (_, v0), _ = arrow_pixels(head=0)
    assert set(np.nonzero(drawn)[0]) == {v0}


def test_arrow_uses_the_given_colour_only():
    img = overlay_flow(frame(), CAM, ARROW_P, ARROW_F, scale=20.0, color=(10, 20, 30))
    assert set(map(tuple, img[changed(img)].tolist())) == {(10, 20, 30)}


def test_thick_arrow_is_as_wide_as_asked():
    img = overlay_flow(frame(), CAM, ARROW_P, ARROW_F, scale=20.0, thickness=3, head=0)
    (u0, v0), u1 = pixel(CAM, ARROW_P[0]), pixel(CAM, ARROW_P[0] + 20 * ARROW_F[0])[0]
    column = is_color(img, FLOW_COLORS["ground_truth"])[:, (u0 + u1) // 2]
    assert column.sum() == 3 and column[v0 - 1:v0 + 2].all()


def test_flow_leaves_the_input_frame_untouched():
    src = frame()
    overlay_flow(src, CAM, ARROW_P, ARROW_F, scale=20.0)
    assert np.all(src == GREY)


def test_arrow_leaving_the_frame_is_clipped_at_its_edge():
    img = overlay_flow(frame(), CAM, np.array([[0.0, 0.0, 0.0]]), np.array([[100.0, 0.0, 0.0]]))
    u, v = pixel(CAM, [0, 0, 0])
    drawn = is_color(img, FLOW_COLORS["ground_truth"])
    assert drawn[v, u:].all() and drawn.sum() == 64 - u          # no head: the tip is off the frame


def test_arrow_with_an_end_behind_the_camera_is_skipped():
    img = overlay_flow(frame(), CAM, np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 0.2]]), scale=10.0)
    assert np.all(img == GREY)


def test_no_arrows_leave_the_frame_as_it_was():
    empty = np.zeros((0, 3))
    assert np.all(overlay_flow(frame(), CAM, empty, empty) == GREY)


def test_frame_of_another_size_uses_the_resized_camera():
    p, f = np.array([[0.05, 0.05, 0.0]]), np.array([[0.0, 0.01, 0.0]])
    img = overlay_flow(frame(96, 128), CAM, p, f, scale=5.0)
    u, v = pixel(CAM.resized(128, 96), p[0])
    assert is_color(img, FLOW_COLORS["ground_truth"])[v, u]


# --- rollout frames -------------------------------------------------------------------------------
STEP_OBS = {"points": np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [-0.2, -0.1, 0.0], [0.0, 0.05, 0.1]]),
            "classes": np.array([0, 0, 1, 2]), "pivot": np.zeros(3)}
LIFT = [0.0, 0.01, 0.0, 0.0, 0.0, 0.0]       # 1 cm up per inner step: x10 draws 0.1 m arrows


def test_overlay_step_draws_the_action_flow_on_the_tool_points():
    img = overlay_step(frame(), CAM, STEP_OBS, action6=LIFT, scale=10.0, alpha=1.0)
    u, v = pixel(CAM, [0.05, 0.05, 0.0])                         # halfway up the second tool arrow
    assert is_color(img, FLOW_COLORS["ground_truth"])[v, u]


def test_overlay_step_draws_arrows_over_the_cloud():
    img = overlay_step(frame(), CAM, STEP_OBS, action6=LIFT, scale=10.0, alpha=1.0)
    u, v = pixel(CAM, STEP_OBS["points"][3])                     # a water point on the first arrow's path
    assert is_color(img, FLOW_COLORS["ground_truth"])[v, u]


def test_overlay_step_without_action_is_the_cloud():
    plain = overlay_step(frame(), CAM, STEP_OBS, alpha=0.5)
    assert np.all(plain == overlay_cloud(frame(), CAM, STEP_OBS["points"], STEP_OBS["classes"], alpha=0.5))


PRED = {"points": np.array([[-0.1, 0.0, 0.0], [-0.1, 0.1, 0.0], [0.2, -0.1, 0.0]]), "classes": np.array([0, 0, 1]),
        "flow": np.tile([0.0, -0.01, 0.0], (3, 1)), "rotation": np.eye(3), "translation": np.array([0.01, 0.0, 0.0])}


def test_overlay_prediction_draws_the_svd_flow():
    img = overlay_prediction(frame(), CAM, PRED, scale=10.0, alpha=1.0)
    u, v = pixel(CAM, [-0.05, 0.1, 0.0])            # halfway along the SVD's arrow (+x) of point 1
    assert is_color(img, FLOW_COLORS["svd"])[v, u]


def test_overlay_prediction_draws_the_predicted_flow():
    img = overlay_prediction(frame(), CAM, PRED, scale=10.0, alpha=1.0)
    u, v = pixel(CAM, [-0.1, 0.05, 0.0])            # halfway down the predicted arrow (-y) of point 1
    assert is_color(img, FLOW_COLORS["predicted"])[v, u]


def test_overlay_prediction_without_flow_draws_the_svd_flow_only():
    img = overlay_prediction(frame(), CAM, {**PRED, "flow": None}, scale=10.0)
    assert not is_color(img, FLOW_COLORS["predicted"]).any() and is_color(img, FLOW_COLORS["svd"]).any()


# --- bad input, colours, scale ---------------------------------------------------------------------
@pytest.mark.parametrize("call, error, message", [
    (lambda: overlay_cloud(np.zeros((4, 4, 3)), CAM, np.zeros((1, 3)), [0]), ValueError, "uint8"),
    (lambda: overlay_cloud(frame(), CAM, np.zeros((2, 3)), [0]), ValueError, "classes"),
    (lambda: overlay_cloud(frame(), CAM, np.zeros((1, 3)), [0], alpha=2.0), ValueError, "alpha"),
    (lambda: overlay_cloud(frame(), CAM, np.zeros((1, 3)), [0], radius=-1), ValueError, "radius"),
    (lambda: overlay_cloud(frame(), CAM, np.zeros((1, 3)), [-1]), ValueError, "class indices"),
    (lambda: overlay_flow(frame(), CAM, np.zeros((2, 3)), np.zeros((3, 3))), ValueError, "shape of points"),
    (lambda: overlay_flow(frame(), CAM, np.zeros((1, 2)), np.zeros((1, 2))), ValueError, r"points must be \(M, 3\)"),
    (lambda: overlay_flow(frame(), CAM, np.zeros((1, 3)), np.full((1, 3), np.nan)), ValueError, "finite"),
    (lambda: overlay_flow(frame(), "camera", np.zeros((1, 3)), np.zeros((1, 3))), TypeError, "Camera"),
], ids=["float_frame", "classes_length", "alpha", "radius", "negative_class", "flow_shape", "points_2d",
        "nan_flow", "not_a_camera"])
def test_bad_input_says_what_is_wrong(call, error, message):
    with pytest.raises(error, match=message):
        call()


def test_class_colors_repeat_beyond_the_table():
    assert class_colors([0, 7]).tolist() == [CLASS_COLORS[0].tolist(), CLASS_COLORS[1].tolist()]


@pytest.mark.parametrize("max_flow, extent, scale", [
    (0.002, 0.2, 10.0),      # 0.15 * 0.2 / 0.002 = 15 -> 10
    (0.001, 0.2, 20.0),      # 30 -> 20
    (0.0001, 1.0, 1000.0),   # 1500 -> 1000
    (0.0004, 1.0, 200.0),    # 375 -> 200
    (0.0, 1.0, 1.0),         # no flow
])
def test_nice_scale_is_a_round_number_below_the_fraction(max_flow, extent, scale):
    assert nice_scale(max_flow, extent) == scale


# --- captions ------------------------------------------------------------------------------------
def test_caption_darkens_a_band_at_the_top_and_writes_white_text_in_it():
    img = overlay_caption(frame(360, 480), "step 3/100  success no")
    band = max(10, round(360 * CAPTION_HEIGHT))
    top = img[:band].astype(int)
    dark = round(GREY * (1 - CAPTION_BAND_ALPHA))
    assert np.all(top >= dark) and np.mean(top == dark) > 0.8     # the band, text drawn over it
    assert (top.min(-1) > 230).sum() > 50                          # white text
    assert np.all(img[band:] == GREY)                              # the rest untouched


def test_caption_leaves_the_input_frame_untouched_and_is_one_line():
    src = frame()
    overlay_caption(src, "step 1")
    assert np.all(src == GREY)
    with pytest.raises(ValueError, match="one line of text"):
        overlay_caption(frame(), "two\nlines")


def test_dot_radius_grows_with_the_video_size():
    assert [dot_radius(h) for h in (8, 256, 480, 960)] == [1.0, 1.0, 2.0, 4.0]
