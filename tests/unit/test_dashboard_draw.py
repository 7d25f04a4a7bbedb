"""Drawing helpers of the dashboard (app/dashboard/draw.py) and the live session's trial order."""

from __future__ import annotations

import numpy as np

from app.dashboard.draw import POINT_COLORS, point_colors, pose_to_viser, view_points
from app.nodes.sim_node import endless_keys
from core.camera import Label
from core.transforms import make_pose, rotation_from_quat


def test_point_colours_by_label():
    labels = np.array([Label.OBJECT, Label.HAND, Label.BACKGROUND, Label.ROBOT, Label.OBJECT], np.uint8)
    colors = point_colors(labels)
    assert colors.shape == (5, 3) and colors.dtype == np.uint8
    assert tuple(colors[0]) == POINT_COLORS[Label.OBJECT] == tuple(colors[4])
    assert tuple(colors[1]) == POINT_COLORS[Label.HAND]
    assert POINT_COLORS[Label.OBJECT] != POINT_COLORS[Label.HAND]


def test_view_points_keeps_foreground_and_thins_background():
    labels = np.array([Label.BACKGROUND] * 1000 + [Label.OBJECT] * 50 + [Label.HAND] * 30 + [Label.ROBOT] * 20, np.uint8)
    points = np.arange(len(labels) * 3, dtype=np.float32).reshape(-1, 3)
    kept_points, kept_labels = view_points(points, labels, max_background=100)
    for label, n in ((Label.OBJECT, 50), (Label.HAND, 30), (Label.ROBOT, 20)):
        assert np.sum(kept_labels == label) == n
    assert 0 < np.sum(kept_labels == Label.BACKGROUND) <= 100
    assert len(kept_points) == len(kept_labels)
    # few background points: all kept, order preserved
    kept_points, kept_labels = view_points(points, labels, max_background=5000)
    np.testing.assert_array_equal(kept_points, points)


def test_pose_to_viser_is_wxyz():
    T = make_pose((0.1, -0.2, 0.3), rotation_from_quat([np.cos(0.4), 0.0, 0.0, np.sin(0.4)]))
    wxyz, position = pose_to_viser(T)
    np.testing.assert_allclose(position, [0.1, -0.2, 0.3])
    np.testing.assert_allclose(wxyz, [np.cos(0.4), 0.0, 0.0, np.sin(0.4)], atol=1e-12)


def test_endless_keys_cycle_objects_and_settings_then_repeat():
    keys = endless_keys(["mug", "pen"], ["left", "right"], seed=7)
    got = [next(keys) for _ in range(6)]
    assert [(k.object, k.setting, k.repeat) for k in got] == [
        ("mug", "left", 0), ("mug", "right", 0), ("pen", "left", 0), ("pen", "right", 0),
        ("mug", "left", 1), ("mug", "right", 1)]
    assert all(k.seed == 7 for k in got)
