"""The servo baseline: its geometry on synthetic tracks, and a real lock-step handover."""

from __future__ import annotations

import numpy as np

from core.transforms import invert, make_pose, transform_points
from perception.pipeline import Track
from policy.cage import CAGE_MAX, CAGE_MIN, cage_count
from policy.servo import PALM_FRONT_M, ServoConfig, ServoPolicy, grasp_pose
from sim_handover.trial.runner import TrialKey, TrialRunner


def synthetic_track(object_points, hand_points):
    return Track(0.0, "tracking", object_points.mean(axis=0), np.zeros(3), np.eye(6), object_points.astype(np.float32),
                 hand_points.astype(np.float32), object_points.mean(axis=0))


def test_cage_count_counts_points_between_the_fingers():
    T_ee = make_pose((0.5, 0.0, 0.4))
    inside = transform_points(T_ee, np.random.default_rng(0).uniform(CAGE_MIN + 1e-3, CAGE_MAX - 1e-3, (30, 3)))
    outside = transform_points(T_ee, np.array([[0.0, 0.0, 0.2], [0.05, 0.0, 0.08], [0.0, 0.0, 0.0]]))
    assert cage_count(np.concatenate([inside, outside]), T_ee) == 30


def test_grasp_targets_the_free_end_from_the_robot_side_without_the_palm_touching():
    rng = np.random.default_rng(1)
    # a bar along x held by a hand at its +x end (toward the person)
    bar = np.column_stack([rng.uniform(0.55, 0.75, 2000), rng.uniform(-0.01, 0.01, 2000), rng.uniform(0.29, 0.31, 2000)])
    hand = np.column_stack([rng.uniform(0.75, 0.85, 500), rng.uniform(-0.04, 0.04, 500), rng.uniform(0.28, 0.32, 500)])
    config = ServoConfig()
    T_ee = make_pose((0.4, 0.0, 0.5))
    grasp = grasp_pose(synthetic_track(bar, hand), T_ee, config, aim=bar.mean(axis=0))
    z = grasp[:3, 2]
    assert z[0] > 0.5 and z[2] < 0  # toward the person, from above the horizontal
    centre = transform_points(grasp, np.array([[0, 0, config.grasp_depth_m]]))[0]
    assert centre[0] < 0.65  # on the free (robot-side) half of the bar
    local = transform_points(invert(grasp), bar)
    assert local[:, 2].min() >= PALM_FRONT_M + config.palm_clearance_m - 1e-6  # palm stays clear
    assert abs(grasp[:3, 1] @ np.array([1.0, 0, 0])) < 0.5  # fingers close across the bar, not along it


def test_servo_hands_over_the_medicine_box_from_perception_only():
    policy = ServoPolicy()
    runner = TrialRunner(TrialKey("medicine_box", "middle", 0, 0), policy)
    full_observation = runner.observation

    def without_truth():  # the servo must manage without the simulator's privileged state
        obs = full_observation()
        obs.privileged = None
        return obs

    runner.observation = without_truth
    result = runner.run()
    assert result.outcome == "success", result
    assert policy.track is not None  # it acted on perception output
    assert len(result.close_reasons) == result.grasp_attempts >= 1
    assert set(result.close_reasons) <= {"cage", "at_grasp"}  # its own close rules (no gate here)
