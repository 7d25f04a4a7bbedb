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


FUSIONS = ("features", "points")


class CriticOutput(NamedTuple):
    q1: Tensor  # (B, 1)
    q2: Tensor  # (B, 1)
    goal: Tensor  # (B, 7) goal predicted from Q1's last hidden layer


class _QHead(nn.Module):
    """``[state features, (action), remaining] -> hidden -> 1``, its last hidden layer returned too."""

    def __init__(self, in_dim: int, hidden: Tuple[int, ...]):
        super().__init__()
        self.body = mlp((in_dim, *hidden))
        self.q = nn.Linear(hidden[-1], 1)

    def forward(self, x: Tensor) -> Tuple[Tensor, Tensor]:
        h = self.body(x)
        return self.q(h), h


class Critic(nn.Module):
    """Twin Q_phi(s, a): two Q heads on one point trunk, as the released GA-DDPG code (its
    ``value`` PointNet++ shared by both heads), and one goal head on Q1's last hidden layer.

    The action, divided by the bounds (each channel in [-1, 1]), enters by ``fusion``:

    * ``"points"`` (default): tiled onto every point as 6 extra channels of SA1's input, as the
      released code (the trunk adds the action's contribution once per cloud instead of tiling
      it, ``PointNet2Trunk(global_channels=6)``); every action costs its own trunk pass. Heads
      ``[feature 256, remaining 1] -> 256 -> 256 -> 1``.
    * ``"features"``: beside the trunk's state feature, at the heads' input
      ``[feature 256, action 6, remaining 1] -> 256 -> 256 -> 1``. The trunk sees the state
      only, so one trunk pass serves every action asked of a state: the TD3 update runs the
      critic trunk once on s (the critic's loss and the actor's -Q) and once on s' (targets).

    forward(points (B,N,3), features (B,N,C), action (B,6), remaining (B,)) -> CriticOutput;
    ``encode`` and ``heads`` are its two halves (``encode`` ignores the action under
    ``"features"`` fusion, ``heads`` under ``"points"``).
    """

    def __init__(
        self,
        point_channels: int = 1,
        trunk: TrunkConfig = TrunkConfig(),
        bounds: ActionBounds = ActionBounds(),
        hidden: Tuple[int, ...] = (256, 256),
        normalise_action: bool = True,
        fusion: str = "points",
    ):
        super().__init__()
        if fusion not in FUSIONS:
            raise ValueError(f"critic fusion must be one of {FUSIONS}, got {fusion!r}")
        self.bounds = bounds
        self.point_channels = point_channels
        self.normalise_action = normalise_action
        self.fusion = fusion
        self.trunk_config = trunk
        self.trunk = PointNet2Trunk(point_channels, trunk, global_channels=6 if fusion == "points" else 0)
        head_in = self.trunk.out_dim + 1 + (6 if fusion == "features" else 0)
        self.twin1 = _QHead(head_in, hidden)
        self.twin2 = _QHead(head_in, hidden)
        self.goal_head = nn.Linear(hidden[-1], 7)
        self.register_buffer("action_scale", bounds.scale(), persistent=False)

    @property
    def state_only_trunk(self) -> bool:
        """Whether ``encode`` depends on the state only (one trunk pass per state)."""
        return self.fusion == "features"

    def _action_channels(self, action: Tensor) -> Tensor:
        return action / self.action_scale.to(action.dtype) if self.normalise_action else action

    def encode(
        self, points: Tensor, features: Optional[Tensor], action: Tensor, groups: Optional[Groups] = None
    ) -> Tensor:
        """The trunk's feature ``(B, out_dim)`` (of the state and action under ``"points"``)."""
        groups = sample_groups(points, self.trunk_config) if groups is None else groups
        tiled = self._action_channels(action) if self.fusion == "points" else None
        return self.trunk(points, features, groups, global_features=tiled)

    def _head_input(self, encoded: Tensor, action: Tensor, remaining: Tensor) -> Tensor:
        parts = [encoded, _remaining(remaining, encoded)]
        if self.fusion == "features":
            parts.insert(1, self._action_channels(action).to(encoded.dtype))
        return torch.cat(parts, dim=-1)

    def heads(self, encoded: Tensor, action: Tensor, remaining: Tensor) -> CriticOutput:
        """Both Q heads and the goal head on ``encode``'s feature."""
        x = self._head_input(encoded, action, remaining)
        q1, h1 = self.twin1(x)
        q2, _ = self.twin2(x)
        return CriticOutput(q1, q2, normalise_goal(self.goal_head(h1)))

    def head_q1(self, encoded: Tensor, action: Tensor, remaining: Tensor) -> Tensor:
        """Only Q1 on ``encode``'s feature ``(B, 1)`` (the TD3 actor loss uses Q1)."""
        return self.twin1(self._head_input(encoded, action, remaining))[0]

    def forward(
        self,
        points: Tensor,
        features: Optional[Tensor],
        action: Tensor,
        remaining: Tensor,
        groups: Optional[Groups] = None,
    ) -> CriticOutput:
        return self.heads(self.encode(points, features, action, groups), action, remaining)

    def q1(
        self,
        points: Tensor,
        features: Optional[Tensor],
        action: Tensor,
        remaining: Tensor,
        groups: Optional[Groups] = None,
    ) -> Tensor:
        """Only Q1 ``(B, 1)``."""
        return self.head_q1(self.encode(points, features, action, groups), action, remaining)
