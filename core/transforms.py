"""Rigid-transform helpers shared by the simulator, the expert and the policy.

Conventions (docs/architecture.md): poses are 4x4 float64 matrices named ``T_<to>_<from>``;
quaternions are (w, x, y, z). PyBullet uses (x, y, z, w): convert only at its edge with
``quat_wxyz_from_xyzw`` / ``quat_xyzw_from_wxyz``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

# Gripper keypoints X_g of GA-DDPG's Eq. 2 in the Panda hand frame (values: ``hand_finger_point``
# of its released code): palm base twice,
# finger bases, finger tips. z is the approach direction, fingers open along y.
GRIPPER_KEYPOINTS = np.array(
    [
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0],
        [0.0, 0.053, 0.075],
        [0.0, -0.053, 0.075],
        [0.0, 0.053, 0.105],
        [0.0, -0.053, 0.105],
    ]
)


def quat_wxyz_from_xyzw(q) -> np.ndarray:
    x, y, z, w = q
    return np.array([w, x, y, z], dtype=float)


def quat_xyzw_from_wxyz(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([x, y, z, w], dtype=float)


_IDENTITY_4 = np.eye(4)
_IDENTITY_4.flags.writeable = False


def rotation_from_quat(q_wxyz) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float)
    # np.linalg.norm of a vector is sqrt(q.q); the products in Python floats, not numpy scalars:
    # the same IEEE operations in the same order, so the same matrix, at a fraction of the cost
    # (the simulator and the expert's IK build tens of thousands of poses a rollout)
    w, x, y, z = (q / math.sqrt(q.dot(q))).tolist()
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_rotation(R) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method, stable for all R)."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def make_pose(position=(0.0, 0.0, 0.0), rotation=None) -> np.ndarray:
    """4x4 pose from a position and a 3x3 rotation matrix or a (w, x, y, z) quaternion."""
    T = _IDENTITY_4.copy()
    T[:3, 3] = position
    if rotation is not None:
        rotation = np.asarray(rotation, dtype=float)
        T[:3, :3] = rotation if rotation.shape == (3, 3) else rotation_from_quat(rotation)
    return T


def invert(T) -> np.ndarray:
    Ti = _IDENTITY_4.copy()
    R = T[:3, :3]
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ T[:3, 3]
    return Ti


def transform_points(T, points) -> np.ndarray:
    points = np.asarray(points)
    return points @ T[:3, :3].T + T[:3, 3]


def rotation_about_axis(axis, angle) -> np.ndarray:
    """Rodrigues' formula for a rotation of ``angle`` radians about ``axis``."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def rotation_from_euler_xyz(rx, ry, rz) -> np.ndarray:
    """R = Rx(rx) @ Ry(ry) @ Rz(rz): the extrinsic-z-y-x / intrinsic-x-y-z convention."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rx @ Ry @ Rz


def euler_xyz_from_rotation(R) -> np.ndarray:
    """Inverse of ``rotation_from_euler_xyz`` (ry in [-pi/2, pi/2])."""
    ry = np.arcsin(np.clip(R[0, 2], -1.0, 1.0))
    if abs(R[0, 2]) < 1.0 - 1e-9:
        rx = np.arctan2(-R[1, 2], R[2, 2])
        rz = np.arctan2(-R[0, 1], R[0, 0])
    else:  # gimbal lock: fold all of the roll into rx
        rx = np.arctan2(R[2, 1], R[1, 1])
        rz = 0.0
    return np.array([rx, ry, rz])


def rotvec_from_rotation(R) -> np.ndarray:
    """Axis-angle vector (the rotation's log map) of a rotation matrix."""
    R = np.asarray(R, dtype=float)
    angle = rotation_angle(R)
    axis_sin = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # 2 sin(angle) axis
    if angle < 1e-6:
        return axis_sin / 2.0
    if np.pi - angle > 1e-4:
        return axis_sin * (angle / (2.0 * np.sin(angle)))
    # near pi: the axis from the diagonal of R = 2 a a^T - I, sign from the largest component
    axis = np.sqrt(np.clip((np.diag(R) + 1.0) / 2.0, 0.0, None))
    k = int(np.argmax(axis))
    for j in range(3):
        if j != k:
            axis[j] = np.copysign(axis[j], R[k, j] + R[j, k])
    return axis / np.linalg.norm(axis) * angle


def pose_from_delta(delta) -> np.ndarray:
    """``[dx, dy, dz, rx, ry, rz]`` (Euler xyz) -> 4x4, applied as ``T_new = T_cur @ delta``."""
    delta = np.asarray(delta, dtype=float)
    return make_pose(delta[:3], rotation_from_euler_xyz(*delta[3:]))


def delta_from_pose(T) -> np.ndarray:
    return np.concatenate([T[:3, 3], euler_xyz_from_rotation(T[:3, :3])])


def rotation_angle(R) -> float:
    """Angle of a rotation matrix in radians, in [0, pi]."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def point_matching_distance(T_a, T_b, keypoints=GRIPPER_KEYPOINTS) -> float:
    """Mean L1 distance of the gripper keypoints under two poses (the paper's Eq. 2)."""
    return float(np.abs(transform_points(T_a, keypoints) - transform_points(T_b, keypoints)).sum(-1).mean())


def point_matching_distances(T_a, T_bs, keypoints=GRIPPER_KEYPOINTS) -> np.ndarray:
    """Eq. 2 between one pose and a stack of poses (N, 4, 4) -> (N,)."""
    pa = transform_points(T_a, keypoints)
    pb = np.einsum("nij,kj->nki", T_bs[:, :3, :3], keypoints) + T_bs[:, None, :3, 3]
    return np.abs(pb - pa[None]).sum(-1).mean(-1)


def limit_delta(T_delta: np.ndarray, max_translation: float, max_rotation: float) -> np.ndarray:
    """Shorten a relative pose along its screw path until it fits the per-step bounds."""
    t = T_delta[:3, 3]
    angle = rotation_angle(T_delta[:3, :3])
    s = 1.0
    if np.abs(t).max() > max_translation:
        s = min(s, max_translation / np.abs(t).max())
    if angle > max_rotation:
        s = min(s, max_rotation / angle)
    if s >= 1.0:
        return T_delta
    # geodesic fraction: scale the axis-angle and the translation together
    rotvec = Rotation.from_matrix(T_delta[:3, :3]).as_rotvec()
    return make_pose(t * s, Rotation.from_rotvec(rotvec * s).as_matrix())
