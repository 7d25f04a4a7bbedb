"""The numpy Panda model (core/panda_kinematics.py) against PyBullet's, on random joints inside
the limits: hand pose, link origins and point Jacobians agree; its IK reaches reachable poses;
the safety stage's robot model reads the same geometry through either."""

from __future__ import annotations

import numpy as np
import pybullet as pb
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.panda import FINGER_OPEN_M, HAND_LINK, HOME_JOINTS, Q_MAX, Q_MIN
from core.panda_kinematics import PandaModel
from core.transforms import rotation_angle
from safety.robot_model import ARM_LINKS, PandaRobotModel
from sim_handover.kinematics import PandaKinematics

HOME = np.array(HOME_JOINTS)
# PyBullet reports link states in single precision: positions to ~6e-8 m, quaternions to ~6e-8
POSITION_TOL = 1e-6
ROTATION_TOL = 2e-6
JACOBIAN_TOL = 1e-9  # calculateJacobian works in double precision

unit = st.floats(0.0, 1.0)
joints = st.lists(unit, min_size=7, max_size=7).map(lambda u: Q_MIN + np.array(u) * (Q_MAX - Q_MIN))
points = st.lists(st.floats(-0.3, 0.3), min_size=3, max_size=3).map(np.array)


@pytest.fixture(scope="module")
def pybullet_model():
    k = PandaKinematics(HOME)
    yield k
    k.close()


@pytest.fixture(scope="module")
def model():
    return PandaModel(HOME)


@settings(max_examples=60, deadline=None)
@given(joints)
def test_hand_pose_and_link_origins_match_pybullet(pybullet_model, model, q):
    k = pybullet_model
    T, T_pb = model.forward(q), k.forward(q)  # k.forward also poses PyBullet's model at q
    assert np.abs(T[:3, 3] - T_pb[:3, 3]).max() < POSITION_TOL
    assert np.abs(T[:3, :3] - T_pb[:3, :3]).max() < ROTATION_TOL
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
    links = list(range(HAND_LINK + 1))
    direct = np.array([s[4] for s in pb.getLinkStates(k.robot, links, computeForwardKinematics=True,
                                                      physicsClientId=k._client_id)])
    assert np.abs(model.link_origins(q, links) - direct).max() < POSITION_TOL
    assert np.abs(model.link_origins(q, ARM_LINKS) - k.link_origins(q, ARM_LINKS)).max() < POSITION_TOL


@settings(max_examples=60, deadline=None)
@given(joints, points)
def test_point_jacobian_matches_pybullet(pybullet_model, model, q, point):
    k = pybullet_model
    linear, angular = pb.calculateJacobian(k.robot, HAND_LINK, list(point), list(q) + [FINGER_OPEN_M] * 2,
                                           [0.0] * 9, [0.0] * 9, physicsClientId=k._client_id)
    direct = np.vstack([np.asarray(linear)[:, :7], np.asarray(angular)[:, :7]])
    J = model.point_jacobian(q, point)
    assert J.shape == (6, 7)
    assert np.abs(J - direct).max() < JACOBIAN_TOL
    assert np.abs(J - k.point_jacobian(q, point)).max() < JACOBIAN_TOL


@settings(max_examples=30, deadline=None)
@given(joints, points)
def test_point_jacobian_is_the_derivative_of_the_pose(model, q, point):
    """Central differences of the point's position and the hand's rotation, column by column."""
    J, h = model.point_jacobian(q, point), 1e-6
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = h
        T_plus, T_minus = model.forward(q + dq), model.forward(q - dq)
        velocity = (T_plus[:3, :3] @ point + T_plus[:3, 3] - T_minus[:3, :3] @ point - T_minus[:3, 3]) / (2 * h)
        W = (T_plus[:3, :3] - T_minus[:3, :3]) / (2 * h) @ model.forward(q)[:3, :3].T
        np.testing.assert_allclose(J[:3, j], velocity, atol=1e-7)
        np.testing.assert_allclose(J[3:, j], [W[2, 1], W[0, 2], W[1, 0]], atol=1e-7)


@settings(max_examples=30, deadline=None)
@given(joints, st.lists(st.floats(-1.0, 1.0), min_size=7, max_size=7).map(np.array))
def test_the_robot_model_reads_the_same_geometry_from_either(pybullet_model, model, q, dq):
    ours, theirs = PandaRobotModel(model), PandaRobotModel(pybullet_model)
    assert np.abs(ours.surface_points(q) - theirs.surface_points(q)).max() < POSITION_TOL
    assert np.abs(ours.tcp_velocity(q, dq) - theirs.tcp_velocity(q, dq)).max() < JACOBIAN_TOL


# away from the joint limits, where clipping stalls the steps, and within 0.1 rad per joint
reachable = st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7).map(
    lambda u: Q_MIN + 0.15 + np.array(u) * (Q_MAX - Q_MIN - 0.3))
nearby = st.lists(st.floats(-0.1, 0.1), min_size=7, max_size=7).map(np.array)


@settings(max_examples=80, deadline=None)
@given(reachable, nearby)
def test_ik_reaches_a_reachable_pose_from_a_nearby_start(model, q_target, offset):
    T_target = model.forward(q_target)
    q, position_error, rotation_error = model.solve_ik(T_target, q_target + offset)
    assert position_error < 1e-3 and rotation_error < 1e-2
    assert np.all(q >= Q_MIN) and np.all(q <= Q_MAX)
    reached = model.forward(q)  # the reported errors are the pose's
    assert abs(np.linalg.norm(reached[:3, 3] - T_target[:3, 3]) - position_error) < 1e-9
    assert abs(rotation_angle(T_target[:3, :3] @ reached[:3, :3].T) - rotation_error) < 1e-6


def test_ik_retries_from_home_when_the_current_joints_lead_nowhere(model):
    T_target = model.forward(HOME + 0.05)
    _, stuck, _ = model.solve_ik(T_target, Q_MIN, other_seeds=False)
    _, position_error, rotation_error = model.solve_ik(T_target, Q_MIN)
    assert stuck > 1e-2  # the corner of the joint box is too far for a few steps
    assert position_error < 1e-3 and rotation_error < 1e-2


def test_ik_of_an_unreachable_pose_stays_within_the_limits_and_says_how_far_it_is(model):
    T_target = model.forward(HOME)
    T_target[:3, 3] += [2.0, 0.0, 0.0]
    q, position_error, _ = model.solve_ik(T_target, HOME)
    assert np.all(q >= Q_MIN) and np.all(q <= Q_MAX)
    assert position_error > 1.0
    assert position_error == pytest.approx(np.linalg.norm(model.forward(q)[:3, 3] - T_target[:3, 3]))


def test_a_joint_vector_of_the_wrong_length_is_refused(model):
    with pytest.raises(ValueError):
        model.forward(np.zeros(9))


def test_the_batched_jacobians_are_the_jacobians_one_by_one():
    model = PandaModel(HOME_JOINTS)
    qs = np.random.default_rng(3).uniform(Q_MIN, Q_MAX, (25, 7))
    batched = model.point_jacobians(qs, (0.0, 0.0, 0.105))
    one_by_one = np.array([model.point_jacobian(q, (0.0, 0.0, 0.105)) for q in qs])
    np.testing.assert_allclose(batched, one_by_one, rtol=0, atol=1e-12)
