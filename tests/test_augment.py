"""The half-turn augmentation is the gripper's symmetry applied exactly to every hand-frame field."""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from policy.augment import half_turn, random_half_turn
from policy.gaddpg import goal_pose
from policy.replay import ReplayBuffer
from policy.training.config import TrainConfig
from policy.training.loop import mixed_batch
from sim_handover.transforms import (
    invert,
    make_pose,
    point_matching_distance,
    pose_from_delta,
    quat_from_rotation,
    rotation_about_axis,
    transform_points,
)

HALF_TURN = make_pose(rotation=rotation_about_axis((0.0, 0.0, 1.0), np.pi))

translation = st.floats(-0.06, 0.06)
angle = st.floats(-np.pi / 6, np.pi / 6)
action = st.tuples(translation, translation, translation, angle, angle, angle).map(
    lambda a: np.asarray(a, np.float32))


def _goal(a: np.ndarray) -> np.ndarray:
    T = pose_from_delta(a.astype(np.float64) * 3)  # a grasp some way off, any orientation
    return np.concatenate([quat_from_rotation(T[:3, :3]), T[:3, 3]]).astype(np.float32)


def _batch(actions: list[np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
    n = len(actions)
    return {"points": rng.normal(size=(n, 5, 3)).astype(np.float32),
            "next_points": rng.normal(size=(n, 5, 3)).astype(np.float32),
            "labels": rng.integers(0, 2, (n, 5)).astype(np.uint8), "remaining": rng.random(n).astype(np.float32),
            "action": np.stack(actions), "expert_action": np.stack(actions[::-1]),
            "goal": np.stack([_goal(a) for a in actions]), "reward": rng.random(n).astype(np.float32)}


@settings(max_examples=60, deadline=None)
@given(st.lists(action, min_size=2, max_size=6), st.integers(0, 2**31 - 1))
def test_a_turned_step_is_the_scene_seen_from_the_half_turned_hand(actions, seed):
    rng = np.random.default_rng(seed)
    batch = _batch(actions, rng)
    before = {k: v.copy() for k, v in batch.items()}
    turned = rng.random(len(actions)) < 0.5
    out = half_turn(batch, turned)
    for k in batch:  # the input is untouched
        np.testing.assert_array_equal(batch[k], before[k])
    for i in range(len(actions)):
        if not turned[i]:
            for k in batch:
                np.testing.assert_array_equal(out[k][i], batch[k][i])
            continue
        R = HALF_TURN
        np.testing.assert_allclose(out["points"][i], transform_points(R, batch["points"][i]), atol=1e-6)
        np.testing.assert_allclose(out["next_points"][i], transform_points(R, batch["next_points"][i]), atol=1e-6)
        for k in ("action", "expert_action"):
            np.testing.assert_allclose(pose_from_delta(out[k][i]), R @ pose_from_delta(batch[k][i]) @ invert(R),
                                       atol=1e-5)
        np.testing.assert_allclose(goal_pose(out["goal"][i]), R @ goal_pose(batch["goal"][i]) @ invert(R), atol=1e-5)
        for k in ("labels", "remaining", "reward"):
            np.testing.assert_array_equal(out[k][i], batch[k][i])
    # the loss's point matching is blind to the turn (the keypoints map onto each other) ...
    a, b = pose_from_delta(batch["action"][0]), pose_from_delta(batch["expert_action"][0])
    ta, tb = pose_from_delta(out["action"][0]), pose_from_delta(out["expert_action"][0])
    np.testing.assert_allclose(point_matching_distance(ta, tb), point_matching_distance(a, b), atol=1e-5)
    # ... and a second turn undoes the first
    again = half_turn(out, turned)
    for k in batch:
        np.testing.assert_allclose(again[k], batch[k], atol=1e-6)


def test_mixed_batches_turn_about_the_configured_share_and_draw_nothing_when_off():
    buffer = ReplayBuffer(capacity=64, n_points=5)
    rng = np.random.default_rng(0)
    for _ in range(4):
        n = 16
        steps = _batch([rng.uniform(-0.05, 0.05, 6).astype(np.float32) for _ in range(n)], rng)
        del steps["next_points"]
        buffer.add_episode({**steps, "has_expert": np.ones(n, bool), "has_goal": np.ones(n, bool),
                            "done": np.arange(n) == n - 1})
    config = TrainConfig()
    off = mixed_batch(buffer, buffer, config, np.random.default_rng(1))
    plain = np.random.default_rng(1)
    n_on = int(round(config.optim.batch_size * config.optim.onpolicy_fraction))
    expected = np.concatenate([buffer.sample(config.optim.batch_size - n_on, plain)["points"],
                               buffer.sample(n_on, plain)["points"]])
    np.testing.assert_array_equal(off["points"], expected)
    always = dataclasses.replace(config, optim=dataclasses.replace(config.optim, half_turn_augment=1.0))
    turned = mixed_batch(buffer, buffer, always, np.random.default_rng(1))
    np.testing.assert_allclose(turned["points"][..., :2], -off["points"][..., :2])
    np.testing.assert_array_equal(turned["points"][..., 2], off["points"][..., 2])
    half = random_half_turn(off, np.random.default_rng(2))
    share = np.mean(np.any(half["points"] != off["points"], axis=(1, 2)))
    assert 0.3 < share < 0.7
