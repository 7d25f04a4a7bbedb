"""GA-DDPG actor and twin critic on PointNet++ trunks (Wang et al., CoRL 2021, Sec. 3.5).

Inputs shared by both networks (B = batch, N = points, 1024 in the paper):

* ``points``   ``(B, N, 3)`` float: object points in the current hand frame (metres);
* ``features`` ``(B, N, C)`` float: per-point channels, ``C = point_channels`` (default 1:
  the flag channel, object 0 / gripper keypoint 1);
* ``remaining`` ``(B,)`` or ``(B, 1)`` float: remaining steps ``T - t`` (pass it scaled as
  you train it; the networks use it as given).

Action ``(B, 6)`` = ``[dx, dy, dz, rx, ry, rz]`` in metres / radians (Euler xyz, R = Rx Ry Rz,
applied ``T_new = T_cur @ delta``); goal ``(B, 7)`` = ``[qw, qx, qy, qz, tx, ty, tz]`` with a
unit quaternion. See ``policy.training.losses`` for the pose conversions.

Every forward takes an optional ``groups``: the sampling and grouping indices of the points,
``sample_groups(points, trunk_config)``. They depend on the points only, so compute them
once per batch (or once per stored state) and pass them to the actor, the critic and the
target networks; when omitted each call computes them (a critic call once for both twins).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from policy.pointnet import BallGroups, PointNet2Trunk, TrunkConfig, sample_groups

Groups = Tuple[BallGroups, BallGroups]


@dataclasses.dataclass(frozen=True)
class ActionBounds:
    """Per-step action bounds of the original code: +-0.06 m per axis, +-30 deg per angle."""

    translation_m: float = 0.06
    rotation_rad: float = math.radians(30.0)

    def scale(self, dtype=torch.float32, device=None) -> Tensor:
        """``(6,)`` per-dimension bound."""
        t, r = self.translation_m, self.rotation_rad
        return torch.tensor([t, t, t, r, r, r], dtype=dtype, device=device)


def mlp(widths: Sequence[int]) -> nn.Sequential:
    """Linear + ReLU between consecutive widths (ReLU after every layer)."""
    layers = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [nn.Linear(a, b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


def _remaining(remaining: Tensor, like: Tensor) -> Tensor:
    r = torch.as_tensor(remaining, dtype=like.dtype, device=like.device)
    return r.reshape(like.shape[0], 1)


def normalise_goal(raw: Tensor, eps: float = 1e-8) -> Tensor:
    """``(B, 7)`` raw head output -> unit quaternion (w, x, y, z) + translation."""
    q = raw[..., :4]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(eps)
    return torch.cat([q, raw[..., 4:]], dim=-1)


class Actor(nn.Module):
    """pi_theta(s): own trunk; ``[feature 512, remaining 1] -> 256 -> 256``; two heads.

    forward(points (B,N,3), features (B,N,C), remaining (B,)) -> (action (B,6), goal (B,7))
    ``action = tanh(head) * bounds`` so it always lies inside ``ActionBounds``.
    """

    def __init__(
        self,
        point_channels: int = 1,
        trunk: TrunkConfig = TrunkConfig(),
        bounds: ActionBounds = ActionBounds(),
        hidden: Tuple[int, ...] = (256, 256),
    ):
        super().__init__()
        self.bounds = bounds
        self.trunk = PointNet2Trunk(point_channels, trunk)
        self.body = mlp((self.trunk.out_dim + 1, *hidden))
        self.action_head = nn.Linear(hidden[-1], 6)
        self.goal_head = nn.Linear(hidden[-1], 7)
        self.register_buffer("action_scale", bounds.scale(), persistent=False)

    def forward(
        self, points: Tensor, features: Optional[Tensor], remaining: Tensor, groups: Optional[Groups] = None
    ) -> Tuple[Tensor, Tensor]:
        f = self.trunk(points, features, groups)
        h = self.body(torch.cat([f, _remaining(remaining, f)], dim=-1))
        action = torch.tanh(self.action_head(h)) * self.action_scale.to(h.dtype)
        return action, normalise_goal(self.goal_head(h))


class CriticOutput(NamedTuple):
    q1: Tensor  # (B, 1)
    q2: Tensor  # (B, 1)
    goal1: Tensor  # (B, 7) goal predicted by twin 1
    goal2: Tensor  # (B, 7) goal predicted by twin 2


class _QBranch(nn.Module):
    def __init__(self, point_channels: int, trunk: TrunkConfig, hidden: Tuple[int, ...]):
        super().__init__()
        self.trunk = PointNet2Trunk(point_channels, trunk, global_channels=6)
        self.body = mlp((self.trunk.out_dim + 1, *hidden))
        self.q_head = nn.Linear(hidden[-1], 1)
        self.goal_head = nn.Linear(hidden[-1], 7)

    def forward(
        self, points: Tensor, features: Optional[Tensor], action: Tensor, remaining: Tensor, groups: Groups
    ) -> Tuple[Tensor, Tensor]:
        f = self.trunk(points, features, groups, global_features=action)
        h = self.body(torch.cat([f, _remaining(remaining, f)], dim=-1))
        return self.q_head(h), normalise_goal(self.goal_head(h))


class Critic(nn.Module):
    """Twin Q_phi(s, a), each twin with its own trunk (independent weights).

    Early fusion: the action, divided by the bounds (so each channel is in [-1, 1]), is tiled
    onto every point as 6 extra channels before the trunk: SA1's input is
    ``[xyz, point_channels, 6 action channels]`` (the trunk adds the action's contribution
    once per cloud instead of tiling it, ``PointNet2Trunk(global_channels=6)``). Each twin: ``[512, remaining] -> 256 -> 256 -> 1`` plus a 7-d goal
    head on the last hidden layer.

    forward(points (B,N,3), features (B,N,C), action (B,6), remaining (B,)) -> CriticOutput
    """

    def __init__(
        self,
        point_channels: int = 1,
        trunk: TrunkConfig = TrunkConfig(),
        bounds: ActionBounds = ActionBounds(),
        hidden: Tuple[int, ...] = (256, 256),
        normalise_action: bool = True,
    ):
        super().__init__()
        self.bounds = bounds
        self.point_channels = point_channels
        self.normalise_action = normalise_action
        self.trunk_config = trunk
        self.twin1 = _QBranch(point_channels, trunk, hidden)
        self.twin2 = _QBranch(point_channels, trunk, hidden)
        self.register_buffer("action_scale", bounds.scale(), persistent=False)

    def _action_channels(self, action: Tensor) -> Tensor:
        return action / self.action_scale.to(action.dtype) if self.normalise_action else action

    def forward(
        self,
        points: Tensor,
        features: Optional[Tensor],
        action: Tensor,
        remaining: Tensor,
        groups: Optional[Groups] = None,
    ) -> CriticOutput:
        groups = sample_groups(points, self.trunk_config) if groups is None else groups
        a = self._action_channels(action)
        q1, g1 = self.twin1(points, features, a, remaining, groups)
        q2, g2 = self.twin2(points, features, a, remaining, groups)
        return CriticOutput(q1, q2, g1, g2)

    def q1(
        self,
        points: Tensor,
        features: Optional[Tensor],
        action: Tensor,
        remaining: Tensor,
        groups: Optional[Groups] = None,
    ) -> Tensor:
        """Only twin 1 (the TD3 actor loss uses Q1): ``(B, 1)``; half the cost of forward."""
        groups = sample_groups(points, self.trunk_config) if groups is None else groups
        return self.twin1(points, features, self._action_channels(action), remaining, groups)[0]
