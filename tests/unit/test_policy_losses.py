"""policy.training.losses: torch pose conversions and losses agree with core.transforms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from core import transforms as tf
from policy.networks import ActionBounds
from policy.training import losses

SETTINGS = settings(max_examples=25, deadline=None)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
coord = st.floats(-0.5, 0.5, allow_nan=False)
delta6 = st.tuples(coord, coord, coord, angle, angle, angle)
quat = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1)


def _t(x):
    return torch.as_tensor(np.asarray(x), dtype=torch.float64)


@SETTINGS
@given(delta6)
def test_pose_from_action_matches_pose_from_delta(d):
    np.testing.assert_allclose(losses.pose_from_action(_t(d)).numpy(), tf.pose_from_delta(d), atol=1e-12)


def test_pose_from_action_batched():
    rng = np.random.default_rng(0)
    d = rng.uniform(-1, 1, size=(5, 3, 6))
    T = losses.pose_from_action(_t(d)).numpy()
    assert T.shape == (5, 3, 4, 4)
    for i in range(5):
        for j in range(3):
            np.testing.assert_allclose(T[i, j], tf.pose_from_delta(d[i, j]), atol=1e-12)


@SETTINGS
@given(coord, coord, coord, quat)
def test_pose_from_goal_matches_make_pose(x, y, z, q):
    g = np.array([*q, x, y, z])
    np.testing.assert_allclose(losses.pose_from_goal(_t(g)).numpy(), tf.make_pose([x, y, z], q), atol=1e-12)


def test_point_matching_zero_for_equal_poses():
    T = losses.pose_from_action(_t(np.random.default_rng(1).uniform(-1, 1, (4, 6))))
    assert float(losses.point_matching_loss(T, T)) == 0.0
    assert losses.point_matching_loss(T, T, reduction="none").shape == (4,)


@SETTINGS
@given(delta6, delta6)
def test_point_matching_matches_numpy(d1, d2):
    T1, T2 = tf.pose_from_delta(d1), tf.pose_from_delta(d2)
    got = float(losses.point_matching_loss(_t(T1), _t(T2)))
    assert got == pytest.approx(tf.point_matching_distance(T1, T2), abs=1e-12)


def test_point_matching_batch_mean_and_mask():
    rng = np.random.default_rng(2)
    d1, d2 = rng.uniform(-1, 1, (6, 6)), rng.uniform(-1, 1, (6, 6))
    ref = np.array([tf.point_matching_distance(tf.pose_from_delta(a), tf.pose_from_delta(b)) for a, b in zip(d1, d2)])
    T1, T2 = losses.pose_from_action(_t(d1)), losses.pose_from_action(_t(d2))
    assert float(losses.point_matching_loss(T1, T2)) == pytest.approx(ref.mean(), abs=1e-12)
    mask = torch.tensor([1, 0, 1, 0, 0, 1], dtype=torch.bool)
    assert float(losses.point_matching_loss(T1, T2, mask=mask)) == pytest.approx(ref[[0, 2, 5]].mean(), abs=1e-12)
    assert float(losses.point_matching_loss(T1, T2, mask=torch.zeros(6, dtype=torch.bool))) == 0.0


def test_bc_and_goal_losses_accept_vectors_or_poses():
    rng = np.random.default_rng(3)
    a, a_star = _t(rng.uniform(-0.1, 0.1, (3, 6))), _t(rng.uniform(-0.1, 0.1, (3, 6)))
    l_vec = losses.bc_loss(a, a_star)
    l_pose = losses.bc_loss(a, losses.pose_from_action(a_star))
    assert float(l_vec) == pytest.approx(float(l_pose), abs=1e-14) and float(l_vec) > 0
    g, g_star = _t(rng.normal(size=(3, 7))), _t(rng.normal(size=(3, 7)))
    assert float(losses.goal_aux_loss(g, g_star)) == pytest.approx(
        float(losses.goal_aux_loss(g, losses.pose_from_goal(g_star))), abs=1e-14
    )


def test_gradients_flow_finite_nonzero():
    torch.manual_seed(0)
    a = (torch.rand(4, 6, dtype=torch.float64) - 0.5).requires_grad_()
    g = torch.randn(4, 7, dtype=torch.float64, requires_grad=True)
    target_a = torch.rand(4, 6, dtype=torch.float64) - 0.5
    target_g = torch.randn(4, 7, dtype=torch.float64)
    loss = losses.bc_loss(a, target_a) + losses.goal_aux_loss(g, target_g)
    loss.backward()
    for x in (a, g):
        assert torch.isfinite(x.grad).all()
        assert (x.grad.abs().sum(-1) > 0).all()


def test_td3_target_hand_made():
    r = torch.tensor([[0.0], [1.0], [0.0]])
    done = torch.tensor([[0.0], [1.0], [0.0]])
    q1 = torch.tensor([[2.0], [5.0], [-1.0]])
    q2 = torch.tensor([[3.0], [4.0], [-2.0]])
    y = losses.td3_target(r, done, q1, q2, gamma=0.95)
    torch.testing.assert_close(y, torch.tensor([[1.9], [1.0], [-1.9]]))
    assert not y.requires_grad


def test_target_policy_smoothing_clips_noise_and_bounds():
    scale = ActionBounds().scale(torch.float64)
    a = torch.tensor([[0.0] * 6, [0.06, -0.06, 0.0, 0.5, -0.5, 0.0]], dtype=torch.float64)
    noise = torch.tensor([[10.0, -10.0, 1.0, 0.0, 10.0, -1.0]] * 2, dtype=torch.float64)
    out = losses.target_policy_smoothing(a, scale, noise_std=0.2, noise_clip=0.5, noise=noise)
    # first row: noise*0.2 clipped to +-0.5 (fraction of the bound)
    exp0 = torch.tensor([0.5, -0.5, 0.2, 0.0, 0.5, -0.2], dtype=torch.float64) * scale
    torch.testing.assert_close(out[0], exp0)
    assert (out.abs() <= scale + 1e-12).all()  # second row pushed past the bound gets clipped
    torch.testing.assert_close(out[1, :2], torch.tensor([0.06, -0.06], dtype=torch.float64))
    rand = losses.target_policy_smoothing(a, scale, generator=torch.Generator().manual_seed(0))
    assert ((rand - a).abs() <= 0.5 * scale + 1e-12).all()


def test_critic_and_actor_loss_wrappers():
    q1 = torch.tensor([[1.0], [2.0]], requires_grad=True)
    q2 = torch.tensor([[0.0], [2.0]], requires_grad=True)
    y = torch.tensor([[1.0], [1.0]])
    assert float(losses.critic_loss(q1, q2, y).detach()) == pytest.approx(0.5 * 0.5 + 0.5 * 1.0)
    a = torch.zeros(2, 6)
    l_bc = losses.actor_loss(a, action_expert=torch.full((2, 6), 0.01))
    assert float(l_bc) == pytest.approx(float(losses.bc_loss(a, torch.full((2, 6), 0.01))))
    l_rl = losses.actor_loss(a, q_of_pred=torch.tensor([[2.0], [4.0]]), action_expert=a, bc_weight=0.2)
    assert float(l_rl) == pytest.approx(-0.8 * 3.0)
    q = torch.tensor([[2.0], [4.0]])
    only_second = losses.actor_loss(a, q_of_pred=q, bc_weight=0.2, q_mask=torch.tensor([False, True]))
    assert float(only_second) == pytest.approx(-0.8 * 4.0)
    assert float(losses.actor_loss(a, q_of_pred=q, bc_weight=0.2, q_mask=torch.zeros(2, dtype=torch.bool))) == 0.0


def test_goal_set_loss_is_the_distance_to_the_nearest_valid_pose_of_the_set():
    rng = np.random.default_rng(5)
    g = _t(rng.normal(size=(3, 7)))
    near, far = _t(rng.normal(size=(3, 7))), _t(rng.normal(size=(3, 7)))
    goal_set = torch.stack([far, near, g], dim=1)  # the prediction itself is the third pose
    per_pose = [losses.point_matching_loss(losses.pose_from_goal(g), losses.pose_from_goal(p), reduction="none")
                for p in (far, near)]
    # the exact answer masked out: the nearer of the other two
    mask = torch.tensor([[True, True, False]] * 3)
    expected = torch.minimum(*per_pose).mean()
    assert float(losses.goal_set_loss(g, goal_set, mask)) == pytest.approx(float(expected), abs=1e-12)
    assert float(losses.goal_set_loss(g, goal_set, torch.ones(3, 3, dtype=torch.bool))) == pytest.approx(0.0, abs=1e-12)
    # a set of one pose is goal_aux_loss; samples with no valid pose are left out
    one = torch.tensor([[True, False, False], [False, False, False], [False, False, False]])
    assert float(losses.goal_set_loss(g, goal_set, one)) == pytest.approx(
        float(losses.goal_aux_loss(g[:1], far[:1])), abs=1e-12)
    none = losses.goal_set_loss(g, goal_set, torch.zeros(3, 3, dtype=torch.bool))
    assert float(none) == 0.0 and torch.isfinite(none)


def test_goal_set_loss_gradient_pulls_toward_the_nearest_pose_only():
    g = torch.tensor([[1.0, 0, 0, 0, 0.0, 0.0, 0.0]], dtype=torch.float64, requires_grad=True)
    near = torch.tensor([1.0, 0, 0, 0, 0.02, 0.0, 0.0], dtype=torch.float64)
    far = torch.tensor([1.0, 0, 0, 0, 0.0, -0.3, 0.0], dtype=torch.float64)
    losses.goal_set_loss(g, torch.stack([far, near])[None], torch.ones(1, 2, dtype=torch.bool)).backward()
    assert torch.isfinite(g.grad).all()
    assert g.grad[0, 4] < 0 and g.grad[0, 5] == 0  # toward +x (near), nothing toward -y (far)
