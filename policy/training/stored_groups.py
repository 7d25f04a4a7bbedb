"""A state's sampling and grouping indices as numpy arrays, to keep with it in a replay buffer.

The trunk's indices (``sample_groups``: FPS centres and ball-query neighbours of SA1 and SA2)
depend on a state's points only, so a replay buffer can compute them once when it stores the
state instead of on every batch that draws it: an iteration draws about 15,000 steps (100
updates of 128 plus the statistics batches) and stores about 1000-1500 new ones, and sampling
costs about a third of a BC update (`handover bench policy`: ``policy_bc_update_ms`` with stored
indices against its ``computed_groups_median_ms`` recomputing them, 300 against 464 ms), against
about 2 ms per step to store them. The indices are the same
either way: sampling treats every cloud of a batch alone (tests check them against a batch's).
"""

from __future__ import annotations

import numpy as np
import torch

from policy.pointnet import BallGroups, TrunkConfig, sample_groups

# the layers whose indices are kept; SA3 groups all points
_LAYERS = ("sa1", "sa2")
# clouds sampled at once: sampling's cost is per-op overhead at small batches, memory beyond
_CHUNK = 128


def group_fields(config: TrunkConfig, n_points: int) -> dict[str, tuple[tuple[int, ...], type]]:
    """field -> (per-step shape, dtype) of the indices of a trunk with ``config`` on clouds of
    ``n_points`` points; int16 holds any index below 32768."""
    if n_points >= np.iinfo(np.int16).max:
        raise ValueError(f"clouds of {n_points} points: stored indices are int16")
    fields = {}
    for name in _LAYERS:
        layer = getattr(config, name)
        fields[f"{name}_centres"] = ((layer.npoint,), np.int16)
        fields[f"{name}_neighbours"] = ((layer.npoint, layer.nsample), np.int16)
    return fields


def compute_groups(points: np.ndarray, config: TrunkConfig) -> dict[str, np.ndarray]:
    """The indices of clouds ``points (n, N, 3)`` as the networks compute them from the float32
    tensor of these points (a buffer passes its stored, rounded points)."""
    out = {k: np.empty((len(points), *shape), dtype) for k, (shape, dtype) in group_fields(config, points.shape[1]).items()}
    for start in range(0, len(points), _CHUNK):
        chunk = torch.as_tensor(np.asarray(points[start:start + _CHUNK], dtype=np.float32))
        for name, groups in zip(_LAYERS, sample_groups(chunk, config)):
            out[f"{name}_centres"][start:start + len(chunk)] = groups.centres.numpy()
            out[f"{name}_neighbours"][start:start + len(chunk)] = groups.neighbours.numpy()
    return out


def has_groups(batch: dict[str, np.ndarray], prefix: str = "") -> bool:
    return all(f"{prefix}{name}_{part}" in batch for name in _LAYERS for part in ("centres", "neighbours"))


def groups_of(batch: dict[str, np.ndarray], prefix: str, device: torch.device) -> tuple[BallGroups, BallGroups]:
    """The ``groups=`` argument of the networks from a batch's stored indices."""
    def index(key: str) -> torch.Tensor:
        return torch.as_tensor(batch[prefix + key].astype(np.int64), device=device)

    g1, g2 = (BallGroups(index(f"{name}_centres"), index(f"{name}_neighbours")) for name in _LAYERS)
    return g1, g2
