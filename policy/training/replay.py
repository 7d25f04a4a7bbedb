"""Replay buffer of policy steps, stored as whole episodes in a ring (numpy, CPU).

A step's successor is the next slot unless the step ends its episode (``done``); episodes are
added whole and always end with ``done``, so a surviving step's successor has survived too.
Points are kept as float16 (hand frame, sub-millimetre near the gripper) to halve memory.
Given the trunk's config, a buffer also keeps each step's sampling and grouping indices,
computed once from the stored points (policy/training/stored_groups.py), and batches carry them.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from policy.pointnet import TrunkConfig
from policy.training.stored_groups import compute_groups, group_fields

# candidate grasps kept per step besides the expert's goal, for the goal loss over a set
GOAL_CANDIDATES = 7
# fields an episode or a saved buffer may lack (hindsight goals, files from before the fields
# existed): stored as zeros, i.e. no candidates, not a successful attempt
_OPTIONAL = ("goal_candidates", "goal_candidates_mask", "success")


def _fields(n_points: int) -> dict[str, tuple[tuple[int, ...], type]]:
    """field -> (per-step shape, dtype)"""
    return {
        "points": ((n_points, 3), np.float16),
        "labels": ((n_points,), np.uint8),
        "remaining": ((), np.float32),
        "action": ((6,), np.float32),  # executed delta
        "expert_action": ((6,), np.float32),  # the expert's clean action from this state
        "has_expert": ((), np.bool_),
        "goal": ((7,), np.float32),  # the grasp the expert aimed at, [qw, qx, qy, qz, t]
        "has_goal": ((), np.bool_),
        # the candidate grasps nearest the hand (layout of goal), where goal_candidates_mask is
        # set: with the goal, right answers for OptimConfig.goal_loss = "set"
        "goal_candidates": ((GOAL_CANDIDATES, 7), np.float32),
        "goal_candidates_mask": ((GOAL_CANDIDATES,), np.bool_),
        "reward": ((), np.float32),
        "done": ((), np.bool_),
        "success": ((), np.bool_),  # the step belongs to a successful trial's final attempt (return > 0)
    }


def _stored(source, key: str):
    """``source[key]``, or 0 for an optional field ``source`` lacks (a required one raises)."""
    return 0 if key in _OPTIONAL and key not in source else source[key]


class ReplayBuffer:
    def __init__(self, capacity: int, n_points: int, trunk: TrunkConfig | None = None):
        """``trunk``: keep the indices of a trunk with this config with every step."""
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1, got {capacity}")
        self.capacity, self.n_points, self.trunk = capacity, n_points, trunk
        fields = _fields(n_points)
        self.group_keys = ()
        if trunk is not None:
            groups = group_fields(trunk, n_points)
            fields.update(groups)
            self.group_keys = tuple(groups)
        self.data = {k: np.zeros((capacity, *shape), dtype) for k, (shape, dtype) in fields.items()}
        self.size = 0
        self.ptr = 0

    def __len__(self) -> int:
        return self.size

    def add_episode(self, episode: dict[str, np.ndarray]) -> None:
        n = len(episode["reward"])
        if n == 0:
            return
        if not episode["done"][-1]:
            raise ValueError("an episode must end with done")
        if n > self.capacity:
            raise ValueError(f"episode of {n} steps exceeds the replay capacity {self.capacity}")
        idx = (self.ptr + np.arange(n)) % self.capacity
        for key, array in self.data.items():
            if key not in self.group_keys:
                array[idx] = _stored(episode, key)
        self._store_groups(idx)
        self.ptr = int((self.ptr + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    @property
    def batch_group_keys(self) -> tuple[str, ...]:
        """The keys of a ``sample`` batch that hold stored indices: each step's and its successor's."""
        return self.group_keys + tuple("next_" + k for k in self.group_keys)

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """``n`` random steps with their successors as ``next_points`` / ``next_labels`` /
        ``next_remaining`` (a terminal step's successor is itself; the target ignores it)."""
        if self.size == 0:
            raise ValueError("sampling an empty replay buffer")
        idx = rng.integers(0, self.size, n)
        nxt = np.where(self.data["done"][idx], idx, (idx + 1) % self.capacity)
        batch = {k: v[idx] for k, v in self.data.items()}
        for k in ("points", "labels", "remaining", *self.group_keys):
            batch["next_" + k] = self.data[k][nxt]
        return batch

    def _store_groups(self, idx: np.ndarray) -> None:
        """The indices of the steps in slots ``idx``, from their points as stored (rounded)."""
        if self.trunk is None:
            return
        for key, array in compute_groups(self.data["points"][idx], self.trunk).items():
            self.data[key][idx] = array

    def save(self, path: Path) -> None:
        """Atomically write the filled part (in slot order) with the ring position."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
        np.savez(tmp, size=self.size, ptr=self.ptr, capacity=self.capacity,
                 **{k: v[: self.size] for k, v in self.data.items()})
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path, capacity: int, n_points: int, trunk: TrunkConfig | None = None) -> "ReplayBuffer":
        """A saved buffer; with ``trunk``, indices the file lacks (a buffer saved without them)
        are computed from its points, once, on loading."""
        with np.load(path) as z:
            if int(z["capacity"]) != capacity or z["points"].shape[1:] != (n_points, 3):
                raise ValueError(f"{path}: buffer of capacity {int(z['capacity'])} and {z['points'].shape[1]} points, "
                                 f"the config asks for {capacity} and {n_points}")
            buffer = cls(capacity, n_points, trunk)
            buffer.size, buffer.ptr = int(z["size"]), int(z["ptr"])
            stored = all(k in z.files and z[k].shape[1:] == buffer.data[k].shape[1:] for k in buffer.group_keys)
            for k, v in buffer.data.items():
                if k not in buffer.group_keys or stored:
                    v[: buffer.size] = _stored(z, k)
        if not stored:
            buffer._store_groups(np.arange(buffer.size))
        return buffer
