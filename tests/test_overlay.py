"""fluidsim.overlay: cloud points and flow arrows land on the pixels the camera projects them to."""
import numpy as np
import pytest

from fluidsim.camera import Camera
from fluidsim.overlay import (CLASS_COLORS, FLOW_COLORS, class_colors, nice_scale, overlay_cloud, overlay_flow,
                              overlay_prediction, overlay_step)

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


def test_cloud_points_in_class_colours_nearest_on_top():
    pts = np.array([[0.1, 0.05, 0.0], [-0.2, -0.1, 0.0], [0.0, 0.0, 0.2], [0.0, 0.0, -0.3]])
    cls = np.array([0, 1, 2, 0])           # the last two project to the centre; class 2 is nearer
    src = frame()
    img = overlay_cloud(src, CAM, pts, cls, radius=0)
    assert np.all(src == GREY)                                   # input untouched
    for p, c in zip(pts[:3], cls[:3]):
        u, v = pixel(CAM, p)
        assert tuple(img[v, u]) == tuple(CLASS_COLORS[c])
    assert (img != GREY).any(-1).sum() == 3
    u, v = pixel(CAM, pts[0])
    big = overlay_cloud(src, CAM, pts[:1], cls[:1], radius=2)
    assert is_color(big, CLASS_COLORS[0]).sum() == 13            # a radius-2 disk
    assert tuple(big[v + 2, u]) == tuple(CLASS_COLORS[0]) and tuple(big[v + 2, u + 2]) == (GREY,) * 3


def test_flow_arrow_follows_the_projected_segment():
    p, f = np.array([[-0.2, 0.0, 0.0]]), np.array([[0.02, 0.0, 0.0]])
    img = overlay_flow(frame(), CAM, p, f, scale=20.0, color=FLOW_COLORS["svd"])   # 0.4 m to the right
    (u0, v0), (u1, v1) = pixel(CAM, p[0]), pixel(CAM, p[0] + 20 * f[0])
    assert v0 == v1 and u1 - u0 > 10
    drawn = is_color(img, FLOW_COLORS["svd"])
    assert drawn[v0, u0:u1 + 1].all()                         # the shaft
    rows, cols = np.nonzero(drawn)
    assert cols.min() >= u0 and cols.max() <= u1               # nothing beyond the ends
    assert set(rows) - {v0} and np.abs(rows - v0).max() <= 8   # the arrowhead barbs, near the tip only
    assert cols[rows != v0].min() >= u1 - 8
    img0 = overlay_flow(frame(), CAM, p, f, scale=20.0, head=0)
    assert set(np.nonzero(is_color(img0, FLOW_COLORS["ground_truth"]))[0]) == {v0}


def test_frame_of_another_size_uses_the_resized_camera():
    p, f = np.array([[0.05, 0.05, 0.0]]), np.array([[0.0, 0.01, 0.0]])
    img = overlay_flow(frame(96, 128), CAM, p, f, scale=5.0)
    u, v = pixel(CAM.resized(128, 96), p[0])
    assert is_color(img, FLOW_COLORS["ground_truth"])[v, u]


def test_offscreen_and_behind_camera_are_skipped():
    pts = np.array([[0.0, 0.0, 2.0], [5.0, 0.0, 0.0]])        # behind the camera; far off the frame
    assert np.all(overlay_cloud(frame(), CAM, pts, [0, 1]) == GREY)
    img = overlay_flow(frame(), CAM, np.array([[0.0, 0.0, 0.0]]), np.array([[100.0, 0.0, 0.0]]))
    u, v = pixel(CAM, [0, 0, 0])
    drawn = is_color(img, FLOW_COLORS["ground_truth"])
    assert drawn[v, u:].all() and drawn.sum() == 64 - u        # clipped at the frame's edge
    empty = np.zeros((0, 3))
    assert np.all(overlay_flow(frame(), CAM, empty, empty) == GREY)


def test_overlay_step_draws_cloud_and_action_flow():
    tool = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]])
    obs = {"points": np.concatenate([tool, [[-0.2, -0.1, 0.0]]]), "classes": np.array([0, 0, 1]),
           "pivot": np.zeros(3)}
    img = overlay_step(frame(), CAM, obs, action6=[0.0, 0.01, 0.0, 0.0, 0.0, 0.0], scale=10.0, alpha=1.0)
    u, v = pixel(CAM, [0.0, 0.05, 0.0])                         # halfway up the first arrow
    assert is_color(img, FLOW_COLORS["ground_truth"])[v, u]
    assert is_color(img, CLASS_COLORS[1]).any()
    plain = overlay_step(frame(), CAM, obs, alpha=0.5)
    assert np.all(plain == overlay_cloud(frame(), CAM, obs["points"], obs["classes"], alpha=0.5))
    u, v = pixel(CAM, obs["points"][2])
    assert tuple(plain[v, u]) == tuple(np.round((CLASS_COLORS[1].astype(float) + GREY) / 2).astype(int))


def test_overlay_prediction_draws_both_flows():
    pts = np.array([[-0.1, 0.0, 0.0], [-0.1, 0.1, 0.0], [0.2, -0.1, 0.0]])
    pred = {"points": pts, "classes": np.array([0, 0, 1]), "flow": np.tile([0.0, -0.01, 0.0], (3, 1)),
            "rotation": np.eye(3), "translation": np.array([0.01, 0.0, 0.0])}
    img = overlay_prediction(frame(), CAM, pred, scale=10.0, alpha=1.0)
    u, v = pixel(CAM, [-0.05, 0.1, 0.0])            # halfway along the SVD's arrow (+x) of point 1
    assert is_color(img, FLOW_COLORS["svd"])[v, u]
    u, v = pixel(CAM, [-0.1, 0.05, 0.0])            # halfway down the predicted arrow (-y) of point 1
    assert is_color(img, FLOW_COLORS["predicted"])[v, u]
    no_flow = overlay_prediction(frame(), CAM, {**pred, "flow": None}, scale=10.0)
    assert not is_color(no_flow, FLOW_COLORS["predicted"]).any() and is_color(no_flow, FLOW_COLORS["svd"]).any()


def test_bad_input_messages():
    with pytest.raises(ValueError, match="uint8"):
        overlay_cloud(np.zeros((4, 4, 3)), CAM, np.zeros((1, 3)), [0])
    with pytest.raises(ValueError, match="classes"):
        overlay_cloud(frame(), CAM, np.zeros((2, 3)), [0])
    with pytest.raises(ValueError, match="shape of points"):
        overlay_flow(frame(), CAM, np.zeros((2, 3)), np.zeros((3, 3)))
    with pytest.raises(TypeError, match="Camera"):
        overlay_flow(frame(), "camera", np.zeros((1, 3)), np.zeros((1, 3)))


def test_colours_and_scale():
    assert class_colors([0, 7]).tolist() == [CLASS_COLORS[0].tolist(), CLASS_COLORS[1].tolist()]
    assert nice_scale(0.002, 0.2) == 10.0        # 0.15 * 0.2 / 0.002 = 15 -> 10
    assert nice_scale(0.001, 0.2) == 20.0        # 30 -> 20
    assert nice_scale(0.0001, 1.0) == 1000.0     # 1500 -> 1000
    assert nice_scale(0.0, 1.0) == 1.0
