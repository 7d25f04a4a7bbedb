"""The Panda's geometry for the safety stage (safety.stage.RobotModel), from its kinematic model.

Surface points: the TCP (between the fingertips), the gripper's palm ends and fingertips, and
the wrist and forearm link origins. They lie on or inside the arm, so distances to the hand
points are at least the true clearance minus the points' spacing; the separation monitor's
robot uncertainty term (Z_r) stands for that coarseness.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from core.interface import JointLimits
from safety.limits import PANDA_LIMITS

#: The Panda's rated limits as its joint controller knows them (the follower's and the meter's).
PANDA_JOINT_LIMITS = JointLimits(PANDA_LIMITS.velocity, PANDA_LIMITS.acceleration, PANDA_LIMITS.jerk)

TCP_IN_HAND = (0.0, 0.0, 0.105)  # between the fingertips (core.transforms.GRIPPER_KEYPOINTS)
GRIPPER_POINTS_IN_HAND = np.array([
    TCP_IN_HAND, (0.0, 0.0, 0.0), (0.0, 0.1, 0.03), (0.0, -0.1, 0.03), (0.0, 0.053, 0.075),
    (0.0, -0.053, 0.075), (0.0, 0.053, 0.105), (0.0, -0.053, 0.105)])
ARM_LINKS = (3, 4, 5, 6, 7)  # forearm and wrist link origins


class ArmKinematics(Protocol):
    """The Panda's kinematic model as the robot model reads it (core/panda_kinematics.py's
    PandaModel; sim_handover/kinematics.py's PandaKinematics, PyBullet's)."""

    def forward(self, q: np.ndarray) -> np.ndarray:
        """T_world_ee (4x4): the hand link's frame at joints q."""

    def link_origins(self, q: np.ndarray, links: Sequence[int]) -> np.ndarray:
        """(len(links), 3) world origins of those links' frames (PyBullet's link indices)."""

    def point_jacobian(self, q: np.ndarray, point_in_hand) -> np.ndarray:
        """6x7 Jacobian (linear; angular) of a point fixed in the hand link's frame."""

    def point_jacobians(self, qs: np.ndarray, point_in_hand) -> np.ndarray:
        """(N, 6, 7): the point's Jacobian at each of N joint vectors."""


class PandaRobotModel:
    def __init__(self, kinematics: ArmKinematics):
        self.kinematics = kinematics

    def surface_points(self, q) -> np.ndarray:
        k = self.kinematics
        T_hand = k.forward(q)
        gripper = GRIPPER_POINTS_IN_HAND @ T_hand[:3, :3].T + T_hand[:3, 3]
        return np.vstack([gripper, k.link_origins(q, ARM_LINKS)])

    def tcp_velocity(self, q, dq) -> np.ndarray:
        linear = self.kinematics.point_jacobian(q, TCP_IN_HAND)[:3]
        return linear @ np.asarray(dq, dtype=float)

    def tcp_velocities(self, qs, dqs) -> np.ndarray:
        """(N, 3): the TCP's velocity at each of N joint positions and velocities."""
        jacobians = self.kinematics.point_jacobians(qs, TCP_IN_HAND)
        return np.array([J[:3] @ np.asarray(dq, dtype=float) for J, dq in zip(jacobians, dqs)])
