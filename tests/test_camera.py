"""fluidsim.camera and the numpy half of fluidsim.pointcloud: intrinsics, extrinsics, validation,
tool flow and subsampling (no Taichi, fast)."""
import math

import numpy as np
import pytest

from fluidsim.camera import Camera
from fluidsim.pointcloud import CloudSpec, farthest_point_indices, subsample_indices, tool_flow
from fluidsim.render import ID_BALL, ID_FLUID, tool_id
from fluidsim.transforms import apply_delta, make_pose, transform_points


def test_intrinsics_follow_the_softgym_formula():
    """fx = fy = W / (2 tan(fov/2)) for the square 128 image; principal point at the centre.
    Tolerance 1e-12: float64 arithmetic."""
    cam = Camera((1.2, 1.5, 0.1), (0.5, 0.0, 0.0), fov_y_deg=45.0, width=128, height=128)
    k = cam.intrinsics()
    f = 128 / (2 * math.tan(math.radians(45) / 2))
    np.testing.assert_allclose(k, [[f, 0, 64], [0, f, 64], [0, 0, 1]], rtol=1e-12)
    wide = Camera((0, 1, 1), (0, 0, 0), fov_y_deg=60.0, width=200, height=100)
    assert wide.principal_point == (100.0, 50.0)
    assert wide.focal == pytest.approx(100 / (2 * math.tan(math.radians(30))), rel=1e-12)


def test_extrinsics_are_inverse_and_axes_point_the_right_way():
    """World->camera and camera->world invert each other; the look-at point is on +z; world up is image up.
    Tolerance 1e-12: float64 matrix products of unit vectors."""
    cam = Camera((1.2, 1.5, 0.1), (0.3, 0.2, -0.1))
    np.testing.assert_allclose(cam.world_to_camera() @ cam.camera_to_world(), np.eye(4), atol=1e-12)
    r = cam.rotation_world_to_camera
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    target_cam = cam.world_to_camera() @ np.array([0.3, 0.2, -0.1, 1.0])
    dist = np.linalg.norm(np.subtract((0.3, 0.2, -0.1), (1.2, 1.5, 0.1)))
    np.testing.assert_allclose(target_cam[:3], [0, 0, dist], atol=1e-12)
    uv, z = cam.project([[0.3, 0.2, -0.1], [0.3, 0.3, -0.1]])
    np.testing.assert_allclose(uv[0], cam.principal_point, atol=1e-9)
    assert uv[1, 1] < uv[0, 1]  # higher in the world -> smaller row (row 0 is the top)


def test_project_and_backproject_round_trip():
    """Back-projected pixel centres project back onto those centres, at the depth given. 1e-9 px: float64 round trip."""
    cam = Camera((0.4, 1.0, 0.8), (0.0, 0.1, 0.0), width=40, height=30)
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 2.0, (30, 40))
    pts = cam.backproject(depth)
    uv, z = cam.project(pts)
    rows, cols = np.nonzero(np.ones((30, 40), bool))
    np.testing.assert_allclose(uv, np.stack([cols + 0.5, rows + 0.5], 1), atol=1e-9)
    np.testing.assert_allclose(z, depth.reshape(-1), rtol=1e-12)
    assert np.isnan(cam.project([[0.4, 1.0, 2.0]])[0]).all()  # behind the camera


def test_from_angles_matches_flex_convention():
    """yaw/pitch give forward (-sin y cos p, sin p, -cos y cos p); 1e-12: float64 trig."""
    yaw, pitch = 0.45 * math.pi, math.radians(-65)
    cam = Camera.from_angles((1.2, 1.5, 0.1), yaw, pitch)
    expect = [-math.sin(yaw) * math.cos(pitch), math.sin(pitch), -math.cos(yaw) * math.cos(pitch)]
    np.testing.assert_allclose(cam.forward, expect, atol=1e-12)
    assert cam.forward[1] < -0.9 and cam.forward[0] < 0  # looks down, toward -x (the cups)


@pytest.mark.parametrize("kwargs, match", [
    (dict(width=0), "width"), (dict(height=-3), "height"), (dict(width=12.5), "width"),
    (dict(width=True), "width"), (dict(position=(np.nan, 1, 1)), "finite"),
    (dict(look_at=(0.0, 1.0, 1.0)), "equals its position"), (dict(fov_y_deg=0.0), "fov"),
    (dict(fov_y_deg=180.0), "fov"), (dict(fov_y_deg=float("nan")), "fov"),
    (dict(look_at=(0.0, 0.0, 1.0)), "parallel"), (dict(position=(1, 2)), "3 numbers"),
])
def test_bad_camera_raises_a_clear_error(kwargs, match):
    args = dict(position=(0.0, 1.0, 1.0), look_at=(0.0, 0.0, 0.0), fov_y_deg=45.0, width=8, height=8)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        Camera(**args)
    with pytest.raises(ValueError, match="pitch"):
        Camera.from_angles((0, 1, 0), 0.0, -math.pi / 2)


def test_flow_of_a_pure_rotation():
    """Rotation by theta about an axis through the pivot: flow has no axial component and length
    2 r sin(theta/2) at distance r from the axis. 1e-12: float64 arithmetic on O(1) numbers."""
    rng = np.random.default_rng(3)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    theta, pivot = 0.7, np.array([0.2, 0.5, -0.1])
    pts = pivot + rng.normal(size=(200, 3)) * 0.3
    flow = tool_flow(pts, np.r_[0, 0, 0, theta * axis], pivot)
    np.testing.assert_allclose(flow @ axis, 0.0, atol=1e-12)
    rel = pts - pivot
    radius = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
    np.testing.assert_allclose(np.linalg.norm(flow, axis=1), 2 * radius * math.sin(theta / 2), atol=1e-12)


def test_flow_matches_the_action_convention():
    """Flow equals how the tool's points move under apply_delta (interfaces.md), translation included.
    1e-12: both are float64 compositions of the same rotation."""
    rng = np.random.default_rng(4)
    pose = make_pose(rng.normal(size=3) * 0.5, rng.normal(size=3))
    pivot_local = np.array([0.0, 0.1, 0.0])
    delta = np.r_[rng.normal(size=3) * 0.01, rng.normal(size=3) * 0.02]
    local = rng.normal(size=(50, 3)) * 0.1
    before = transform_points(pose, local)
    after = transform_points(apply_delta(pose, pivot_local, delta), local)
    pivot_world = transform_points(pose, pivot_local[None])[0]
    np.testing.assert_allclose(tool_flow(before, delta, pivot_world), after - before, atol=1e-12)


def test_flow_of_float32_points_is_float32():
    pts = np.random.default_rng(5).normal(size=(20, 3)).astype(np.float32)
    assert tool_flow(pts, [0.01, 0, 0, 0, 0.1, 0], np.zeros(3)).dtype == np.float32


@pytest.mark.parametrize("delta, pivot, points_shape, match", [
    ([0, 0, 0], (0, 0, 0), (5, 3), "6 finite"),
    ([0, 0, np.nan, 0, 0, 0], (0, 0, 0), (5, 3), "6 finite"),
    ([0, 0, 0, 0, np.inf, 0], (0, 0, 0), (5, 3), "6 finite"),
    ([0] * 6, (0, 0), (5, 3), "3 numbers"),
    ([0] * 6, (0, 0, 0), (5, 2), r"\(M, 3\)"),
])
def test_bad_flow_input_raises(delta, pivot, points_shape, match):
    with pytest.raises(ValueError, match=match):
        tool_flow(np.zeros(points_shape), delta, pivot)


def test_delta_motion_is_the_rotation_about_the_pivot_plus_the_translation():
    """q -> R q + t0 moves q to R (q - pivot) + pivot + t, with R the rotation of scipy's
    Rotation.from_rotvec (an independent Rodrigues), on random deltas up to half a turn. 1e-14:
    float64 rounding of O(1) numbers."""
    from scipy.spatial.transform import Rotation
    from fluidsim.transforms import delta_motion

    rng = np.random.default_rng(6)
    for _ in range(50):
        rotvec = rng.normal(size=3)
        rotvec *= rng.uniform(0, math.pi) / np.linalg.norm(rotvec)
        delta, pivot = np.r_[rng.normal(size=3) * 0.01, rotvec], rng.normal(size=3)
        q = rng.normal(size=(10, 3))
        rot, t0 = delta_motion(delta, pivot)
        want = Rotation.from_rotvec(rotvec).as_matrix()
        np.testing.assert_allclose(rot, want, rtol=0, atol=1e-14)
        np.testing.assert_allclose(q @ rot.T + t0, (q - pivot) @ want.T + pivot + delta[:3], rtol=0, atol=1e-14)


def test_zero_delta_leaves_a_pose_exactly_as_it_was():
    from fluidsim.transforms import delta_motion

    pose = make_pose(np.array([0.3, -0.2, 0.9]), np.array([0.41, 0.17, -0.33]))
    rot, t0 = delta_motion(np.zeros(6), [0.1, 0.2, 0.3])
    assert np.array_equal(rot, np.eye(3)) and np.array_equal(t0, np.zeros(3))
    assert np.array_equal(apply_delta(pose, [0.0, 0.1, 0.0], np.zeros(6)), pose)


def test_uniform_subsampling_is_seeded_and_never_repeats():
    pts = np.random.default_rng(0).normal(size=(5000, 3))
    a = subsample_indices(pts, 2000, np.random.default_rng(7))
    b = subsample_indices(pts, 2000, np.random.default_rng(7))
    c = subsample_indices(pts, 2000, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert len(a) == 2000 and len(np.unique(a)) == 2000 and np.all(np.diff(a) > 0)


@pytest.mark.parametrize("method", ["uniform", "fps"])
@pytest.mark.parametrize("n", [0, 1500, 2000])
def test_subsampling_keeps_every_point_of_a_small_cloud(method, n):
    pts = np.random.default_rng(0).normal(size=(n, 3))
    np.testing.assert_array_equal(subsample_indices(pts, 2000, np.random.default_rng(7), method), np.arange(n))


@pytest.mark.parametrize("max_points, method, match", [(10, "random", "method"), (-1, "uniform", "max_points")])
def test_bad_subsampling_arguments_raise(max_points, method, match):
    pts = np.random.default_rng(0).normal(size=(50, 3))
    with pytest.raises(ValueError, match=match):
        subsample_indices(pts, max_points, np.random.default_rng(0), method)


def test_fps_subsampling_is_seeded_sorted_and_distinct():
    pts = np.random.default_rng(1).uniform(size=(3000, 3))
    a = subsample_indices(pts, 200, np.random.default_rng(5), "fps")
    np.testing.assert_array_equal(a, subsample_indices(pts, 200, np.random.default_rng(5), "fps"))
    assert not np.array_equal(a, subsample_indices(pts, 200, np.random.default_rng(6), "fps"))
    assert len(a) == 200 and np.all(np.diff(a) > 0)


def test_fps_spreads_points_out_more_than_a_uniform_draw():
    pts = np.random.default_rng(1).uniform(size=(3000, 3))

    def min_gap(idx):
        d = np.linalg.norm(pts[idx][:, None] - pts[idx][None], axis=-1)
        return d[np.triu_indices(len(idx), 1)].min()

    fps = subsample_indices(pts, 200, np.random.default_rng(5), "fps")
    uniform = subsample_indices(pts, 200, np.random.default_rng(5), "uniform")
    assert min_gap(fps) > 2 * min_gap(uniform)


def test_farthest_point_indices_is_the_greedy_rule():
    """Each pick is the point with the largest distance to those picked before it (float64 brute
    force on a tie-free cloud), from the given start."""
    pts = np.random.default_rng(2).uniform(size=(300, 3)).astype(np.float32)
    got = farthest_point_indices(pts, 60, start=7)
    d = np.linalg.norm(pts[:, None].astype(np.float64) - pts[None], axis=-1)
    assert got[0] == 7
    for j in range(1, 60):
        assert got[j] == int(np.argmax(d[:, got[:j]].min(axis=1)))


def test_farthest_point_indices_never_repeats_among_duplicates():
    """Once every distinct position is taken the picks go on through the unchosen copies, lowest
    index first: 4 distinct points, each 3 times, give all 12 indices."""
    pts = np.repeat(np.random.default_rng(1).uniform(size=(4, 3)), 3, axis=0)
    got = farthest_point_indices(pts, 12)
    assert sorted(got.tolist()) == list(range(12))
    picked_first = set(got[:4].tolist())
    assert got[4:].tolist() == [i for i in range(12) if i not in picked_first]


@pytest.mark.parametrize("shape, k, start, match", [
    ((3, 3), 4, 0, "0 < k"), ((3, 3), 0, 0, "0 < k"), ((3, 3), 2, 3, "start"), ((5, 2), 2, 0, r"\(N, 3\)"),
])
def test_bad_farthest_point_arguments_raise(shape, k, start, match):
    with pytest.raises(ValueError, match=match):
        farthest_point_indices(np.zeros(shape), k, start)


@pytest.mark.parametrize("kwargs, match", [
    (dict(objects=()), "empty"), (dict(objects=(ID_FLUID, tool_id(0))), "controlled tool"),
    (dict(objects=(tool_id(0), tool_id(0))), "twice"), (dict(max_points=0), "max_points"),
    (dict(sampling="random"), "sampling"), (dict(tool_mode="mesh"), "tool_mode"),
    (dict(noise_sigma=-1.0), "noise_sigma"), (dict(tool_mode="keypoints", max_points=10), "keypoints"),
])
def test_bad_cloud_spec_raises(kwargs, match):
    args = dict(objects=(tool_id(0), ID_BALL))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        CloudSpec(**args)
