"""The Panda's kinematic model in numpy: forward kinematics, link origins, point Jacobians, IK.

The chain is the one PyBullet builds from pybullet_data's ``franka_panda/panda.urdf`` (xacro's
output of franka_ros' ``panda_arm_hand.urdf.xacro``), the model the simulator and
sim_handover/kinematics.py load: each joint's ``<origin xyz rpy>`` and ``<axis>`` as that file
states them (every arm axis is the joint frame's z), with the base at the world origin. Link
indices are PyBullet's (link i is the child of joint i): 0..6 ``panda_link1..7``, 7
``panda_link8`` (the flange), 8 ``panda_hand`` (core.panda.HAND_LINK). A link's frame is its
URDF frame, what ``getLinkState(...)[4:6]`` reports, not its centre of mass. The fingers
(joints 9, 10) are children of the hand and move none of these frames.

Nothing here needs a simulator, so processes without PyBullet (the live safety node) use it
for IK and the safety stage's geometry.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from core.panda import ARM_JOINTS, HAND_LINK, Q_MAX, Q_MIN
from core.transforms import rotvec_from_rotation

HALF_PI_URDF = 1.57079632679  # the URDF's literal, not math.pi / 2
#: (xyz, rpy) of the origins of panda_joint1..7 (revolute about z), then panda_joint8 and
#: panda_hand_joint (fixed), from pybullet_data's franka_panda/panda.urdf
JOINT_ORIGINS = (
    ((0.0, 0.0, 0.333), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (-HALF_PI_URDF, 0.0, 0.0)),
    ((0.0, -0.316, 0.0), (HALF_PI_URDF, 0.0, 0.0)),
    ((0.0825, 0.0, 0.0), (HALF_PI_URDF, 0.0, 0.0)),
    ((-0.0825, 0.384, 0.0), (-HALF_PI_URDF, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (HALF_PI_URDF, 0.0, 0.0)),
    ((0.088, 0.0, 0.0), (HALF_PI_URDF, 0.0, 0.0)),
    ((0.0, 0.0, 0.107), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (0.0, 0.0, -0.785398163397)),
)
N_ARM = len(ARM_JOINTS)
IK_DAMPING = 0.02  # damped least squares: keeps steps sane near singularities
DAMPING_6 = IK_DAMPING**2 * np.eye(6)


def _origin(xyz, rpy) -> np.ndarray:
    """A URDF origin as a 4x4: translation xyz, rotation Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    T = np.eye(4)
    T[:3, :3] = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                 [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                 [-sp, cp * sr, cp * cr]]
    T[:3, 3] = xyz
    return T


ORIGINS = tuple(_origin(xyz, rpy) for xyz, rpy in JOINT_ORIGINS)
_NEXT, _AFTER = [1, 2, 0], [2, 0, 1]  # the components a cross product pairs


class PandaModel:
    """``home_joints``: the posture IK is retried from when it misses from the current joints.

    Frames of the last joint vector are kept, so a pose, its link origins and its Jacobian at
    the same joints cost one pass down the chain (kept as one tuple: threads sharing a model
    never see one joint vector's key with another's frames).
    """

    def __init__(self, home_joints):
        self.home_joints = np.asarray(home_joints, dtype=float)
        self._last: tuple[bytes | None, list[np.ndarray]] = (None, [])

    def _chain(self, q) -> list[np.ndarray]:
        """World 4x4 frames of links 0..8 at arm joints q (PyBullet's link indices). One vector at a
        time with scalar cos and sin: IK walks it every step, and the batched walk of
        :meth:`point_jacobians` costs more than twice as much for a single vector."""
        q = np.asarray(q, dtype=float)
        key = q.tobytes()
        last_key, frames = self._last
        if key != last_key:
            if q.shape != (N_ARM,):
                raise ValueError(f"expected {N_ARM} arm joint positions, got shape {q.shape}")
            frames, T = [], np.eye(4)
            rz = np.eye(4)
            for i, origin in enumerate(ORIGINS):
                T = T @ origin
                if i < N_ARM:
                    c, s = math.cos(q[i]), math.sin(q[i])
                    rz[0, 0], rz[0, 1], rz[1, 0], rz[1, 1] = c, -s, s, c
                    T = T @ rz
                frames.append(T)
            self._last = (key, frames)
        return frames

    def forward(self, q) -> np.ndarray:
        """T_world_ee: the hand link's frame at joints q."""
        return self._chain(q)[HAND_LINK].copy()

    def link_origins(self, q, links: Sequence[int]) -> np.ndarray:
        """(len(links), 3) world origins of those links' frames at joints q."""
        frames = self._chain(q)
        return np.array([frames[i][:3, 3] for i in links])

    def point_jacobian(self, q, point_in_hand=(0.0, 0.0, 0.0)) -> np.ndarray:
        """6x7 geometric Jacobian (linear rows, then angular) of a point fixed in the hand link's
        frame, in world coordinates."""
        frames = self._chain(q)
        T_hand = frames[HAND_LINK]
        p = T_hand[:3, :3] @ np.asarray(point_in_hand, dtype=float) + T_hand[:3, 3]
        axes = np.array([frames[i][:3, 2] for i in range(N_ARM)])  # joint i turns link i about its z
        arms = p - np.array([frames[i][:3, 3] for i in range(N_ARM)])
        # axes x arms written out: np.cross's axis handling costs more than the products here
        linear = axes[:, _NEXT] * arms[:, _AFTER] - axes[:, _AFTER] * arms[:, _NEXT]
        return np.vstack([linear.T, axes.T])

    def point_jacobians(self, qs, point_in_hand=(0.0, 0.0, 0.0)) -> np.ndarray:
        """(N, 6, 7): :meth:`point_jacobian` at each of N joint vectors, down the chain once for
        all of them (the safety stage checks a planned motion's TCP speed at many samples)."""
        qs = np.asarray(qs, dtype=float)
        if qs.ndim != 2 or qs.shape[1] != N_ARM:
            raise ValueError(f"expected (N, {N_ARM}) arm joint positions, got shape {qs.shape}")
        n = len(qs)
        T = np.broadcast_to(np.eye(4), (n, 4, 4))
        rz = np.zeros((n, 4, 4))
        rz[:, 2, 2] = rz[:, 3, 3] = 1.0
        axes, origins = [], []
        for i, origin in enumerate(ORIGINS):
            T = T @ origin
            if i < N_ARM:
                c, s = np.cos(qs[:, i]), np.sin(qs[:, i])
                rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1] = c, -s, s, c
                T = T @ rz
                axes.append(T[:, :3, 2])
                origins.append(T[:, :3, 3])
        p = T[:, :3, :3] @ np.asarray(point_in_hand, dtype=float) + T[:, :3, 3]
        axes, arms = np.stack(axes, axis=1), p[:, None, :] - np.stack(origins, axis=1)
        linear = axes[..., _NEXT] * arms[..., _AFTER] - axes[..., _AFTER] * arms[..., _NEXT]
        return np.concatenate([linear.transpose(0, 2, 1), axes.transpose(0, 2, 1)], axis=1)

    def solve_ik(self, T_world_ee: np.ndarray, q_now, iterations: int = 8,
                 other_seeds: bool = True) -> tuple[np.ndarray, float, float]:
        """Joint positions reaching the hand pose from ``q_now``, with the residual position
        (m) and orientation (rad) errors measured by forward kinematics.

        Damped least-squares steps on the full 6-D error, within the joint limits, from
        ``q_now``; if that misses (and ``other_seeds``), again from the home posture, and the
        better of the two is returned.
        """
        T_world_ee = np.asarray(T_world_ee, dtype=float)
        q_now = np.clip(np.asarray(q_now, dtype=float), Q_MIN, Q_MAX)
        seeds = (q_now, self.home_joints) if other_seeds else (q_now,)
        return best_ik(lambda q: refine_ik(self.forward, self.point_jacobian, T_world_ee, q, iterations), seeds)


def refine_ik(forward: Callable[[np.ndarray], np.ndarray], jacobian: Callable[[np.ndarray], np.ndarray],
              T_world_ee: np.ndarray, q: np.ndarray, iterations: int) -> tuple[np.ndarray, float, float]:
    """Damped least-squares steps from q toward the hand pose on the full 6-D error, within the
    joint limits: the joints reached and their residual position (m) and orientation (rad) errors.
    ``forward``: joints -> hand pose; ``jacobian``: joints -> the hand origin's 6x7 Jacobian."""
    for it in range(iterations + 1):
        reached = forward(q)
        error = np.concatenate([T_world_ee[:3, 3] - reached[:3, 3],
                                rotvec_from_rotation(T_world_ee[:3, :3] @ reached[:3, :3].T)])
        # np.linalg.norm of a vector is sqrt(x.dot(x)); without its dispatch, the same floats
        position, rotation = error[:3], error[3:]
        position_error, rotation_error = math.sqrt(position.dot(position)), math.sqrt(rotation.dot(rotation))
        if (position_error < 2e-4 and rotation_error < 2e-3) or it == iterations:
            break
        J = jacobian(q)
        q = np.clip(q + J.T @ np.linalg.solve(J @ J.T + DAMPING_6, error), Q_MIN, Q_MAX)
    return q, position_error, rotation_error


def best_ik(refine: Callable[[np.ndarray], tuple[np.ndarray, float, float]],
            seeds: Sequence[np.ndarray]) -> tuple[np.ndarray, float, float]:
    """The best of ``refine`` from each seed in turn (position error plus a tenth of the
    rotation error), stopping at the first that reaches 1 mm and 0.01 rad."""
    best = None
    for seed in seeds:
        solution = refine(seed)
        if best is None or solution[1] + 0.1 * solution[2] < best[1] + 0.1 * best[2]:
            best = solution
        if best[1] < 1e-3 and best[2] < 1e-2:
            break
    return best
