"""The Panda's geometry for the safety stage (safety.stage.RobotModel), from its kinematic model.

Surface points: the TCP (between the fingertips), the gripper's palm ends and fingertips, and
the wrist and forearm link origins. They lie on or inside the arm, so distances to the hand
points are at least the true clearance minus the points' spacing; the separation monitor's
robot uncertainty term (Z_r) stands for that coarseness.
"""

from __future__ import annotations

import numpy as np

from safety.limits import PANDA_LIMITS
from core.interface import JointLimits
from core.panda import ARM_JOINTS, HAND_LINK
from sim_handover.kinematics import PandaKinematics

#: The Panda's rated limits as its joint controller knows them (the follower's and the meter's).
PANDA_JOINT_LIMITS = JointLimits(PANDA_LIMITS.velocity, PANDA_LIMITS.acceleration, PANDA_LIMITS.jerk)

TCP_IN_HAND = (0.0, 0.0, 0.105)  # between the fingertips (REFERENCE.md gripper keypoints)
GRIPPER_POINTS_IN_HAND = np.array([
    TCP_IN_HAND, (0.0, 0.0, 0.0), (0.0, 0.1, 0.03), (0.0, -0.1, 0.03), (0.0, 0.053, 0.075),
    (0.0, -0.053, 0.075), (0.0, 0.053, 0.105), (0.0, -0.053, 0.105)])
ARM_LINKS = (3, 4, 5, 6, 7)  # forearm and wrist link origins


class PandaRobotModel:
    def __init__(self, kinematics: PandaKinematics):
        self.kinematics = kinematics

    def surface_points(self, q) -> np.ndarray:
        k = self.kinematics
        T_hand = k.forward(q)  # also poses the model at q
        arm = [s[4] for s in k.p.getLinkStates(k.robot, ARM_LINKS, computeForwardKinematics=True)]
        gripper = GRIPPER_POINTS_IN_HAND @ T_hand[:3, :3].T + T_hand[:3, 3]
        return np.vstack([gripper, np.asarray(arm)])

    def tcp_velocity(self, q, dq) -> np.ndarray:
        k = self.kinematics
        q9 = [float(v) for v in q] + [0.04, 0.04]  # the fingers do not move the TCP
        linear, _ = k.p.calculateJacobian(k.robot, HAND_LINK, list(TCP_IN_HAND), q9, [0.0] * 9, [0.0] * 9)
        return np.asarray(linear)[:, :len(ARM_JOINTS)] @ np.asarray(dq, dtype=float)
