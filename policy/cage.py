"""The cage test: are enough object points between the fingers to close (HandoverSim's GA-DDPG baseline)?

The original system closes on it (or on a grasp score); the servo baseline and the learned
policy share it until a learned grasp-score gate arrives.
"""

from __future__ import annotations

import numpy as np

from core.transforms import invert, transform_points

# Cage region between the fingers in the hand frame, as in HandoverSim's GA-DDPG baseline
# (examples/run_benchmark_gaddpg_hold.py)
CAGE_MIN = np.array([-0.02, -0.05, 0.06])
CAGE_MAX = np.array([0.02, 0.05, 0.11])


def cage_count(object_points_world: np.ndarray, T_world_ee: np.ndarray) -> int:
    local = transform_points(invert(T_world_ee), object_points_world)
    return int(np.all((local > CAGE_MIN) & (local < CAGE_MAX), axis=1).sum())
