"""The Panda's kinematic model (pybullet_data's URDF): forward kinematics and IK.

The simulator's world uses it for its own IK, and lock-step trials' safety stage for IK and
the arm's geometry (safety/robot_model.py). The live safety node, which has no simulator,
uses core/panda_kinematics.py, the same chain in numpy. This one runs in a PyBullet client of its
own (DIRECT, no physics), so solving never disturbs a simulation.
"""

from __future__ import annotations

import contextlib
import os
import sys

import numpy as np
import pybullet as pb
import pybullet_data
from pybullet_utils.bullet_client import BulletClient

from core.panda import ARM_JOINTS, FINGER_OPEN_M, HAND_LINK, Q_MAX, Q_MIN
from core.panda_kinematics import best_ik, refine_ik
from core.transforms import make_pose, quat_from_rotation, quat_wxyz_from_xyzw, quat_xyzw_from_wxyz

PANDA_URDF = "franka_panda/panda.urdf"


@contextlib.contextmanager
def quiet_stdout():
    """PyBullet's C core prints 'argv[0]=' on every connect; keep it out of tables and JSON."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def pose_from_pb(position, orientation_xyzw) -> np.ndarray:
    return make_pose(position, quat_wxyz_from_xyzw(orientation_xyzw))


def pb_from_pose(T) -> tuple[list, list]:
    return list(T[:3, 3]), list(quat_xyzw_from_wxyz(quat_from_rotation(T[:3, :3])))


class PandaKinematics:
    """``home_joints``: the posture IK is pulled toward (and retried from) when it misses."""

    def __init__(self, home_joints):
        self.home_joints = np.asarray(home_joints, dtype=float)
        with quiet_stdout():
            self.p = BulletClient(pb.DIRECT)
        self.p.setAdditionalSearchPath(pybullet_data.getDataPath())
        self.robot = self.p.loadURDF(PANDA_URDF, [0, 0, 0], useFixedBase=True)
        self._client_id = self.p._client
        self._set(self.home_joints)

    # _set, _hand_pose and the IK steps run thousands of times a trial (the expert checks
    # grasps' reachability every step): they call the raw module with the client id, since
    # BulletClient's per-call attribute wrapping cost as much as the calls themselves

    def _set(self, q) -> None:
        # one call for the seven joints (the same states as seven resetJointState calls)
        pb.resetJointStatesMultiDof(self.robot, ARM_JOINTS, [[float(qj)] for qj in q], physicsClientId=self._client_id)

    def _hand_pose(self) -> np.ndarray:
        state = pb.getLinkState(self.robot, HAND_LINK, computeForwardKinematics=True, physicsClientId=self._client_id)
        return pose_from_pb(state[4], state[5])

    def forward(self, q) -> np.ndarray:
        """T_world_ee of the hand at joint positions q."""
        self._set(q)
        return self._hand_pose()

    def link_origins(self, q, links) -> np.ndarray:
        """(len(links), 3) world origins of those links' frames at joints q (PyBullet reports
        them in single precision)."""
        self._set(q)
        states = pb.getLinkStates(self.robot, list(links), computeForwardKinematics=True,
                                  physicsClientId=self._client_id)
        return np.array([s[4] for s in states])

    def point_jacobian(self, q, point_in_hand=(0.0, 0.0, 0.0)) -> np.ndarray:
        """6x7 geometric Jacobian (linear rows, then angular) of a point fixed in the hand link's
        frame, in world coordinates."""
        q9 = [float(v) for v in q] + [FINGER_OPEN_M, FINGER_OPEN_M]  # the fingers do not move the hand
        linear, angular = pb.calculateJacobian(self.robot, HAND_LINK, [float(v) for v in point_in_hand], q9,
                                               [0.0] * 9, [0.0] * 9, physicsClientId=self._client_id)
        return np.vstack([np.asarray(linear)[:, :len(ARM_JOINTS)], np.asarray(angular)[:, :len(ARM_JOINTS)]])

    def point_jacobians(self, qs, point_in_hand=(0.0, 0.0, 0.0)) -> np.ndarray:
        """(N, 6, 7): :meth:`point_jacobian` at each of N joint vectors."""
        return np.array([self.point_jacobian(q, point_in_hand) for q in qs])

    def solve_ik(self, T_world_ee: np.ndarray, q_now, iterations: int = 8,
                 other_seeds: bool = True) -> tuple[np.ndarray, float, float]:
        """Joint positions reaching the hand pose from ``q_now``, with the residual position
        (m) and orientation (rad) errors measured by forward kinematics.

        PyBullet's solver (seeded from ``q_now``, pulled toward the home posture) gives a
        first guess; damped least-squares steps on the full 6-D error then refine it, as
        PyBullet alone often stops millimetres short or sticks at a joint limit. If that
        still misses (and ``other_seeds``), the refinement is retried from ``q_now`` and
        the home posture.
        """
        q_now = np.asarray(q_now, dtype=float)
        self._set(q_now)
        pos, orn = pb_from_pose(T_world_ee)
        rest = list(self.home_joints) + [FINGER_OPEN_M, FINGER_OPEN_M]
        lower = list(Q_MIN) + [0.0, 0.0]
        upper = list(Q_MAX) + [FINGER_OPEN_M, FINGER_OPEN_M]
        ranges = [u - l for u, l in zip(upper, lower)]
        guess = np.clip(np.array(pb.calculateInverseKinematics(
            self.robot, HAND_LINK, pos, orn, lowerLimits=lower, upperLimits=upper, jointRanges=ranges,
            restPoses=rest, maxNumIterations=60, residualThreshold=1e-4, physicsClientId=self._client_id)[:7]),
            Q_MIN, Q_MAX)
        seeds = (guess, q_now, self.home_joints) if other_seeds else (guess,)
        return best_ik(lambda q: refine_ik(self.forward, self.point_jacobian, T_world_ee, q, iterations), seeds)

    def close(self) -> None:
        if self.p is not None:
            self.p.disconnect()
            self.p = None
