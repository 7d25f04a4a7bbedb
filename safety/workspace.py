"""Workspace box for end-effector (TCP) positions, in the robot base frame (metres).

Default box and why (the table top is the base plane z = 0, DESIGN/sim_handover):
- x 0.20..0.95: below 0.2 m the hand would pass over the robot's own base and shoulder;
  the Panda reaches 0.855 m from the shoulder axis plus the ~0.2 m flange-to-TCP length,
  so 0.95 m is reachable only with a nearly straight arm and is the practical outer edge.
- y -0.60..0.60: covers the left/middle/right handover settings in front of the robot
  while keeping the arm out of the areas beside the base where people stand or pass.
- z 0.05..0.90: 5 cm above the table keeps the fingers off it with tracking error;
  0.9 m is above any handover height (sim handover height 0.30 m) and below the reach top.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WorkspaceBox:
    x_m: tuple[float, float] = (0.20, 0.95)
    y_m: tuple[float, float] = (-0.60, 0.60)
    z_m: tuple[float, float] = (0.05, 0.90)

    def __post_init__(self):
        for lo, hi in (self.x_m, self.y_m, self.z_m):
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise ValueError("each workspace interval must be finite with lo < hi")

    @property
    def lower(self) -> np.ndarray:
        return np.array([self.x_m[0], self.y_m[0], self.z_m[0]])

    @property
    def upper(self) -> np.ndarray:
        return np.array([self.x_m[1], self.y_m[1], self.z_m[1]])


DEFAULT_WORKSPACE = WorkspaceBox()


def _points(p) -> np.ndarray:
    a = np.asarray(p, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ValueError(f"expected (..., 3) positions, got shape {a.shape}")
    return a


def in_workspace(p, box: WorkspaceBox = DEFAULT_WORKSPACE):
    """True where a position lies inside the box (edges included); NaN is outside.
    A (3,) input gives a bool, an (N, 3) input an (N,) bool array."""
    a = _points(p)
    inside = np.all((a >= box.lower) & (a <= box.upper), axis=-1)
    return bool(inside) if inside.ndim == 0 else inside


def clip_to_workspace(p, box: WorkspaceBox = DEFAULT_WORKSPACE) -> np.ndarray:
    """The nearest point inside the box. Raises ``ValueError`` on a non-finite position."""
    a = _points(p)
    if not np.all(np.isfinite(a)):
        raise ValueError("non-finite position")
    return np.clip(a, box.lower, box.upper)


def distance_outside(p, box: WorkspaceBox = DEFAULT_WORKSPACE):
    """Euclidean distance from a position to the box (0 inside)."""
    a = _points(p)
    d = np.linalg.norm(np.maximum(box.lower - a, 0) + np.maximum(a - box.upper, 0), axis=-1)
    return float(d) if d.ndim == 0 else d
