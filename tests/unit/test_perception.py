"""Perception: point-cloud processing and Kalman tracking, on synthetic data."""

from __future__ import annotations

import numpy as np
import pytest

from perception.cloud import HAND_LABEL, OBJECT_LABEL, CloudConfig, resample, split_cloud
from perception.pipeline import Perception
from perception.tracker import ObjectTracker, TrackerConfig


def box_points(centre, size, n, rng):
    return (np.asarray(centre) + (rng.random((n, 3)) - 0.5) * np.asarray(size)).astype(np.float32)


def test_resample_gives_exactly_n_points_from_the_input():
    rng = np.random.default_rng(0)
    few = rng.random((10, 3)).astype(np.float32)
    many = rng.random((5000, 3)).astype(np.float32)
    for pts in (few, many):
        out = resample(pts, 1024, rng)
        assert out.shape == (1024, 3)
        assert {tuple(p) for p in out} <= {tuple(p) for p in pts}
    assert {tuple(p) for p in resample(few, 1024, rng)} == {tuple(p) for p in few}  # none lost
    assert resample(np.zeros((0, 3)), 1024, rng).shape == (0, 3)


def test_split_cloud_separates_object_and_hand_and_crops_the_workspace():
    rng = np.random.default_rng(1)
    obj = box_points((0.6, 0.0, 0.3), (0.1, 0.05, 0.03), 3000, rng)
    hand = box_points((0.7, 0.0, 0.3), (0.08, 0.08, 0.03), 2000, rng)
    far = box_points((3.0, 0.0, 0.3), (0.1, 0.1, 0.1), 500, rng)  # outside the workspace
    stray = np.array([[0.6, 0.0, 0.6]], np.float32)  # an object-labelled flying pixel
    points = np.concatenate([obj, hand, far, stray])
    labels = np.concatenate([np.full(3000, OBJECT_LABEL), np.full(2000, HAND_LABEL), np.full(500, OBJECT_LABEL), [OBJECT_LABEL]])
    config = CloudConfig()
    split = split_cloud(points, labels.astype(np.uint8), config, rng)
    assert split.object_points.shape == (config.n_object_points, 3)
    assert 0 < len(split.hand_points) <= config.max_hand_points
    assert np.all(np.abs(split.object_points - [0.6, 0.0, 0.3]) < [0.051, 0.026, 0.016])  # far and stray gone
    assert np.all(split.hand_points[:, 0] > 0.65)
    np.testing.assert_allclose(split.object_centroid, [0.6, 0.0, 0.3], atol=0.003)


def test_split_cloud_without_object_points_is_no_measurement():
    rng = np.random.default_rng(2)
    hand = box_points((0.7, 0.0, 0.3), (0.08, 0.08, 0.03), 500, rng)
    split = split_cloud(hand, np.full(500, HAND_LABEL, np.uint8), CloudConfig(), rng)
    assert split.object_centroid is None and split.object_points.shape == (0, 3)


def synthetic_track(tracker, times, positions, noise, rng, drop=lambda i: False):
    states = []
    for i, (t, p) in enumerate(zip(times, positions)):
        z = None if drop(i) else p + rng.normal(0, noise, 3)
        states.append(tracker.update(z, t))
    return states


def test_tracker_converges_on_a_moving_object():
    rng = np.random.default_rng(3)
    times = np.arange(90) / 30.0
    velocity = np.array([0.0, -0.15, 0.02])
    positions = np.array([0.6, 0.2, 0.3]) + times[:, None] * velocity
    tracker = ObjectTracker(TrackerConfig(measurement_std_m=0.004))
    states = synthetic_track(tracker, times, positions, 0.004, rng)
    late = states[45:]
    pos_err = np.array([np.linalg.norm(s.position - p) for s, p in zip(late, positions[45:])])
    raw_err = 0.004 * np.sqrt(3)
    assert np.sqrt(np.mean(pos_err**2)) < raw_err  # better than the raw measurements
    np.testing.assert_allclose(states[-1].velocity, velocity, atol=0.06)  # from a standing start
    assert all(s.status == "tracking" for s in late)


def test_tracker_predicts_through_dropped_frames_with_growing_covariance_then_loses_the_track():
    rng = np.random.default_rng(4)
    times = np.arange(60) / 30.0
    velocity = np.array([0.0, 0.2, 0.0])
    positions = np.array([0.6, -0.2, 0.3]) + times[:, None] * velocity
    config = TrackerConfig(lost_after_s=0.5)
    tracker = ObjectTracker(config)
    states = synthetic_track(tracker, times, positions, 0.003, rng, drop=lambda i: 30 <= i < 40)
    gap = states[30:40]
    assert all(s.status == "predicting" for s in gap)
    traces = [np.trace(s.covariance[:3, :3]) for s in gap]
    assert all(b > a for a, b in zip(traces, traces[1:]))
    # the prediction keeps following the motion through the gap
    assert np.linalg.norm(gap[-1].position - positions[39]) < 0.02
    assert states[40].status == "tracking"
    # no measurement for longer than lost_after_s: lost, then restarted by the next one
    lost = tracker.update(None, times[-1] + 0.6)
    assert lost.status == "lost"
    restarted = tracker.update(np.array([0.5, 0.0, 0.3]), times[-1] + 0.7)
    assert restarted.status == "tracking"
    np.testing.assert_allclose(restarted.position, [0.5, 0.0, 0.3])


def test_tracker_gates_outliers():
    rng = np.random.default_rng(5)
    tracker = ObjectTracker()
    times = np.arange(30) / 30.0
    synthetic_track(tracker, times, np.tile([0.6, 0.0, 0.3], (30, 1)), 0.003, rng)
    state = tracker.update(np.array([0.9, 0.0, 0.3]), 1.0 + 1 / 30)  # a 30 cm jump: not the object
    assert tracker.rejected == 1 and state.status == "predicting"
    np.testing.assert_allclose(state.position, [0.6, 0.0, 0.3], atol=0.01)


def test_predict_at_looks_ahead_without_changing_the_filter():
    tracker = ObjectTracker()
    for i in range(30):
        tracker.update(np.array([0.6, 0.1 * i / 30, 0.3]), i / 30)
    before = tracker.state(29 / 30)
    ahead = tracker.predict_at(29 / 30 + 0.1)
    assert ahead[1] == pytest.approx(before.position[1] + before.velocity[1] * 0.1)
    np.testing.assert_array_equal(tracker.state(29 / 30).position, before.position)


def test_perception_step_keeps_points_through_a_missing_view():
    rng = np.random.default_rng(6)
    perception = Perception()
    obj = box_points((0.6, 0.0, 0.3), (0.1, 0.05, 0.03), 2000, rng)
    labels = np.full(len(obj), OBJECT_LABEL, np.uint8)
    first = perception.step(obj, labels, 0.0)
    assert first.status == "tracking" and first.object_points.shape == (1024, 3)
    blind = perception.step(np.zeros((0, 3), np.float32), np.zeros(0, np.uint8), 1 / 30)
    assert blind.status == "predicting" and blind.measured_centroid is None
    assert blind.object_points.shape == (1024, 3)
