"""PointNet++ feature trunk in plain torch (no compiled extensions; CPU or CUDA).

Shapes use channels-last throughout: points ``(B, N, 3)``, per-point features ``(B, N, C)``,
grouped tensors ``(B, npoint, nsample, C)``. The shared per-point MLPs are ``nn.Linear``
layers applied on the last axis (measured faster than ``Conv2d`` with 1x1 kernels on CPU).

Structure (GA-DDPG's released code, ``base_network`` in ``core/networks.py``;
``TrunkConfig.paper()`` has these sizes):

    SA1  npoint 32, radius 0.02, nsample 64,  MLP [C+3, 64, 64, 128]
    SA2  npoint 32, radius 0.04, nsample 128, MLP [128+3, 128, 128, 256]
    SA3  group-all,                           MLP [256+3, 256, 256, 512]
    FC   512 -> 1024 -> 512 (norm, ReLU after each)

``TrunkConfig()`` (the default, "cpu") keeps every layer, halves the widths and takes fewer
neighbours per ball; see its docstring.

Conventions copied from the reference PointNet++ CUDA ops (``pointnet2_ops``):

* farthest point sampling starts from index 0 of each cloud (deterministic);
* ball query takes the first ``nsample`` points *in index order* with squared distance
  ``< radius**2`` and pads the rest by repeating the first one found; a centre with no
  neighbour at all gets index 0 everywhere (cannot happen when centres come from FPS on
  the same cloud, since every centre is its own neighbour);
* grouped xyz are relative to the centre and not divided by the radius; the group-all
  layer concatenates the absolute xyz (``use_xyz=True``).

Where the time goes, and what is done about it (all exact, not approximations):

* Sampling and grouping indices depend on the points only, never on features or weights,
  so ``sample_groups`` computes them once (under no_grad) and every trunk that sees the same
  points (actor, both critic twins, their targets) reuses them; a replay buffer computes
  them once when it stores a state and keeps them (``policy/training/stored_groups.py``).
* One cloud on the CPU (the policy's batch-1 inference) is sampled and grouped in numpy, where
  a small op costs a fraction of a torch op, and SA1's ball query takes its distances from
  the rows FPS computed for its picks; the indices are the batched torch path's (tests).
* SA2's input is SA1's 32 centres and it picks 32 of them: FPS would return all of them in
  another order, and the layers after it (ball query with nsample >= 32, group-all max
  pooling) do not depend on that order, so SA2 uses them in index order without FPS.
* The first linear layer of a ball layer acts on ``[p_j - c_i, f_j, g]`` (``g``: channels
  tiled onto every point, e.g. the critic's action), so it splits into a per-point term
  ``W_p p_j + W_f f_j`` computed once per point and gathered, minus a per-centre term
  ``W_p c_i``, plus a per-cloud term ``W_g g``: the widest input never gets grouped and
  the tiled channels are never materialised. The cloud itself (SA1's input, which needs no
  gradient) is grouped before that product instead: its few channels gather cheaply and the
  backward then scatters nothing into it.

Normalisation choice (``TrunkConfig.norm``):

* ``"batch"`` (default, as the paper's PointNet++): ``BatchNorm1d`` over all grouped rows of a
  channel. In ``train()`` mode the FC layers need a batch of at least 2; run rollouts
  (batch 1) in ``eval()`` mode, which uses the running statistics.
* ``"layer"``: ``LayerNorm`` over the channels of each row; batch-size independent, the
  same in train and eval mode (useful for small or highly correlated RL batches).
* ``"none"``: no normalisation (Linear bias + ReLU only).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor, nn

NORMS = ("batch", "layer", "none")


# ----------------------------------------------------------------------------- sampling ops


def farthest_point_sample(xyz: Tensor, npoint: int) -> Tensor:
    """Iterative farthest point sampling.

    xyz: ``(B, N, 3)``. Returns long indices ``(B, npoint)``; the first pick is index 0, each
    next pick maximises the distance to the picks so far. Requires ``npoint <= N``.
    """
    B, N, _ = xyz.shape
    if npoint > N:
        raise ValueError(f"npoint {npoint} > number of points {N}")
    if B == 1 and xyz.device.type == "cpu":
        return _farthest_point_sample_numpy(xyz, npoint)
    # few, large ops per iteration: the loop is sequential, so per-op overhead sets the
    # batch-1 cost and memory passes the batch-128 cost
    dist = torch.full((B, N), float("inf"), dtype=xyz.dtype, device=xyz.device)
    farthest = torch.zeros(B, 1, dtype=torch.long, device=xyz.device)
    picks = []
    for _ in range(npoint):
        picks.append(farthest)
        centre = torch.gather(xyz, 1, farthest.unsqueeze(-1).expand(B, 1, 3))
        torch.minimum(dist, (xyz - centre).square_().sum(-1), out=dist)
        farthest = dist.argmax(-1, keepdim=True)
    return torch.cat(picks, dim=1)


def _farthest_point_sample_numpy(xyz: Tensor, npoint: int) -> Tensor:
    """The same picks for one cloud on the CPU in numpy: a loop of small torch ops costs about
    twice as much per iteration at batch 1 (the policy's inference), where dispatch dominates."""
    picks, _ = _fps_with_distances(_coordinate_rows(xyz[0]), npoint)
    return torch.from_numpy(picks).unsqueeze(0)


def _coordinate_rows(points: Tensor) -> np.ndarray:
    """One cloud ``(N, 3)`` as contiguous x, y and z rows ``(3, N)`` (fast per-coordinate ops)."""
    return np.ascontiguousarray(points.detach().numpy().T)


def _fps_with_distances(rows: np.ndarray, npoint: int) -> Tuple[np.ndarray, np.ndarray]:
    """Farthest point sampling of one cloud ``rows (3, N)``: picks ``(npoint,)`` and each pick's
    squared distance to every point ``(npoint, N)``, summed x + y + z in that order as
    ``_sq_dist`` does, so a ball query of the picks can use them as they are."""
    n = rows.shape[1]
    dist = np.full(n, np.inf, dtype=rows.dtype)
    sq = np.empty((npoint, n), dtype=rows.dtype)
    diff = np.empty_like(rows)
    picks = np.zeros(npoint, dtype=np.int64)
    farthest = 0
    for i in range(npoint):
        picks[i] = farthest
        np.square(np.subtract(rows, rows[:, farthest : farthest + 1], out=diff), out=diff)
        np.add(np.add(diff[0], diff[1], out=sq[i]), diff[2], out=sq[i])
        np.minimum(dist, sq[i], out=dist)
        farthest = int(dist.argmax())
    return picks, sq


def _sq_dist_rows(rows: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """``_sq_dist`` for one cloud in numpy: points ``(3, N)``, centres ``(3, S)`` -> ``(S, N)``."""
    d = None
    for k in range(3):
        e = np.square(np.subtract.outer(centres[k], rows[k]))
        d = e if d is None else np.add(d, e, out=d)
    return d


def _ball_query_numpy(sq: np.ndarray, radius: float, nsample: int) -> np.ndarray:
    """``ball_query`` of one cloud from its squared distances ``(S, N)`` -> ``(S, nsample)``."""
    S = sq.shape[0]
    rows, cols = np.nonzero(sq < np.float32(radius * radius))  # row-major: index order per centre
    counts = np.bincount(rows, minlength=S)
    starts = np.cumsum(counts) - counts
    rank = np.arange(len(rows)) - starts[rows]
    first = np.zeros(S, dtype=np.int64)  # padding: the first neighbour, index 0 if none
    found = counts > 0
    first[found] = cols[starts[found]]
    idx = np.repeat(first[:, None], nsample, axis=1)
    kept = rank < nsample
    idx[rows[kept], rank[kept]] = cols[kept]
    return idx


def ball_query(radius: float, nsample: int, xyz: Tensor, new_xyz: Tensor) -> Tensor:
    """Neighbour indices within ``radius`` of each centre.

    xyz ``(B, N, 3)``, new_xyz ``(B, S, 3)`` -> long ``(B, S, nsample)``: the first
    ``nsample`` points in index order with ``|p - c|^2 < radius^2``, padded with the first
    neighbour found (PointNet++ convention); index 0 if a centre has no neighbour.
    """
    B, N, _ = xyz.shape
    S = new_xyz.shape[1]
    if B == 1 and xyz.device.type == "cpu":  # numpy, as farthest_point_sample at batch 1
        sq = _sq_dist_rows(_coordinate_rows(xyz[0]), _coordinate_rows(new_xyz[0]))
        return torch.from_numpy(_ball_query_numpy(sq, radius, nsample)).unsqueeze(0)
    inside = _sq_dist(new_xyz, xyz) < radius * radius  # (B, S, N)
    # the r-th point inside (in index order) goes to slot r-1; the rest to a dropped slot
    rank = inside.cumsum(-1, dtype=torch.int32)
    slot = torch.where(inside & (rank <= nsample), rank - 1, nsample).long()
    idx = torch.full((B, S, nsample + 1), N, dtype=torch.long, device=xyz.device)
    idx.scatter_(2, slot, torch.arange(N, device=xyz.device).expand(B, S, N))
    idx = idx[..., :nsample]
    first = idx[..., :1]
    first = torch.where(first == N, torch.zeros_like(first), first)
    return torch.where(idx == N, first.expand_as(idx), idx)


def _sq_dist(a: Tensor, b: Tensor) -> Tensor:
    """Exact squared distances ``(B, S, N)`` (no ``a^2 + b^2 - 2ab`` cancellation), one
    coordinate at a time (a reduction over a last axis of 3 is slow)."""
    d = None
    for k in range(3):
        e = (a[..., k].unsqueeze(2) - b[..., k].unsqueeze(1)).square_()
        d = e if d is None else d.add_(e)
    return d


def gather_points(values: Tensor, idx: Tensor) -> Tensor:
    """values ``(B, N, C)``, idx ``(B, ...)`` long -> ``(B, ..., C)``."""
    B, C = values.shape[0], values.shape[-1]
    flat = idx.reshape(B, -1, 1).expand(-1, -1, C)
    return torch.gather(values, 1, flat).reshape(*idx.shape, C)


def group(
    xyz: Tensor, features: Optional[Tensor], new_xyz: Tensor, idx: Tensor
) -> Tensor:
    """Grouped ``[xyz - centre, features]`` of shape ``(B, S, K, 3 + C)``."""
    grouped_xyz = gather_points(xyz, idx) - new_xyz.unsqueeze(2)
    if features is None:
        return grouped_xyz
    return torch.cat([grouped_xyz, gather_points(features, idx)], dim=-1)


class BallGroups(NamedTuple):
    """Sampling and grouping indices of one ball layer for a batch of clouds."""

    centres: Tensor  # (B, npoint) long, into the layer's input points
    neighbours: Tensor  # (B, npoint, nsample) long, into the layer's input points


# ----------------------------------------------------------------------------- layers


class ChannelNorm(nn.Module):
    """Normalisation over the last (channel) axis of a tensor of any rank."""

    def __init__(self, channels: int, kind: str):
        super().__init__()
        if kind not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {kind!r}")
        self.kind = kind
        if kind == "batch":
            self.norm: nn.Module = nn.BatchNorm1d(channels)
        elif kind == "layer":
            self.norm = nn.LayerNorm(channels)
        else:
            self.norm = nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        if self.kind == "batch":
            shape = x.shape
            return self.norm(x.reshape(-1, shape[-1])).reshape(shape)
        return self.norm(x)


def shared_mlp(widths: Sequence[int], norm: str) -> nn.Sequential:
    """Linear -> norm -> ReLU for each consecutive pair in ``widths`` (channels-last)."""
    layers = []
    for c_in, c_out in zip(widths[:-1], widths[1:]):
        layers += [nn.Linear(c_in, c_out, bias=norm == "none"), ChannelNorm(c_out, norm), nn.ReLU()]
    return nn.Sequential(*layers)


@dataclasses.dataclass(frozen=True)
class SAConfig:
    """One set-abstraction layer. ``npoint=None`` means group-all (radius/nsample unused).

    ``mlp`` lists the output widths; the input width is ``in_channels + 3``.
    """

    npoint: Optional[int]
    radius: float
    nsample: int
    mlp: Tuple[int, ...]


def sample_ball_layer(cfg: SAConfig, xyz: Tensor) -> BallGroups:
    """FPS centres and ball-query neighbours of one layer (no gradient)."""
    with torch.no_grad():
        B, N, _ = xyz.shape
        if B == 1 and xyz.device.type == "cpu" and cfg.npoint < N:
            # one cloud in numpy; the ball query reuses the distances FPS computed for its picks
            picks, sq = _fps_with_distances(_coordinate_rows(xyz[0]), cfg.npoint)
            neighbours = _ball_query_numpy(sq, cfg.radius, cfg.nsample)
            return BallGroups(torch.from_numpy(picks).unsqueeze(0), torch.from_numpy(neighbours).unsqueeze(0))
        if cfg.npoint == N:  # FPS would return every point, only in another order (module docstring)
            centres = torch.arange(N, device=xyz.device).expand(B, N)
        else:
            centres = farthest_point_sample(xyz, cfg.npoint)
        neighbours = ball_query(cfg.radius, cfg.nsample, xyz, gather_points(xyz, centres))
    return BallGroups(centres, neighbours)


class SetAbstraction(nn.Module):
    """Sample (FPS) -> ball-query group -> shared MLP -> max-pool over the group.

    ``global_channels`` extra input channels are the same for every point of a cloud
    (passed once per cloud as ``global_features``): they are part of the MLP's input width.
    """

    def __init__(self, in_channels: int, cfg: SAConfig, norm: str, global_channels: int = 0):
        super().__init__()
        if cfg.npoint is None and global_channels:
            raise ValueError("global channels are only supported on a ball layer")
        self.cfg = cfg
        self.in_channels = in_channels
        self.global_channels = global_channels
        self.mlp = shared_mlp((in_channels + 3 + global_channels, *cfg.mlp), norm)
        self.out_channels = cfg.mlp[-1]

    def forward(
        self,
        xyz: Tensor,
        features: Optional[Tensor],
        groups: Optional[BallGroups] = None,
        global_features: Optional[Tensor] = None,
    ) -> Tuple[Tensor, Tensor]:
        """xyz ``(B, N, 3)``, features ``(B, N, C)`` or None, groups from
        ``sample_ball_layer`` (computed here when None), global_features ``(B, G)`` ->
        new_xyz ``(B, S, 3)`` (``S = 1`` and the origin for group-all), new features
        ``(B, S, C_out)``."""
        cfg = self.cfg
        if cfg.npoint is None:
            grouped = xyz if features is None else torch.cat([xyz, features], dim=-1)
            return xyz.new_zeros(xyz.shape[0], 1, 3), self.mlp(grouped).amax(dim=1, keepdim=True)
        if groups is None:
            groups = sample_ball_layer(cfg, xyz.detach())
        new_xyz = gather_points(xyz, groups.centres)
        first = self.mlp[0]
        w_xyz, _, w_global = first.weight.split([3, self.in_channels, self.global_channels], dim=1)
        per_centre = new_xyz @ w_xyz.T  # (B, S, C1), subtracted from every member
        if self.global_channels:
            if global_features is None or global_features.shape != (xyz.shape[0], self.global_channels):
                raise ValueError(f"global_features must be (B, {self.global_channels}), got "
                                 f"{None if global_features is None else tuple(global_features.shape)}")
            per_centre = per_centre - (global_features @ w_global.T).unsqueeze(1)
        if first.bias is not None:
            per_centre = per_centre - first.bias
        inputs = xyz if features is None or not self.in_channels else torch.cat([xyz, features], dim=-1)
        if inputs.requires_grad:  # a later layer: the per-point term once per point, then gathered
            per_point = inputs @ first.weight[:, : inputs.shape[-1]].T
            h = gather_points(per_point, groups.neighbours)
        else:  # the cloud itself: grouped as it is, so the backward scatters nothing into it
            h = gather_points(inputs, groups.neighbours) @ first.weight[:, : inputs.shape[-1]].T
        h = h - per_centre.unsqueeze(2)  # (B, S, K, C1)
        # max over the group via max(dim): its backward scatters to the argmax only,
        # about twice as fast as amax's tie-splitting backward on these tensors
        return new_xyz, self.mlp[1:](h).max(dim=2).values


@dataclasses.dataclass(frozen=True)
class TrunkConfig:
    """Every size of the trunk. The defaults are the "cpu" sizes, ``paper()`` the paper's.

    "cpu" keeps every layer, radius, centre count and the normalisation of the paper, halves
    every width and takes fewer neighbours per ball, chosen by measurement
    (``app.bench.policy.bench_policy(trunk)``'s ``td3_update``; `handover bench
    policy` times the default): with full widths and 32 neighbours per ball one batch-128 TD3
    update takes 10.8 s, far too slow for a 2.5-hour training budget (the paper's
    64/128 neighbours cost more still).

    * nsample 16 in SA1 (paper 64): SA1's 2 cm balls hold about 180 of the 1024 object
      points, so max-pooling sees a random 16 instead of a random 64.
    * nsample 8 in SA2 (paper 128): SA2's 4 cm balls over the 32 SA1 centres hold 12
      distinct centres on average; the paper's 128 are mostly repeats of the first one.
    * half widths: SA1 32-32-64, SA2 64-64-128, SA3 128-128-256, FC 512-256; the matmuls of
      the grouped rows are most of the update's time, and they scale with width squared.

    BatchNorm stays (as the paper): without it (or with LayerNorm) the trunk measured a
    little faster but did not fit a fixed batch of 8 clouds in 30 Adam steps (loss 0.34 ->
    0.20, LayerNorm 0.31 -> 0.23; BatchNorm 0.38 -> 0.07): relative xyz inside a 2 cm ball
    are too small a signal without rescaling. Polyak averaging of ``parameters()`` does not
    touch BatchNorm's running statistics: average or copy ``buffers()`` too.
    """

    sa1: SAConfig = SAConfig(32, 0.02, 16, (32, 32, 64))
    sa2: SAConfig = SAConfig(32, 0.04, 8, (64, 64, 128))
    sa3: SAConfig = SAConfig(None, 0.0, 0, (128, 128, 256))
    fc: Tuple[int, ...] = (512, 256)
    norm: str = "batch"

    @property
    def out_dim(self) -> int:
        return self.fc[-1] if self.fc else self.sa3.mlp[-1]

    @classmethod
    def paper(cls, norm: str = "batch") -> "TrunkConfig":
        """The paper's / original code's sizes: SA1 nsample 64, SA2 nsample 128, full widths."""
        return cls(sa1=SAConfig(32, 0.02, 64, (64, 64, 128)), sa2=SAConfig(32, 0.04, 128, (128, 128, 256)),
                   sa3=SAConfig(None, 0.0, 0, (256, 256, 512)), fc=(1024, 512), norm=norm)

    @classmethod
    def named(cls, name: str) -> "TrunkConfig":
        """``"cpu"`` (the default sizes) or ``"paper"``."""
        configs = {"cpu": cls, "paper": cls.paper}
        if name not in configs:
            raise ValueError(f"trunk config must be one of {sorted(configs)}, got {name!r}")
        return configs[name]()


def sample_groups(points: Tensor, config: TrunkConfig) -> Tuple[BallGroups, BallGroups]:
    """Indices of SA1 and SA2 for clouds ``points (B, N, 3)``; any trunk with the same
    ``config`` sampling sizes (npoint, radius, nsample) can take them (``groups=``)."""
    with torch.no_grad():
        points = points.detach()
        g1 = sample_ball_layer(config.sa1, points)
        g2 = sample_ball_layer(config.sa2, gather_points(points, g1.centres))
    return g1, g2


def _check_groups(groups: Tuple[BallGroups, BallGroups], config: TrunkConfig, B: int) -> None:
    for name, g, cfg in zip(("sa1", "sa2"), groups, (config.sa1, config.sa2)):
        if g.neighbours.shape != (B, cfg.npoint, cfg.nsample):
            raise ValueError(f"groups for {name} have shape {tuple(g.neighbours.shape)}, the trunk expects "
                             f"{(B, cfg.npoint, cfg.nsample)}: compute them with sample_groups(points, config)")


class PointNet2Trunk(nn.Module):
    """PointNet++ encoder: ``(points (B,N,3), features (B,N,C)) -> (B, config.out_dim)``.

    ``global_channels``: per-cloud channels tiled onto every point of SA1's input (the
    critic's action); passed to forward as ``global_features (B, G)``.
    """

    def __init__(self, in_channels: int, config: TrunkConfig = TrunkConfig(), global_channels: int = 0):
        super().__init__()
        self.in_channels = in_channels
        self.global_channels = global_channels
        self.config = config
        self.sa1 = SetAbstraction(in_channels, config.sa1, config.norm, global_channels)
        self.sa2 = SetAbstraction(self.sa1.out_channels, config.sa2, config.norm)
        self.sa3 = SetAbstraction(self.sa2.out_channels, config.sa3, config.norm)
        self.fc = shared_mlp((self.sa3.out_channels, *config.fc), config.norm)
        self.out_dim = config.out_dim

    def sample(self, points: Tensor) -> Tuple[BallGroups, BallGroups]:
        return sample_groups(points, self.config)

    def forward(
        self,
        points: Tensor,
        features: Optional[Tensor] = None,
        groups: Optional[Tuple[BallGroups, BallGroups]] = None,
        global_features: Optional[Tensor] = None,
    ) -> Tensor:
        """points ``(B, N, 3)`` (hand frame, metres); features ``(B, N, in_channels)`` or
        None when ``in_channels == 0``; groups from ``sample_groups(points, config)``
        (computed here when None). Returns ``(B, out_dim)``."""
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
        if self.in_channels == 0:
            features = None
        elif features is None or features.shape[:2] != points.shape[:2] or features.shape[-1] != self.in_channels:
            raise ValueError(
                f"features must be (B, N, {self.in_channels}), got {None if features is None else tuple(features.shape)}"
            )
        if groups is None:
            groups = self.sample(points)
        else:
            _check_groups(groups, self.config, points.shape[0])
        xyz, f = self.sa1(points, features, groups[0], global_features)
        xyz, f = self.sa2(xyz, f, groups[1])
        _, f = self.sa3(xyz, f)
        return self.fc(f.squeeze(1))
