"""policy.fused_actor: the folded inference form computes what the plain actor computes."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from policy.fused_actor import FusedActor, fold_linear_norm
from policy.networks import Actor
from policy.pointnet import ChannelNorm, TrunkConfig


def _clouds(batch: int, n: int = 1024, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    pts = (torch.rand(batch, n, 3, generator=g) - 0.5) * torch.tensor([0.1, 0.06, 0.03]) + torch.tensor([0.0, 0.0, 0.3])
    hand = (torch.rand(batch, n, 1, generator=g) < 0.2).float()  # a label channel, as with hand points
    return pts, hand, torch.randint(1, 21, (batch,), generator=g).float()


def _actor_with_running_statistics(trunk: TrunkConfig, seed: int = 0) -> Actor:
    """An actor whose BatchNorm layers hold statistics far from the initial (0, 1), and
    non-trivial affine weights, so that a wrong fold cannot pass unseen."""
    torch.manual_seed(seed)
    actor = Actor(trunk=trunk)
    with torch.no_grad():
        for module in actor.modules():
            if isinstance(module, torch.nn.BatchNorm1d):
                module.weight.uniform_(0.5, 2.0)
                module.bias.uniform_(-0.5, 0.5)
        actor.train()
        pts, hand, remaining = _clouds(16, seed=seed + 1)
        for _ in range(3):
            actor(pts * 3.0 + 0.1, hand, remaining)
    return actor.eval()


@pytest.mark.parametrize("batch", [1, 3])
def test_the_fused_actor_gives_the_plain_actors_actions_and_goals(batch):
    actor = _actor_with_running_statistics(TrunkConfig())
    fused = FusedActor(actor)
    pts, hand, remaining = _clouds(batch, seed=5)
    with torch.no_grad():
        action, goal = actor(pts, hand, remaining)
    fused_action, fused_goal = fused(pts, hand, remaining)
    assert action.abs().max() > 1e-3  # the comparison is not of zeros
    torch.testing.assert_close(fused_action, action, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(fused_goal, goal, rtol=1e-4, atol=1e-6)


def test_without_normalisation_the_biases_are_kept_and_layer_norm_is_refused():
    trunk = dataclasses.replace(TrunkConfig(), norm="none")
    torch.manual_seed(2)
    actor = Actor(trunk=trunk).eval()
    pts, hand, remaining = _clouds(2, seed=3)
    with torch.no_grad():
        expected = actor(pts, hand, remaining)
    for got, want in zip(FusedActor(actor)(pts, hand, remaining), expected):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="layer"):
        FusedActor(Actor(trunk=dataclasses.replace(TrunkConfig(), norm="layer")))


def test_a_folded_layer_is_the_linear_layer_then_its_batch_norm():
    torch.manual_seed(0)
    linear, norm = torch.nn.Linear(5, 4, bias=False), ChannelNorm(4, "batch")
    norm.norm.running_mean.uniform_(-1, 1)
    norm.norm.running_var.uniform_(0.1, 3)
    norm.norm.weight.data.uniform_(0.5, 2)
    norm.norm.bias.data.uniform_(-1, 1)
    norm.eval()
    x = torch.randn(7, 5)
    weight_t, bias = fold_linear_norm(linear, norm)
    with torch.no_grad():
        torch.testing.assert_close(x @ weight_t + bias, norm(linear(x)))
