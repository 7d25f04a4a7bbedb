"""policy.pointnet and policy.networks: sampling ops, shapes, bounds, twins, a tiny overfit."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from policy.networks import ActionBounds, Actor, Critic
from policy.pointnet import (
    PointNet2Trunk,
    SetAbstraction,
    TrunkConfig,
    ball_query,
    farthest_point_sample,
    gather_points,
    group,
    sample_ball_layer,
    sample_groups,
)
from policy.training import losses

B, N = 2, 1024


def _cloud(batch=B, n=N, seed=0, channels=1):
    g = torch.Generator().manual_seed(seed)
    pts = (torch.rand(batch, n, 3, generator=g) - 0.5) * 0.1 + torch.tensor([0.0, 0.0, 0.1])
    feats = torch.zeros(batch, n, channels)
    return pts, feats


# ----------------------------------------------------------------------------- sampling ops


def test_fps_on_a_line_picks_far_apart_points_in_order():
    x = torch.arange(17, dtype=torch.float32)
    xyz = torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], -1).unsqueeze(0).repeat(2, 1, 1)
    xyz[1] = xyz[1].flip(0)  # second cloud: same points, reversed index order
    idx = farthest_point_sample(xyz, 5)
    assert idx.shape == (2, 5)
    assert idx[0].tolist() == [0, 16, 8, 4, 12]
    picked = gather_points(xyz, idx)[..., 0]
    assert sorted(picked[1].tolist()) == [0.0, 4.0, 8.0, 12.0, 16.0]
    for b in range(2):
        assert len(set(idx[b].tolist())) == 5


def test_fps_of_one_cloud_picks_what_the_batched_loop_picks():
    # batch 1 on the CPU runs in numpy (inference speed); a batch of two runs the torch loop
    g = torch.Generator().manual_seed(4)
    for _ in range(20):
        cloud = torch.rand(1, 1024, 3, generator=g) * torch.tensor([0.1, 0.06, 0.03])
        alone = farthest_point_sample(cloud, 32)
        batched = farthest_point_sample(torch.cat([cloud, cloud.flip(1)]), 32)[:1]
        assert alone.dtype == batched.dtype and torch.equal(alone, batched)


def test_fps_distinct_on_random_cloud():
    pts, _ = _cloud()
    idx = farthest_point_sample(pts, 32)
    for b in range(B):
        assert len(set(idx[b].tolist())) == 32
    with pytest.raises(ValueError):
        farthest_point_sample(pts[:, :10], 11)


def test_ball_query_neighbours_within_radius_padded_with_first():
    g = torch.Generator().manual_seed(1)
    xyz = torch.rand(2, 300, 3, generator=g) * 0.1
    centres = gather_points(xyz, farthest_point_sample(xyz, 8))
    radius, nsample = 0.03, 16
    idx = ball_query(radius, nsample, xyz, centres)
    assert idx.shape == (2, 8, nsample) and idx.dtype == torch.long
    xyz_np, c_np, idx_np = xyz.numpy(), centres.numpy(), idx.numpy()
    for b in range(2):
        for s in range(8):
            d2 = ((xyz_np[b] - c_np[b, s]) ** 2).sum(-1)
            inside = np.flatnonzero(d2 < radius**2)  # index order, as PointNet++
            expect = list(inside[:nsample]) + [inside[0]] * max(0, nsample - len(inside))
            assert idx_np[b, s].tolist() == expect
            assert (d2[idx_np[b, s]] < radius**2).all()


@pytest.mark.parametrize("grid", [False, True])
def test_one_cloud_is_sampled_and_grouped_as_in_a_batch(grid):
    # batch 1 on the CPU runs in numpy, its ball query on the distances FPS computed; a grid
    # cloud puts many points at exactly the radius and many ties in FPS
    g = torch.Generator().manual_seed(8)
    for cfg in (TrunkConfig().sa1, TrunkConfig.paper().sa1):
        for _ in range(10):
            cloud = (torch.rand(1, 1024, 3, generator=g) - 0.5) * torch.tensor([0.1, 0.06, 0.03])
            if grid:
                cloud = torch.round(cloud * 200) / 200
            alone = sample_ball_layer(cfg, cloud)
            batched = sample_ball_layer(cfg, torch.cat([cloud, cloud.flip(1)]))
            assert torch.equal(alone.centres, batched.centres[:1])
            assert torch.equal(alone.neighbours, batched.neighbours[:1])
            centres = gather_points(cloud, alone.centres)
            assert torch.equal(ball_query(cfg.radius, cfg.nsample, cloud, centres), alone.neighbours)
            sa2 = sample_ball_layer(TrunkConfig().sa2, centres)
            assert torch.equal(sa2.neighbours, sample_ball_layer(TrunkConfig().sa2, centres.repeat(2, 1, 1)).neighbours[:1])


def test_ball_query_of_one_cloud_gives_index_zero_to_a_centre_without_neighbours():
    xyz = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [0.01, 0, 0]]])
    far = torch.tensor([[[5.0, 0, 0], [0.0, 0, 0]]])
    assert ball_query(0.05, 3, xyz, far)[0].tolist() == [[0, 0, 0], [0, 2, 0]]
    assert ball_query(0.05, 3, xyz.repeat(2, 1, 1), far.repeat(2, 1, 1))[0].tolist() == [[0, 0, 0], [0, 2, 0]]


def test_ball_query_sparse_pads_by_repeating_first():
    xyz = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [0.01, 0, 0], [2.0, 0, 0]]])
    idx = ball_query(0.05, 5, xyz, xyz[:, [0, 1]])
    assert idx[0, 0].tolist() == [0, 2, 0, 0, 0]
    assert idx[0, 1].tolist() == [1, 1, 1, 1, 1]


# ----------------------------------------------------------------------------- shapes


def test_paper_config_has_the_paper_sizes_and_default_differs_in_widths_and_nsample():
    c = TrunkConfig.paper()
    assert (c.sa1.npoint, c.sa1.radius, c.sa1.nsample, c.sa1.mlp) == (32, 0.02, 64, (64, 64, 128))
    assert (c.sa2.npoint, c.sa2.radius, c.sa2.nsample, c.sa2.mlp) == (32, 0.04, 128, (128, 128, 256))
    assert c.sa3.npoint is None and c.sa3.mlp == (256, 256, 512)
    assert c.fc == (1024, 512) and c.out_dim == 512 and c.norm == "batch"
    d = TrunkConfig()
    for name in ("sa1", "sa2", "sa3"):  # the same layers, radii and centres; half the widths
        paper, default = getattr(c, name), getattr(d, name)
        assert (default.npoint, default.radius) == (paper.npoint, paper.radius)
        assert tuple(2 * w for w in default.mlp) == paper.mlp
    assert tuple(2 * w for w in d.fc) == c.fc and d.sa1.nsample == 16 and d.sa2.nsample == 8
    assert TrunkConfig.named("cpu") == d and TrunkConfig.named("paper") == c
    with pytest.raises(ValueError, match="paper"):
        TrunkConfig.named("large")
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.norm = "layer"  # type: ignore[misc]


@pytest.mark.parametrize("norm", ["batch", "layer", "none"])
def test_trunk_output_shape(norm):
    torch.manual_seed(0)
    trunk = PointNet2Trunk(1, dataclasses.replace(TrunkConfig(), norm=norm))
    pts, feats = _cloud()
    out = trunk(pts, feats)
    assert out.shape == (B, TrunkConfig().out_dim) and torch.isfinite(out).all()
    with pytest.raises(ValueError):
        trunk(pts, feats[..., :0])


def test_sa2_nsample_beyond_its_32_inputs_is_padding_only():
    # SA2 sees only SA1's 32 centres: nsample 128 (paper) and 32 give the same eval output.
    torch.manual_seed(0)
    paper = PointNet2Trunk(1, TrunkConfig.paper()).eval()
    capped = PointNet2Trunk(1, dataclasses.replace(TrunkConfig.paper(), sa2=dataclasses.replace(TrunkConfig.paper().sa2, nsample=32)))
    capped.load_state_dict(paper.state_dict())
    capped.eval()
    pts, feats = _cloud()
    with torch.no_grad():
        torch.testing.assert_close(paper(pts, feats), capped(pts, feats))


@pytest.mark.parametrize("trunk", [TrunkConfig(), TrunkConfig.paper()], ids=["default", "paper"])
def test_actor_and_critic_shapes(trunk):
    torch.manual_seed(0)
    actor, critic = Actor(trunk=trunk), Critic(trunk=trunk)
    pts, feats = _cloud()
    remaining = torch.tensor([20.0, 3.0])
    action, goal = actor(pts, feats, remaining)
    assert action.shape == (B, 6) and goal.shape == (B, 7)
    out = critic(pts, feats, action, remaining)
    assert out.q1.shape == (B, 1) and out.q2.shape == (B, 1) and out.goal.shape == (B, 7)
    assert critic.q1(pts, feats, action, remaining).shape == (B, 1)
    assert critic.trunk.sa1.mlp[0].in_features == 3 + 1 + 6 and actor.trunk.sa1.mlp[0].in_features == 3 + 1
    beside = Critic(trunk=trunk, fusion="features")  # the action beside the trunk's feature
    assert beside.trunk.sa1.mlp[0].in_features == 3 + 1
    assert beside.twin1.body[0].in_features == beside.trunk.out_dim + 6 + 1


def test_actor_action_within_bounds_and_unit_goal_quaternion():
    torch.manual_seed(0)
    actor = Actor(trunk=TrunkConfig()).eval()
    scale = ActionBounds().scale()
    assert scale.tolist() == pytest.approx([0.06] * 3 + [math.radians(30)] * 3)
    with torch.no_grad():
        for seed, spread in [(0, 0.1), (1, 10.0), (2, 1000.0)]:  # big inputs saturate tanh
            g = torch.Generator().manual_seed(seed)
            pts = torch.randn(3, 256, 3, generator=g) * spread
            feats = torch.randn(3, 256, 1, generator=g) * spread
            action, goal = actor(pts, feats, torch.randn(3, generator=g) * spread)
            assert (action.abs() <= scale + 1e-6).all()
            torch.testing.assert_close(goal[:, :4].norm(dim=-1), torch.ones(3))


def test_critic_twin_heads_have_their_own_weights_on_one_trunk():
    torch.manual_seed(0)
    critic = Critic(trunk=TrunkConfig()).eval()
    ids1 = {id(p) for p in critic.twin1.parameters()}
    ids2 = {id(p) for p in critic.twin2.parameters()}
    trunk = {id(p) for p in critic.trunk.parameters()}
    assert ids1 and ids2 and not ids1 & ids2 and not (ids1 | ids2) & trunk
    pts, feats = _cloud(batch=3, n=256)
    with torch.no_grad():
        out = critic(pts, feats, torch.zeros(3, 6), torch.ones(3))
    assert not torch.allclose(out.q1, out.q2)


def test_a_state_only_critic_trunk_serves_every_action_of_a_state_with_one_pass():
    torch.manual_seed(0)
    critic = Critic(trunk=TrunkConfig(), fusion="features").eval()
    pts, feats = _cloud(batch=3, n=256)
    a, b = torch.zeros(3, 6), ActionBounds().scale().expand(3, 6) * 0.5
    with torch.no_grad():
        encoded = critic.encode(pts, feats, a)
        torch.testing.assert_close(critic.encode(pts, feats, b), encoded, rtol=0, atol=0)
        for action in (a, b):
            for x, y in zip(critic.heads(encoded, action, torch.ones(3)), critic(pts, feats, action, torch.ones(3))):
                torch.testing.assert_close(x, y, rtol=0, atol=0)
            torch.testing.assert_close(critic.head_q1(encoded, action, torch.ones(3)),
                                       critic.q1(pts, feats, action, torch.ones(3)), rtol=0, atol=0)
    assert critic.state_only_trunk and not Critic(trunk=TrunkConfig()).state_only_trunk
    with pytest.raises(ValueError, match="fusion"):
        Critic(fusion="late")


@pytest.mark.parametrize("fusion", ["features", "points"])
def test_critic_depends_on_action(fusion):
    torch.manual_seed(0)
    critic = Critic(trunk=TrunkConfig(), fusion=fusion).eval()
    pts, feats = _cloud(batch=2, n=256)
    with torch.no_grad():
        q_a = critic.q1(pts, feats, torch.zeros(2, 6), torch.ones(2))
        q_b = critic.q1(pts, feats, ActionBounds().scale().expand(2, 6), torch.ones(2))
    assert not torch.allclose(q_a, q_b)


def test_same_seed_gives_identical_output():
    pts, feats = _cloud(batch=2, n=512)
    outs = []
    for _ in range(2):
        torch.manual_seed(0)
        actor = Actor(trunk=TrunkConfig()).eval()
        with torch.no_grad():
            outs.append(actor(pts, feats, torch.ones(2)))
    torch.testing.assert_close(outs[0][0], outs[1][0], rtol=0, atol=0)
    torch.testing.assert_close(outs[0][1], outs[1][1], rtol=0, atol=0)


def test_gradients_reach_trunk_through_critic_action():
    torch.manual_seed(0)
    actor, critic = Actor(trunk=TrunkConfig()), Critic(trunk=TrunkConfig())
    pts, feats = _cloud(batch=4, n=256)
    action, goal = actor(pts, feats, torch.ones(4))
    q = critic.q1(pts, feats, action, torch.ones(4))
    loss = losses.actor_loss(action, q_of_pred=q, action_expert=torch.zeros(4, 6), goal_pred=goal,
                             goal_target=torch.tensor([[1.0, 0, 0, 0, 0, 0, 0.1]] * 4))
    loss.backward()
    g = actor.trunk.sa1.mlp[0].weight.grad
    assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0


def test_set_abstraction_equals_grouping_then_mlp():
    # the split first layer (per-point term gathered, per-centre term subtracted) must give
    # what the textbook grouped computation gives
    torch.manual_seed(0)
    pts, _ = _cloud(batch=2, n=512)
    feats = torch.randn(2, 512, 5)
    for norm in ("batch", "none"):
        sa = SetAbstraction(5, TrunkConfig().sa1, norm).train()
        groups = sample_ball_layer(sa.cfg, pts)
        new_xyz, out = sa(pts, feats, groups)
        grouped = group(pts, feats, gather_points(pts, groups.centres), groups.neighbours)
        torch.testing.assert_close(new_xyz, gather_points(pts, groups.centres))
        torch.testing.assert_close(out, sa.mlp(grouped).amax(dim=2), rtol=1e-4, atol=1e-5)


def test_a_layer_groups_a_cloud_as_it_is_and_a_learned_input_by_its_per_point_term_alike():
    # the cloud (no gradient) is grouped before the first layer, a learned input (SA2's) is
    # multiplied once per point and then gathered: the same values and weight gradients
    torch.manual_seed(0)
    pts, _ = _cloud(batch=2, n=512)
    feats = torch.randn(2, 512, 5)
    sa = SetAbstraction(5, TrunkConfig().sa1, "batch").train()
    groups = sample_ball_layer(sa.cfg, pts)
    results = []
    for learned in (False, True):
        sa.zero_grad()
        inputs = feats.clone().requires_grad_(learned)
        _, out = sa(pts, inputs, groups)
        out.square().sum().backward()
        results.append((out.detach(), [p.grad.clone() for p in sa.parameters()]))
    torch.testing.assert_close(results[0][0], results[1][0], rtol=1e-5, atol=1e-6)
    for a, b in zip(results[0][1], results[1][1]):  # sums over every grouped row, in another order
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4 * float(a.abs().max()))


def test_critic_action_channels_equal_tiling_them_onto_every_point():
    torch.manual_seed(0)
    critic = Critic(trunk=dataclasses.replace(TrunkConfig(), norm="none"))
    explicit = PointNet2Trunk(1 + 6, critic.trunk.config)
    explicit.load_state_dict(critic.trunk.state_dict())
    pts, feats = _cloud(batch=3, n=256)
    action = (torch.rand(3, 6) * 2 - 1) * ActionBounds().scale()
    tiled = torch.cat([feats, (action / ActionBounds().scale()).unsqueeze(1).expand(-1, 256, -1)], dim=-1)
    torch.testing.assert_close(
        critic.encode(pts, feats, action), explicit(pts, tiled),
        rtol=1e-4, atol=1e-5,
    )


def test_shared_groups_give_the_same_outputs_and_wrong_ones_are_refused():
    torch.manual_seed(0)
    trunk = TrunkConfig()
    actor, critic = Actor(trunk=trunk).eval(), Critic(trunk=trunk).eval()
    pts, feats = _cloud(batch=2, n=1024)
    remaining, action = torch.ones(2), torch.zeros(2, 6)
    groups = sample_groups(pts, trunk)
    assert groups[0].neighbours.shape == (2, 32, trunk.sa1.nsample)
    assert groups[1].neighbours.shape == (2, 32, trunk.sa2.nsample)
    with torch.no_grad():
        for a, b in zip(actor(pts, feats, remaining), actor(pts, feats, remaining, groups)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        for a, b in zip(critic(pts, feats, action, remaining), critic(pts, feats, action, remaining, groups)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        torch.testing.assert_close(critic.q1(pts, feats, action, remaining, groups),
                                   critic(pts, feats, action, remaining).q1, rtol=0, atol=0)
        with pytest.raises(ValueError, match="sample_groups"):
            actor(pts, feats, remaining, sample_groups(pts, TrunkConfig.paper()))


@pytest.mark.parametrize("head", ["action", "actor_goal", "q1", "q2", "goal"])
def test_every_head_sends_gradient_to_its_trunk(head):
    torch.manual_seed(0)
    actor, critic = Actor(trunk=TrunkConfig()), Critic(trunk=TrunkConfig())
    pts, feats = _cloud(batch=4, n=256)
    remaining = torch.arange(4, dtype=torch.float32)
    if head in ("action", "actor_goal"):
        action, goal = actor(pts, feats, remaining)
        out, trunk = (action if head == "action" else goal), actor.trunk
    else:
        c = critic(pts, feats, torch.rand(4, 6) * 0.01, remaining)
        out, trunk = getattr(c, head), critic.trunk
    out.square().sum().backward()
    for layer in (trunk.sa1.mlp[0], trunk.sa2.mlp[0], trunk.sa3.mlp[0], trunk.fc[0]):
        g = layer.weight.grad
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0


# ----------------------------------------------------------------------------- overfit


@pytest.mark.slow
@pytest.mark.parametrize("trunk", [TrunkConfig(), TrunkConfig()], ids=["default", "cpu_small_bn"])
def test_actor_bc_overfits_fixed_batch(trunk):
    torch.manual_seed(0)
    actor = Actor(trunk=trunk)
    pts, feats = _cloud(batch=8, n=1024, seed=3)
    remaining = torch.arange(8, dtype=torch.float32)
    g = torch.Generator().manual_seed(4)
    a_star = (torch.rand(8, 6, generator=g) * 2 - 1) * ActionBounds().scale() * 0.8
    goal_star = losses.pose_from_action(a_star * 2.0)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    history, bc_history = [], []
    for _ in range(30):
        action, goal = actor(pts, feats, remaining)
        loss = losses.actor_loss(action, action_expert=a_star, goal_pred=goal, goal_target=goal_star)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(loss.item())
        bc_history.append(losses.bc_loss(action.detach(), a_star).item())
    assert history[-1] < 0.5 * history[0], history
    assert bc_history[-1] < 0.5 * bc_history[0], bc_history
