"""The Franka Panda's constants: joint indices of its URDF model, gripper opening, home posture,
joint limits."""

from __future__ import annotations

import numpy as np

ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
HAND_LINK = 8
FINGER_OPEN_M = 0.04  # per finger; 0.08 m total opening
# the home posture: hand 0.5 m above the table pointing forward-down at the person, fingers
# opening sideways (the simulated world's start and the IK's fallback seed)
HOME_JOINTS = (0.0, -0.4, 0.0, -2.6, 0.0, 3.1, 0.785)
# Panda joint limits (Franka's "Robot and interface specifications"; safety/limits.py)
Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
