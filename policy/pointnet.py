"""PointNet++ feature trunk in plain torch (no compiled extensions; CPU or CUDA).

Shapes use channels-last throughout: points ``(B, N, 3)``, per-point features ``(B, N, C)``,
grouped tensors ``(B, npoint, nsample, C)``. The shared per-point MLPs are ``nn.Linear``
layers applied on the last axis (measured faster than ``Conv2d`` with 1x1 kernels on CPU).

Structure (GA-DDPG, REFERENCE.md section 1; ``TrunkConfig()`` defaults are these sizes):

    SA1  npoint 32, radius 0.02, nsample 64,  MLP [C+3, 64, 64, 128]
    SA2  npoint 32, radius 0.04, nsample 128, MLP [128+3, 128, 128, 256]
    SA3  group-all,                           MLP [256+3, 256, 256, 512]
    FC   512 -> 1024 -> 512 (norm, ReLU after each)

Conventions copied from the reference PointNet++ CUDA ops (``pointnet2_ops``):

* farthest point sampling starts from index 0 of each cloud (deterministic);
* ball query takes the first ``nsample`` points *in index order* with squared distance
  ``< radius**2`` and pads the rest by repeating the first one found; a centre with no
  neighbour at all gets index 0 everywhere (cannot happen when centres come from FPS on
  the same cloud, since every centre is its own neighbour);
* grouped xyz are relative to the centre and not divided by the radius; the group-all
  layer concatenates the absolute xyz (``use_xyz=True``).

Normalisation choice (``TrunkConfig.norm``):

* ``"batch"`` (default, as the paper's PointNet++): ``BatchNorm1d`` over all
  ``B * npoint * nsample`` rows of a channel. In ``train()`` mode the FC layers need a
  batch of at least 2; run rollouts (batch 1) in ``eval()`` mode, which uses the running
  statistics.
* ``"layer"``: ``LayerNorm`` over the channels of each row; batch-size independent, the
  same in train and eval mode (useful for small or highly correlated RL batches).
* ``"none"``: no normalisation (Linear bias + ReLU only).
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence, Tuple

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
    device = xyz.device
    idx = torch.zeros(B, npoint, dtype=torch.long, device=device)
    dist = torch.full((B, N), float("inf"), dtype=xyz.dtype, device=device)
    farthest = torch.zeros(B, dtype=torch.long, device=device)
    batch = torch.arange(B, device=device)
    for i in range(npoint):
        idx[:, i] = farthest
        centre = xyz[batch, farthest].unsqueeze(1)  # (B, 1, 3)
        d = ((xyz - centre) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        farthest = dist.argmax(-1)
    return idx


def ball_query(radius: float, nsample: int, xyz: Tensor, new_xyz: Tensor) -> Tensor:
    """Neighbour indices within ``radius`` of each centre.

    xyz ``(B, N, 3)``, new_xyz ``(B, S, 3)`` -> long ``(B, S, nsample)``: the first
    ``nsample`` points in index order with ``|p - c|^2 < radius^2``, padded with the first
    neighbour found (PointNet++ convention); index 0 if a centre has no neighbour.
    """
    B, N, _ = xyz.shape
    d2 = _sq_dist(new_xyz, xyz)  # (B, S, N)
    ar = torch.arange(N, device=xyz.device).expand_as(d2)
    cand = torch.where(d2 < radius * radius, ar, torch.full_like(ar, N))
    k = min(nsample, N)
    cand = cand.topk(k, dim=-1, largest=False, sorted=True).values  # (B, S, k) ascending
    first = cand[..., :1]
    first = torch.where(first == N, torch.zeros_like(first), first)
    cand = torch.where(cand == N, first.expand_as(cand), cand)
    if k < nsample:  # fewer points than nsample: pad with the first neighbour
        cand = torch.cat([cand, first.expand(B, cand.shape[1], nsample - k)], dim=-1)
    return cand


def _sq_dist(a: Tensor, b: Tensor) -> Tensor:
    """Exact squared distances ``(B, S, N)`` (no ``a^2 + b^2 - 2ab`` cancellation)."""
    return ((a.unsqueeze(2) - b.unsqueeze(1)) ** 2).sum(-1)


def gather_points(values: Tensor, idx: Tensor) -> Tensor:
    """values ``(B, N, C)``, idx ``(B, ...)`` long -> ``(B, ..., C)``."""
    B = values.shape[0]
    batch = torch.arange(B, device=values.device).view(B, *([1] * (idx.dim() - 1)))
    return values[batch, idx]


def group(
    xyz: Tensor, features: Optional[Tensor], new_xyz: Tensor, idx: Tensor
) -> Tensor:
    """Grouped ``[xyz - centre, features]`` of shape ``(B, S, K, 3 + C)``."""
    grouped_xyz = gather_points(xyz, idx) - new_xyz.unsqueeze(2)
    if features is None:
        return grouped_xyz
    return torch.cat([grouped_xyz, gather_points(features, idx)], dim=-1)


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
        layers += [nn.Linear(c_in, c_out, bias=norm == "none"), ChannelNorm(c_out, norm), nn.ReLU(inplace=True)]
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


class SetAbstraction(nn.Module):
    """Sample (FPS) -> ball-query group -> shared MLP -> max-pool over the group."""

    def __init__(self, in_channels: int, cfg: SAConfig, norm: str):
        super().__init__()
        self.cfg = cfg
        self.mlp = shared_mlp((in_channels + 3, *cfg.mlp), norm)
        self.out_channels = cfg.mlp[-1]

    def forward(self, xyz: Tensor, features: Optional[Tensor]) -> Tuple[Tensor, Tensor]:
        """xyz ``(B, N, 3)``, features ``(B, N, C)`` or None -> new_xyz ``(B, S, 3)``
        (``S = 1`` and the origin for group-all), new features ``(B, S, C_out)``."""
        cfg = self.cfg
        if cfg.npoint is None:
            new_xyz = xyz.new_zeros(xyz.shape[0], 1, 3)
            grouped = xyz if features is None else torch.cat([xyz, features], dim=-1)
            grouped = grouped.unsqueeze(1)  # (B, 1, N, 3 + C)
        else:
            with torch.no_grad():
                fps_idx = farthest_point_sample(xyz.detach(), cfg.npoint)
            new_xyz = gather_points(xyz, fps_idx)
            with torch.no_grad():
                idx = ball_query(cfg.radius, cfg.nsample, xyz.detach(), new_xyz.detach())
            grouped = group(xyz, features, new_xyz, idx)  # (B, S, K, 3 + C)
        return new_xyz, self.mlp(grouped).amax(dim=2)


@dataclasses.dataclass(frozen=True)
class TrunkConfig:
    """Every size of the trunk. The defaults are the paper's / original code's sizes."""

    sa1: SAConfig = SAConfig(32, 0.02, 64, (64, 64, 128))
    sa2: SAConfig = SAConfig(32, 0.04, 128, (128, 128, 256))
    sa3: SAConfig = SAConfig(None, 0.0, 0, (256, 256, 512))
    fc: Tuple[int, ...] = (1024, 512)
    norm: str = "batch"

    @property
    def out_dim(self) -> int:
        return self.fc[-1] if self.fc else self.sa3.mlp[-1]

    @classmethod
    def paper(cls) -> "TrunkConfig":
        return cls()

    @classmethod
    def cpu_small(cls, norm: str = "batch") -> "TrunkConfig":
        """Same widths and radii, fewer neighbours per group: nsample 32 / 32.

        SA2 groups the 32 SA1 centres, so no ball can hold more than 32 distinct points: the
        paper's nsample 128 there is >= 96 padded repeats of the first neighbour. With
        nsample 32 the SA2 neighbourhoods are identical and, since max-pooling ignores
        repeats, the trunk output is identical in ``eval()`` mode (BatchNorm batch statistics
        in ``train()`` mode weight the repeats differently, so training is not bit-identical).
        SA1 (1024 points, nsample 64 -> 32) does drop neighbours in dense regions.
        """
        d = cls()
        return cls(
            sa1=dataclasses.replace(d.sa1, nsample=32),
            sa2=dataclasses.replace(d.sa2, nsample=32),
            sa3=d.sa3,
            fc=d.fc,
            norm=norm,
        )


class PointNet2Trunk(nn.Module):
    """PointNet++ encoder: ``(points (B,N,3), features (B,N,C)) -> (B, config.out_dim)``."""

    def __init__(self, in_channels: int, config: TrunkConfig = TrunkConfig()):
        super().__init__()
        self.in_channels = in_channels
        self.config = config
        self.sa1 = SetAbstraction(in_channels, config.sa1, config.norm)
        self.sa2 = SetAbstraction(self.sa1.out_channels, config.sa2, config.norm)
        self.sa3 = SetAbstraction(self.sa2.out_channels, config.sa3, config.norm)
        self.fc = shared_mlp((self.sa3.out_channels, *config.fc), config.norm)
        self.out_dim = config.out_dim

    def forward(self, points: Tensor, features: Optional[Tensor] = None) -> Tensor:
        """points ``(B, N, 3)`` (hand frame, metres); features ``(B, N, in_channels)`` or
        None when ``in_channels == 0``. Returns ``(B, out_dim)``."""
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
        if self.in_channels == 0:
            features = None
        elif features is None or features.shape[:2] != points.shape[:2] or features.shape[-1] != self.in_channels:
            raise ValueError(
                f"features must be (B, N, {self.in_channels}), got {None if features is None else tuple(features.shape)}"
            )
        xyz, f = self.sa1(points, features)
        xyz, f = self.sa2(xyz, f)
        _, f = self.sa3(xyz, f)
        return self.fc(f.squeeze(1))
