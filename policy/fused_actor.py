"""The actor for inference: BatchNorm folded into the Linear layers, one op per step.

At batch 1 on a CPU much of the actor's time is per-op dispatch, not arithmetic, so the
inference form computes the same function with fewer, fused operations (`handover bench
policy` times both: ``policy_actor_inference_ms`` and its ``module_median_ms``):

* eval-mode BatchNorm is an affine map per channel, so ``BN(W x + b)`` is one Linear layer
  with weights ``s W`` and bias ``s (b - mean) + beta`` (``s = gamma / sqrt(var + eps)``);
* each layer is then one ``addmm`` and an in-place ReLU, on flattened rows (no reshapes);
* the first layer of a ball layer keeps the plain actor's split (per point, minus per
  centre; ``policy/pointnet.SetAbstraction``) with the xyz and feature weights stacked into
  one matrix, and the action and goal heads are one matrix.

Exact up to float rounding (tests compare with the plain actor and with the golden outputs
of tests/golden/). The weights are copies: build it again after changing the actor's.
Only eval-mode semantics (running statistics); LayerNorm has no such fold and is refused.
"""

from __future__ import annotations

from typing import List, Optional, Tuple

import torch
from torch import Tensor, nn

from policy.networks import Actor, Groups, normalise_goal
from policy.pointnet import ChannelNorm, PointNet2Trunk, SetAbstraction, gather_points, sample_groups

Layer = Tuple[Tensor, Tensor]  # (weight transposed (C_in, C_out), bias (C_out,))


def fold_linear_norm(linear: nn.Linear, norm: ChannelNorm) -> Layer:
    """One Linear layer computing ``norm(linear(x))`` in eval mode: ``(W^T, b)``."""
    weight = linear.weight.detach()
    bias = linear.bias.detach() if linear.bias is not None else weight.new_zeros(weight.shape[0])
    if norm.kind == "none":
        return weight.T.contiguous(), bias.clone()
    if norm.kind != "batch":
        raise ValueError(f"cannot fold {norm.kind!r} normalisation into a linear layer (only batch or none)")
    bn = norm.norm
    scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
    return (weight * scale[:, None]).T.contiguous(), scale * (bias - bn.running_mean) + bn.bias.detach()


def fold_shared_mlp(mlp: nn.Sequential) -> List[Layer]:
    """``policy.pointnet.shared_mlp``'s [Linear, ChannelNorm, ReLU] triples as folded layers."""
    modules = list(mlp)
    return [fold_linear_norm(modules[i], modules[i + 1]) for i in range(0, len(modules), 3)]


def _relu_layers(x: Tensor, layers: List[Layer]) -> Tensor:
    """Rows ``(R, C_in)`` through each folded layer and a ReLU."""
    for weight_t, bias in layers:
        x = torch.addmm(bias, x, weight_t).relu_()
    return x


class FusedBallLayer:
    """A ball set-abstraction layer with folded weights (no global channels: the actor's)."""

    def __init__(self, layer: SetAbstraction):
        if layer.global_channels:
            raise ValueError("the fused actor has no global channels (those are the critic's action)")
        (first_t, first_bias), *self.rest = fold_shared_mlp(layer.mlp)
        self.point_weight_t = first_t  # rows: 3 xyz, then the input features
        self.xyz_weight_t = first_t[:3].contiguous()
        self.first_bias = first_bias
        self.has_features = layer.in_channels > 0

    def __call__(self, xyz: Tensor, features: Optional[Tensor], centres: Tensor, neighbours: Tensor) -> Tuple[Tensor, Tensor]:
        """xyz ``(B, N, 3)``, features ``(B, N, C)`` or None, centres ``(B, S)``, neighbours
        ``(B, S, K)`` -> centre xyz ``(B, S, 3)``, features ``(B, S, C_out)``."""
        B, N, _ = xyz.shape
        S, K = neighbours.shape[1:]
        new_xyz = gather_points(xyz, centres)
        rows = xyz if not self.has_features else torch.cat([xyz, features], dim=-1)
        per_point = rows.reshape(B * N, -1).mm(self.point_weight_t)
        # the first layer's input is [p_j - c_i, f_j]: per point minus per centre, bias on the centre
        per_centre = torch.addmm(self.first_bias, new_xyz.reshape(B * S, 3), self.xyz_weight_t, beta=-1)
        flat = neighbours.reshape(B, S * K)
        if B > 1:
            flat = flat + torch.arange(B, device=flat.device).unsqueeze(1) * N
        h = per_point.index_select(0, flat.reshape(-1)).view(B * S, K, -1)
        h = h.sub_(per_centre.unsqueeze(1)).relu_().view(B * S * K, -1)
        h = _relu_layers(h, self.rest)
        return new_xyz, h.view(B, S, K, -1).amax(dim=2)


class FusedTrunk:
    """``PointNet2Trunk`` with folded weights: ``(points, features, groups) -> (B, out_dim)``."""

    def __init__(self, trunk: PointNet2Trunk):
        if trunk.global_channels:
            raise ValueError("the fused trunk has no global channels")
        self.config = trunk.config
        self.in_channels = trunk.in_channels
        self.sa1, self.sa2 = FusedBallLayer(trunk.sa1), FusedBallLayer(trunk.sa2)
        self.sa3 = fold_shared_mlp(trunk.sa3.mlp)
        self.fc = fold_shared_mlp(trunk.fc)

    def __call__(self, points: Tensor, features: Optional[Tensor], groups: Groups) -> Tensor:
        (c1, n1), (c2, n2) = groups
        xyz, f = self.sa1(points, features if self.in_channels else None, c1, n1)
        xyz, f = self.sa2(xyz, f, c2, n2)
        B, S, _ = xyz.shape
        f = _relu_layers(torch.cat([xyz, f], dim=-1).reshape(B * S, -1), self.sa3)  # group-all layer
        return _relu_layers(f.view(B, S, -1).amax(dim=1), self.fc)


class FusedActor:
    """The inference form of an eval-mode ``Actor``: same call, same outputs, fewer ops.

    ``fused(points (B,N,3), features (B,N,C), remaining (B,), groups=None) -> (action, goal)``.
    """

    def __init__(self, actor: Actor):
        with torch.no_grad():
            self.trunk = FusedTrunk(actor.trunk)
            self.body = [(linear.weight.detach().T.contiguous(), linear.bias.detach().clone())
                         for linear in actor.body if isinstance(linear, nn.Linear)]
            heads = torch.cat([actor.action_head.weight, actor.goal_head.weight]).detach()
            self.heads_t = heads.T.contiguous()
            self.heads_bias = torch.cat([actor.action_head.bias, actor.goal_head.bias]).detach()
            self.action_scale = actor.action_scale.clone()

    @torch.no_grad()
    def __call__(self, points: Tensor, features: Optional[Tensor], remaining: Tensor,
                 groups: Optional[Groups] = None) -> Tuple[Tensor, Tensor]:
        if groups is None:
            groups = sample_groups(points, self.trunk.config)
        f = self.trunk(points, features, groups)
        remaining = torch.as_tensor(remaining, dtype=f.dtype, device=f.device).reshape(f.shape[0], 1)
        h = _relu_layers(torch.cat([f, remaining], dim=-1), self.body)
        out = torch.addmm(self.heads_bias, h, self.heads_t)
        action = torch.tanh(out[:, :6]).mul_(self.action_scale)
        return action, normalise_goal(out[:, 6:])
