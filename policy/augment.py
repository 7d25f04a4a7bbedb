"""Training-batch augmentation by the gripper's symmetry: a half turn about the approach axis.

The Panda hand is symmetric under a rotation by pi about its approach axis (z): the fingers
swap places and the gripper keypoints map onto each other. A step seen from the hand turned by
that half turn is the same scene with every hand-frame quantity conjugated by ``R = Rz(pi)``:
points ``(x, y, z) -> (-x, -y, z)``, a delta pose ``T -> R T R^-1`` (with ``R = Rx Ry Rz``
each factor conjugates alone: ``(rx, ry, rz) -> (-rx, -ry, rz)``), the grasp goal likewise
(quaternion ``(w, x, y, z) -> (w, -x, -y, z)``). The expert's labels are equivariant under it
(it chooses among finger-swapped grasps by point matching, which the swap preserves, and its
world-frame rules concern the approach axis only), so a turned step is a demonstration the
robot could have been given; the reward and the point labels do not change.

Why: the actor fits its buffers far better than it acts in new states of the same kind (the
training metrics' ``heldout_bc_loss`` against ``bc_loss``); turning a share of every batch
adds distinct inputs at no simulation cost.
"""

from __future__ import annotations

import numpy as np

ACTION_SIGNS = np.array([-1, -1, 1, -1, -1, 1], np.float32)  # [dx, dy, dz, rx, ry, rz]
GOAL_SIGNS = np.array([1, -1, -1, 1, -1, -1, 1], np.float32)  # [qw, qx, qy, qz, tx, ty, tz]
POINT_SIGNS = np.array([-1, -1, 1], np.float32)

_SIGNS = {"points": POINT_SIGNS, "next_points": POINT_SIGNS, "action": ACTION_SIGNS,
          "expert_action": ACTION_SIGNS, "goal": GOAL_SIGNS}


def half_turn(batch: dict[str, np.ndarray], turned: np.ndarray) -> dict[str, np.ndarray]:
    """A copy of ``batch`` whose steps where ``turned`` (bool, one per step) are seen from the
    hand turned by pi about its approach axis; other fields and steps are shared, not copied."""
    turned = np.asarray(turned, dtype=bool)
    out = dict(batch)
    for key, signs in _SIGNS.items():
        if key in batch:
            values = np.array(batch[key], copy=True)
            values[turned] = values[turned] * signs.astype(values.dtype)
            out[key] = values
    return out


def random_half_turn(batch: dict[str, np.ndarray], rng: np.random.Generator,
                     probability: float = 0.5) -> dict[str, np.ndarray]:
    """``half_turn`` of each step independently with ``probability``."""
    return half_turn(batch, rng.random(len(batch["remaining"])) < probability)
