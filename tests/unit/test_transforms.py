"""Property tests of the rigid-transform helpers (core.transforms)."""

from __future__ import annotations

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from core.transforms import (
    GRIPPER_KEYPOINTS,
    delta_from_pose,
    euler_xyz_from_rotation,
    invert,
    make_pose,
    point_matching_distance,
    point_matching_distances,
    pose_from_delta,
    quat_from_rotation,
    quat_wxyz_from_xyzw,
    quat_xyzw_from_wxyz,
    rotation_about_axis,
    rotation_angle,
    rotation_from_euler_xyz,
    rotation_from_quat,
    transform_points,
)

FEW = settings(max_examples=50, deadline=None)

finite = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False, allow_infinity=False)
angle = st.floats(min_value=-np.pi, max_value=np.pi, allow_nan=False)
# ry strictly inside (-pi/2, pi/2), away from the gimbal lock at +-pi/2
pitch = st.floats(min_value=-np.pi / 2 + 0.05, max_value=np.pi / 2 - 0.05, allow_nan=False)
translation = st.tuples(*[st.floats(min_value=-2.0, max_value=2.0, allow_nan=False)] * 3)


@st.composite
def unit_quats(draw):
    q = np.array(draw(st.tuples(finite, finite, finite, finite)))
    n = np.linalg.norm(q)
    if n < 1e-3:
        q, n = np.array([1.0, 0.0, 0.0, 0.0]), 1.0
    return q / n


@st.composite
def poses(draw):
    return make_pose(draw(translation), rotation_from_quat(draw(unit_quats())))


def _sign_normalised(q):
    q = np.asarray(q, dtype=float)
    # canonical representative of {q, -q}: first non-negligible component positive
    for v in q:
        if abs(v) > 1e-9:
            return q if v > 0 else -q
    return q


def _is_rotation(R):
    return np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0, atol=1e-9)


@FEW
@given(unit_quats())
def test_quat_rotation_round_trip(q):
    R = rotation_from_quat(q)
    assert _is_rotation(R)
    q2 = quat_from_rotation(R)
    assert np.isclose(np.linalg.norm(q2), 1.0)
    assert q2[0] >= 0.0  # documented: w >= 0
    np.testing.assert_allclose(_sign_normalised(q2), _sign_normalised(q), atol=1e-7)
    np.testing.assert_allclose(rotation_from_quat(q2), R, atol=1e-9)


@FEW
@given(angle, pitch, angle)
def test_rotation_quat_round_trip_from_matrix(rx, ry, rz):
    R = rotation_from_euler_xyz(rx, ry, rz)
    np.testing.assert_allclose(rotation_from_quat(quat_from_rotation(R)), R, atol=1e-9)


def test_quat_from_rotation_half_turns():
    """trace(R) = -1: the branches of Shepperd's method that do not divide by w."""
    for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1]):
        R = rotation_about_axis(axis, np.pi)
        q = quat_from_rotation(R)
        np.testing.assert_allclose(rotation_from_quat(q), R, atol=1e-9)


def test_quat_order_conversions():
    q = np.array([0.1, 0.2, 0.3, 0.9])
    np.testing.assert_array_equal(quat_wxyz_from_xyzw(quat_xyzw_from_wxyz(q)), q)
    np.testing.assert_array_equal(quat_xyzw_from_wxyz([1.0, 2.0, 3.0, 4.0]), [2.0, 3.0, 4.0, 1.0])


@FEW
@given(angle, pitch, angle)
def test_euler_xyz_round_trip(rx, ry, rz):
    R = rotation_from_euler_xyz(rx, ry, rz)
    assert _is_rotation(R)
    e = euler_xyz_from_rotation(R)
    # the angles come back (up to 2 pi wrapping), and so does the matrix
    np.testing.assert_allclose(np.angle(np.exp(1j * (e - [rx, ry, rz]))), 0.0, atol=1e-7)
    np.testing.assert_allclose(rotation_from_euler_xyz(*e), R, atol=1e-9)


def test_euler_xyz_convention():
    """R = Rx @ Ry @ Rz, as documented."""
    rx, ry, rz = 0.3, -0.4, 1.1
    expected = rotation_about_axis([1, 0, 0], rx) @ rotation_about_axis([0, 1, 0], ry) @ rotation_about_axis([0, 0, 1], rz)
    np.testing.assert_allclose(rotation_from_euler_xyz(rx, ry, rz), expected, atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(angle, angle, st.sampled_from([np.pi / 2, -np.pi / 2]))
def test_euler_xyz_gimbal_lock_still_reproduces_matrix(rx, rz, ry):
    R = rotation_from_euler_xyz(rx, ry, rz)
    np.testing.assert_allclose(rotation_from_euler_xyz(*euler_xyz_from_rotation(R)), R, atol=1e-7)


@FEW
@given(translation, angle, pitch, angle)
def test_pose_delta_round_trip(t, rx, ry, rz):
    delta = np.array([*t, rx, ry, rz])
    T = pose_from_delta(delta)
    np.testing.assert_allclose(T[:3, 3], t)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    d2 = delta_from_pose(T)
    np.testing.assert_allclose(d2[:3], t, atol=1e-12)
    np.testing.assert_allclose(np.angle(np.exp(1j * (d2[3:] - [rx, ry, rz]))), 0.0, atol=1e-7)
    np.testing.assert_allclose(pose_from_delta(d2), T, atol=1e-9)


@FEW
@given(poses())
def test_delta_pose_round_trip_from_pose(T):
    # within about 1e-6 of ry = +-pi/2 the xyz angles are singular: folding the roll into rx
    # there loses a rotation of the order of that distance
    assume(abs(T[0, 2]) < 1.0 - 1e-6)
    np.testing.assert_allclose(pose_from_delta(delta_from_pose(T)), T, atol=1e-7)


@FEW
@given(poses())
def test_invert(T):
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(T @ invert(T), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(invert(T), np.linalg.inv(T), atol=1e-9)


@FEW
@given(poses(), st.lists(st.tuples(finite, finite, finite), min_size=1, max_size=5))
def test_transform_points_matches_homogeneous(T, pts):
    pts = np.array(pts)
    homog = (T @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
    np.testing.assert_allclose(transform_points(T, pts), homog, atol=1e-12)


@FEW
@given(poses())
def test_point_matching_distance_zero_for_equal_poses(T):
    assert point_matching_distance(T, T) == 0.0
    assert point_matching_distance(T, T.copy()) == 0.0


@FEW
@given(poses(), poses())
def test_point_matching_distance_symmetric_and_non_negative(Ta, Tb):
    d = point_matching_distance(Ta, Tb)
    assert d >= 0.0
    assert np.isclose(d, point_matching_distance(Tb, Ta), rtol=1e-12, atol=1e-15)


def test_point_matching_distance_pure_translation_by_hand():
    # every keypoint moves by the same vector, so the mean L1 is |dx| + |dy| + |dz|
    assert np.isclose(point_matching_distance(np.eye(4), make_pose((0.01, 0, 0))), 0.01)
    assert np.isclose(point_matching_distance(np.eye(4), make_pose((0.01, -0.02, 0.03))), 0.06)


@FEW
@given(poses(), translation)
def test_point_matching_distance_translation_is_l1_of_offset(T, t):
    # a translation in the world after T moves every keypoint by t
    shifted = make_pose(t) @ T
    assert np.isclose(point_matching_distance(T, shifted), np.abs(t).sum(), atol=1e-9)


def test_point_matching_distance_rotation_by_hand():
    """180 degrees about the approach axis z: the keypoints map (x, y, z) -> (-x, -y, z)."""
    R = make_pose(rotation=rotation_about_axis([0, 0, 1], np.pi))
    # palm points fixed; each of the four finger points moves by 2 * 0.053 in y
    expected = (0 + 0 + 4 * 2 * 0.053) / len(GRIPPER_KEYPOINTS)
    assert np.isclose(point_matching_distance(np.eye(4), R), expected)


@FEW
@given(poses(), st.lists(poses(), min_size=1, max_size=6))
def test_point_matching_distances_matches_scalar(Ta, Tbs):
    stack = np.stack(Tbs)
    got = point_matching_distances(Ta, stack)
    assert got.shape == (len(Tbs),)
    expected = [point_matching_distance(Ta, Tb) for Tb in Tbs]
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-12)


@FEW
@given(st.tuples(finite, finite, finite), angle)
def test_rotation_angle_of_axis_rotation(axis, a):
    axis = np.array(axis)
    if np.linalg.norm(axis) < 1e-3:
        axis = np.array([0.0, 0.0, 1.0])
    assert np.isclose(rotation_angle(rotation_about_axis(axis, a)), abs(a), atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=3, max_size=3), st.floats(0.0, np.pi))
def test_rotvec_from_rotation_inverts_rodrigues(axis, angle):
    from core.transforms import rotvec_from_rotation

    axis = np.asarray(axis)
    assume(np.linalg.norm(axis) > 1e-3)
    axis = axis / np.linalg.norm(axis)
    rotvec = rotvec_from_rotation(rotation_about_axis(axis, angle))
    # at exactly pi, +axis and -axis are the same rotation
    np.testing.assert_allclose(rotation_about_axis(rotvec, np.linalg.norm(rotvec)) if np.linalg.norm(rotvec) > 0 else np.eye(3),
                               rotation_about_axis(axis, angle), atol=1e-6)
    assert abs(np.linalg.norm(rotvec) - angle) < 1e-6
