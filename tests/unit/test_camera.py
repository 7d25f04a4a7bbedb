"""Tests of the simulated ray-cast RGB-D camera (sim_handover.camera)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from core.camera import CameraConfig, Frame, Label, backproject_pixels, frame_to_points, project_points
from core.transforms import invert, transform_points
from sim_handover.camera import LabelledMesh, RaycastCamera

# A camera at the origin looking along +x makes the geometry easy to reason about: depth is
# the world x coordinate, image right is world -y and image down is world -z.
AXIS_CONFIG = CameraConfig(position=(0.0, 0.0, 0.0), look_at=(1.0, 0.0, 0.0), up=(0.0, 0.0, 1.0))


def box(center, size, label) -> LabelledMesh:
    """Axis-aligned box as 8 vertices and 12 triangles."""
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    vertices = (corners * np.asarray(size) + np.asarray(center)).astype(np.float32)
    # Corner index = 4*ix + 2*iy + iz; two triangles per face.
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    triangles = np.array([t for a, b, c, d in faces for t in ((a, b, c), (a, c, d))], dtype=np.uint32)
    return LabelledMesh(vertices, triangles, int(label))


def wall_at(x: float) -> LabelledMesh:
    """A 6 m x 6 m slab whose front face is the plane world x = ``x`` (fills the AXIS view)."""
    return box((x + 0.05, 0.0, 0.0), (0.1, 6.0, 6.0), Label.BACKGROUND)


def pixel_of(config: CameraConfig, point) -> tuple[int, int]:
    """(row, col) of the pixel whose centre is nearest to the projection of ``point``."""
    uv, _ = project_points(config.intrinsics(), config.T_world_camera(), np.array([point], float))
    u, v = np.rint(uv[0]).astype(int)
    return v, u


def test_box_depth_is_analytic_z_depth():
    config = AXIS_CONFIG
    frame = RaycastCamera(config).render(
        [box((1.0, 0.0, 0.0), (0.2, 0.2, 0.2), Label.OBJECT)], np.random.default_rng(0), capture_time=1.25, noise=False
    )
    assert frame.depth.shape == (config.height, config.width) and frame.depth.dtype == np.float32
    assert frame.labels.shape == (config.height, config.width) and frame.labels.dtype == np.uint8
    assert frame.capture_time == 1.25
    np.testing.assert_array_equal(frame.T_world_camera, config.T_world_camera())
    np.testing.assert_array_equal(frame.intrinsics, config.intrinsics())

    row, col = pixel_of(config, (0.9, 0.0, 0.0))
    assert frame.depth[row, col] == pytest.approx(0.9, abs=1e-4)
    assert frame.labels[row, col] == Label.OBJECT
    # The front face is fronto-parallel, so its z-depth is 0.9 at every pixel, even where the
    # ray is long and oblique: this checks depth is along the optical axis, not ray length.
    on_box = frame.labels == Label.OBJECT
    np.testing.assert_allclose(frame.depth[on_box], 0.9, atol=1e-4)
    # Its silhouette spans fx * 0.1 / 0.9 = 28 px either side of the principal point.
    cols = np.nonzero(on_box.any(axis=0))[0]
    half_width = config.fx * 0.1 / 0.9
    assert abs(cols.min() - (config.cx - half_width)) <= 1.0
    assert abs(cols.max() - (config.cx + half_width)) <= 1.0
    assert np.all(frame.depth[~on_box] == 0.0) and np.all(frame.labels[~on_box] == Label.BACKGROUND)


def test_labels_appear_in_the_right_regions():
    config = AXIS_CONFIG
    meshes = [
        box((1.0, 0.15, 0.0), (0.1, 0.1, 0.1), Label.OBJECT),  # world +y = image left
        box((1.0, -0.15, 0.0), (0.1, 0.1, 0.1), Label.HAND),  # image right
        wall_at(2.0),  # the table/room: hit, but BACKGROUND
    ]
    frame = RaycastCamera(config).render(meshes, np.random.default_rng(0), noise=False)
    for center, label in [((0.95, 0.15, 0.0), Label.OBJECT), ((0.95, -0.15, 0.0), Label.HAND)]:
        assert frame.labels[pixel_of(config, center)] == label
    _, object_cols = np.nonzero(frame.labels == Label.OBJECT)
    _, hand_cols = np.nonzero(frame.labels == Label.HAND)
    assert len(object_cols) > 100 and len(hand_cols) > 100
    assert object_cols.max() < config.cx < hand_cols.min()
    background = frame.labels == Label.BACKGROUND
    np.testing.assert_allclose(frame.depth[background], 2.0, atol=1e-4)  # the wall, seen
    assert not np.any(frame.labels == Label.ROBOT)


def test_frame_to_points_lie_on_the_box_front_face():
    frame = RaycastCamera(AXIS_CONFIG).render(
        [box((1.0, 0.0, 0.0), (0.2, 0.2, 0.2), Label.OBJECT), wall_at(2.0)], np.random.default_rng(0), noise=False
    )
    points, labels = frame_to_points(frame)
    assert points.dtype == np.float32 and points.shape == (np.count_nonzero(frame.depth), 3)
    assert labels.dtype == np.uint8 and labels.shape == (len(points),)
    front = points[labels == Label.OBJECT]
    assert len(front) > 1000
    np.testing.assert_allclose(front[:, 0], 0.9, atol=1e-3)
    assert np.all(np.abs(front[:, 1:]) <= 0.1 + 1e-3)
    np.testing.assert_allclose(points[labels == Label.BACKGROUND][:, 0], 2.0, atol=1e-3)


def test_frame_to_points_on_an_oblique_view_lie_on_the_box_surface():
    # The default camera looks down and sideways at the box, so it sees several faces.
    config = CameraConfig()
    center, half = np.array([0.6, 0.0, 0.3]), np.array([0.1, 0.15, 0.1])
    frame = RaycastCamera(config).render([box(center, 2 * half, Label.OBJECT)], np.random.default_rng(0), noise=False)
    points, labels = frame_to_points(frame)
    assert len(points) > 1000 and np.all(labels == Label.OBJECT)
    # For a point on an axis-aligned box surface, max_i(|p_i - c_i| - h_i) is exactly 0.
    np.testing.assert_allclose((np.abs(points - center) - half).max(axis=1), 0.0, atol=1e-3)


@pytest.mark.parametrize("distance", [1.0, 2.0])
def test_noise_std_and_dropout_fraction_match_the_config(distance):
    config = AXIS_CONFIG
    frame = RaycastCamera(config).render([wall_at(distance)], np.random.default_rng(7))
    valid = frame.depth > 0
    sigma = config.noise_std_base_m + config.noise_std_quadratic * distance**2
    errors = frame.depth[valid] - distance
    assert abs(errors.mean()) < 0.1 * sigma
    assert errors.std() == pytest.approx(sigma, rel=0.3)
    # The wall fills the view, so there are no depth edges: only random dropout is missing.
    assert 1.0 - valid.mean() == pytest.approx(config.dropout_prob, rel=0.25)


def test_custom_noise_config_is_used():
    config = dataclasses.replace(AXIS_CONFIG, noise_std_base_m=0.004, noise_std_quadratic=0.002, dropout_prob=0.1)
    frame = RaycastCamera(config).render([wall_at(1.0)], np.random.default_rng(3))
    valid = frame.depth > 0
    assert (frame.depth[valid] - 1.0).std() == pytest.approx(0.006, rel=0.3)
    assert 1.0 - valid.mean() == pytest.approx(0.1, rel=0.1)


def test_edge_dropout_removes_flying_pixels_at_discontinuities_only():
    # Noise and random dropout off, so only the edge test can remove pixels.
    config = dataclasses.replace(AXIS_CONFIG, noise_std_base_m=0.0, noise_std_quadratic=0.0, dropout_prob=0.0)
    camera = RaycastCamera(config)
    meshes = [
        box((1.0, 0.0, 0.0), (0.2, 0.2, 0.2), Label.OBJECT),  # 0.6 m in front of the wall
        box((1.59, 0.3, 0.0), (0.02, 0.1, 0.1), Label.HAND),  # a 2 cm step on the wall
        wall_at(1.6),
    ]
    clean = camera.render(meshes, np.random.default_rng(0), noise=False)
    noisy = camera.render(meshes, np.random.default_rng(0), noise=True)
    dropped = (clean.depth > 0) & (noisy.depth == 0)
    # Exactly the pixels with a 4-neighbour across the box silhouette.
    on_box = clean.labels == Label.OBJECT
    padded = np.pad(on_box, 1, mode="edge")
    neighbours_differ = (
        (padded[1:-1, :-2] != on_box) | (padded[1:-1, 2:] != on_box) | (padded[:-2, 1:-1] != on_box) | (padded[2:, 1:-1] != on_box)
    )
    np.testing.assert_array_equal(dropped, neighbours_differ)
    # The 2 cm step is below edge_dropout_m, so the small plate keeps all its pixels.
    np.testing.assert_array_equal(noisy.labels == Label.HAND, clean.labels == Label.HAND)


def test_readings_outside_the_depth_range_are_missing():
    config = AXIS_CONFIG
    camera = RaycastCamera(config)
    too_close = box((0.15, 0.0, 0.0), (0.1, 0.1, 0.1), Label.HAND)  # front face at 0.1 m
    frame = camera.render([too_close, wall_at(config.depth_max_m + 0.5)], np.random.default_rng(0), noise=False)
    assert not frame.depth.any() and not frame.labels.any()
    frame = camera.render([wall_at(config.depth_max_m - 0.1)], np.random.default_rng(0), noise=False)
    assert frame.depth.all()


def test_same_seed_same_frame_different_seed_different_frame():
    camera = RaycastCamera(CameraConfig())
    meshes = [box((0.6, 0.0, 0.3), (0.2, 0.2, 0.2), Label.OBJECT), box((0.6, 0.0, -0.02), (1.5, 1.5, 0.04), Label.BACKGROUND)]
    a = camera.render(meshes, np.random.default_rng(42))
    b = camera.render(meshes, np.random.default_rng(42))
    c = camera.render(meshes, np.random.default_rng(43))
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert not np.array_equal(a.depth, c.depth)


def test_roi_casts_only_its_rectangle_and_sees_the_same_inside():
    # Noise std and random dropout off but noise=True, so the (deterministic) edge test runs
    # too: it must give the same answer on the ROI border as in the full image.
    base = dataclasses.replace(CameraConfig(), noise_std_base_m=0.0, noise_std_quadratic=0.0, dropout_prob=0.0)
    # An ROI box smaller than the object, so the object's silhouette crosses the rectangle.
    roi_config = dataclasses.replace(base, roi_min=(0.5, -0.05, 0.25), roi_max=(0.7, 0.05, 0.45))
    meshes = [box((0.6, 0.0, 0.3), (0.2, 0.3, 0.3), Label.OBJECT), box((0.6, 0.0, -0.02), (1.5, 1.5, 0.04), Label.BACKGROUND)]
    full_camera, roi_camera = RaycastCamera(base), RaycastCamera(roi_config)
    assert full_camera.roi_rect == (0, 0, base.width, base.height)

    u0, v0, u1, v1 = roi_camera.roi_rect
    corners = np.array([[x, y, z] for x in (0.5, 0.7) for y in (-0.05, 0.05) for z in (0.25, 0.45)])
    uv, _ = project_points(roi_config.intrinsics(), roi_config.T_world_camera(), corners)
    # The rectangle covers every projected corner, with at most a pixel of rounding slack.
    assert u0 <= uv[:, 0].min() and uv[:, 0].max() < u1 and v0 <= uv[:, 1].min() and uv[:, 1].max() < v1
    assert uv[:, 0].min() - u0 <= 1 and u1 - uv[:, 0].max() <= 2 and uv[:, 1].min() - v0 <= 1 and v1 - uv[:, 1].max() <= 2

    for noise in (False, True):
        full = full_camera.render(meshes, np.random.default_rng(0), noise=noise)
        roi = roi_camera.render(meshes, np.random.default_rng(0), noise=noise)
        inside = np.zeros(full.depth.shape, bool)
        inside[v0:v1, u0:u1] = True
        assert np.all(roi.depth[~inside] == 0.0) and np.all(roi.labels[~inside] == Label.BACKGROUND)
        np.testing.assert_array_equal(roi.depth[inside], full.depth[inside])
        np.testing.assert_array_equal(roi.labels[inside], full.labels[inside])
        assert np.any(roi.labels[inside] == Label.OBJECT) and np.any(roi.labels[inside] == Label.BACKGROUND)
        assert np.any(full.depth[~inside] > 0)  # there was something to see outside


def test_focus_casts_only_around_focus_meshes_and_sees_every_focus_pixel():
    base = dataclasses.replace(CameraConfig(), noise_std_base_m=0.0, noise_std_quadratic=0.0, dropout_prob=0.0)
    focus_config = dataclasses.replace(base, focus_labels=(Label.OBJECT, Label.HAND))
    obj = box((0.6, 0.0, 0.3), (0.1, 0.06, 0.04), Label.OBJECT)
    hand = box((0.72, 0.0, 0.3), (0.1, 0.08, 0.03), Label.HAND)
    robot = box((0.3, -0.2, 0.4), (0.1, 0.1, 0.3), Label.ROBOT)  # away from the object
    table = box((0.6, 0.0, -0.02), (1.5, 1.5, 0.04), Label.BACKGROUND)
    meshes = [obj, hand, robot, table]
    full_camera, focus_camera = RaycastCamera(base), RaycastCamera(focus_config)
    u0, v0, u1, v1 = focus_camera.cast_rect(meshes)
    assert 0 < (u1 - u0) * (v1 - v0) < base.width * base.height / 4  # far fewer rays
    for noise in (False, True):
        full = full_camera.render(meshes, np.random.default_rng(0), noise=noise)
        focus = focus_camera.render(meshes, np.random.default_rng(0), noise=noise)
        for label in (Label.OBJECT, Label.HAND):  # every object and hand pixel is still seen
            np.testing.assert_array_equal(focus.labels == label, full.labels == label)
        inside = np.zeros(full.depth.shape, bool)
        inside[v0:v1, u0:u1] = True
        np.testing.assert_array_equal(focus.depth[inside], full.depth[inside])
        assert np.all(focus.depth[~inside] == 0.0)
        assert np.any(full.labels == Label.ROBOT) and not np.any(focus.labels == Label.ROBOT)
    # without any focus mesh in the scene the whole ROI is cast
    assert focus_camera.cast_rect([robot, table]) == focus_camera.roi_rect


def test_roi_out_of_view_and_roi_around_the_camera():
    behind = dataclasses.replace(AXIS_CONFIG, roi_min=(-2.0, -0.5, -0.5), roi_max=(-1.0, 0.5, 0.5))
    camera = RaycastCamera(behind)
    assert camera.roi_rect == (0, 0, 0, 0)
    frame = camera.render([wall_at(1.0)], np.random.default_rng(0), noise=False)
    assert not frame.depth.any() and not frame.labels.any()
    # A box containing the camera projects to an unbounded region: every pixel is cast.
    around = dataclasses.replace(AXIS_CONFIG, roi_min=(-1.0, -1.0, -1.0), roi_max=(1.0, 1.0, 1.0))
    assert RaycastCamera(around).roi_rect == (0, 0, AXIS_CONFIG.width, AXIS_CONFIG.height)


def test_config_rejects_inconsistent_values():
    with pytest.raises(ValueError):
        CameraConfig(roi_min=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        CameraConfig(roi_min=(1.0, 0.0, 0.0), roi_max=(0.0, 1.0, 1.0))
    with pytest.raises(ValueError):
        CameraConfig(position=(0.0, 0.0, 1.0), look_at=(0.0, 0.0, 0.0))  # looks along up
    with pytest.raises(ValueError):
        CameraConfig(depth_min_m=3.0, depth_max_m=2.0)


coordinate = st.floats(-2.0, 2.0, allow_nan=False)
vector = st.tuples(coordinate, coordinate, coordinate)


def checked_config(position, look_at) -> CameraConfig:
    forward = np.subtract(look_at, position)
    assume(np.linalg.norm(forward) > 0.1)
    assume(np.linalg.norm(np.cross(forward / np.linalg.norm(forward), (0.0, 0.0, 1.0))) > 0.1)
    return CameraConfig(position=position, look_at=look_at)


@settings(max_examples=25, deadline=None)
@given(position=vector, look_at=vector)
def test_T_world_camera_looks_at_look_at(position, look_at):
    config = checked_config(position, look_at)
    T = config.T_world_camera()
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    target_in_camera = transform_points(invert(T), np.array(look_at))
    # On the optical axis (x = y = 0), in front of the camera.
    np.testing.assert_allclose(target_in_camera[:2], 0.0, atol=1e-9)
    assert target_in_camera[2] == pytest.approx(np.linalg.norm(np.subtract(look_at, position)))
    # OpenCV: image y points down, so world up has a negative camera-y component.
    assert R[:, 1] @ np.array(config.up) < 0.0


@settings(max_examples=25, deadline=None)
@given(
    position=vector,
    look_at=vector,
    u=st.integers(0, 319),
    v=st.integers(0, 287),
    depth=st.floats(0.25, 2.5),
)
def test_projection_and_back_projection_round_trip(position, look_at, u, v, depth):
    config = checked_config(position, look_at)
    K, T = config.intrinsics(), config.T_world_camera()
    # float64 world point -> pixel and depth -> the same point.
    point = backproject_pixels(K, T, np.array([[u + 0.3, v - 0.2]]), np.array([depth]))
    uv, z = project_points(K, T, point)
    np.testing.assert_allclose(uv[0], (u + 0.3, v - 0.2), atol=1e-9)
    assert z[0] == pytest.approx(depth, abs=1e-12)
    np.testing.assert_allclose(backproject_pixels(K, T, uv, z), point, atol=1e-12)
    # A frame with one measured pixel: frame_to_points gives the point that projects back to it.
    frame_depth = np.zeros((config.height, config.width), np.float32)
    frame_depth[v, u] = depth
    frame_labels = np.zeros_like(frame_depth, dtype=np.uint8)
    frame_labels[v, u] = Label.HAND
    points, labels = frame_to_points(Frame(frame_depth, frame_labels, T, K, 0.0))
    assert points.shape == (1, 3) and labels.tolist() == [Label.HAND]
    uv, z = project_points(K, T, points.astype(float))
    np.testing.assert_allclose(uv[0], (u, v), atol=2e-3)  # float32 points
    assert z[0] == pytest.approx(depth, abs=1e-5)
