"""The safety stage on its own (safety/stage.py) with the Panda's kinematic model for IK."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.transforms import invert, pose_from_delta, rotation_angle
from safety.limits import PANDA_LIMITS
from safety.stage import SafetyStage, SafetyStageConfig, delta_to_pose
from sim_handover.kinematics import PandaKinematics
from sim_handover.world import WorldConfig

HOME = np.array(WorldConfig().home_joints)


@pytest.fixture(scope="module")
def kinematics():
    k = PandaKinematics(HOME)
    yield k
    k.close()


def action(delta, close=False, **extra) -> dict:
    return {"delta_pose": list(delta), "close": close, **extra}


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-0.06, 0.06), min_size=3, max_size=3), st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3))
def test_delta_convention_matches_the_simulator(translation, euler):
    d = np.array(translation + euler)
    np.testing.assert_allclose(delta_to_pose(d), pose_from_delta(d), atol=1e-12)


def test_ik_reaches_a_reachable_pose_and_forward_agrees(kinematics):
    T_home = kinematics.forward(HOME)
    target = T_home @ pose_from_delta([0.03, -0.02, 0.05, 0.1, 0.0, -0.2])
    q, position_error, rotation_error = kinematics.solve_ik(target, HOME)
    assert position_error < 1e-3 and rotation_error < 1e-2
    reached = kinematics.forward(q)
    assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 1e-3
    assert rotation_angle(reached[:3, :3].T @ target[:3, :3]) < 1e-2


def test_valid_action_becomes_a_joint_target_at_the_commanded_pose(kinematics):
    stage = SafetyStage(kinematics.solve_ik)
    T_now = kinematics.forward(HOME)
    decision = stage.step(action([0.02, 0.0, 0.03, 0.0, 0.1, 0.0], duration_s=0.15), T_now, HOME)
    assert decision.reason is None and not decision.protective_stop and decision.duration_s == 0.15
    reached = kinematics.forward(decision.q_target)
    wanted = T_now @ pose_from_delta([0.02, 0.0, 0.03, 0.0, 0.1, 0.0])
    assert np.linalg.norm(invert(wanted)[:3, :3] @ reached[:3, :3] - np.eye(3)) < 0.02
    assert np.linalg.norm(reached[:3, 3] - wanted[:3, 3]) < 1e-3
    assert np.all(decision.q_target >= PANDA_LIMITS.q_min) and np.all(decision.q_target <= PANDA_LIMITS.q_max)
    assert stage.counters.accepted == 1


@pytest.mark.parametrize("bad, reason", [
    (action([math.nan, 0, 0, 0, 0, 0]), "non_finite"),
    (action([0.5, 0, 0, 0, 0, 0]), "out_of_bounds"),
    (action([0, 0, 0, 0, 0, 0], speed=3.0), "unknown_field"),
    (action([0, 0, 0, 0, 0, 0], duration_s=math.nan), "out_of_bounds"),
    (action([0, 0, 0, 0, 0, 0], duration_s=5.0), "out_of_bounds"),
    ("close the gripper", "not_an_action"),
])
def test_a_bad_action_holds_the_robot_and_is_counted(kinematics, bad, reason):
    stage = SafetyStage(kinematics.solve_ik)
    stage.step(action([0, 0, 0, 0, 0, 0], close=True), kinematics.forward(HOME), HOME)  # gripper closed before
    q_now = HOME + 0.01
    decision = stage.step(bad, kinematics.forward(q_now), q_now)
    assert decision.reason == reason
    np.testing.assert_array_equal(decision.q_target, q_now)
    assert decision.gripper_closed  # kept as it was
    assert stage.counters.rejected[reason] == 1


def test_no_move_keeps_the_motion_and_stop_holds(kinematics):
    stage = SafetyStage(kinematics.solve_ik, SafetyStageConfig())
    decision = stage.step(action([0, 0, 0, 0, 0, 0], close=True, move=False), kinematics.forward(HOME), HOME)
    assert decision.q_target is None and decision.gripper_closed
    stop = stage.stop(HOME)
    assert stop.protective_stop and stop.gripper_closed
    np.testing.assert_array_equal(stop.q_target, HOME)


def test_a_new_trial_starts_with_the_gripper_open(kinematics):
    stage = SafetyStage(kinematics.solve_ik)
    stage.step(action([0, 0, 0, 0, 0, 0], close=True, move=False), kinematics.forward(HOME), HOME)
    assert stage.stop(HOME).gripper_closed  # the last trial ended holding its object
    stage.start_trial()
    assert not stage.stop(HOME).gripper_closed
    hold = stage.step(action([0, 0, 0, 0, 0, 0], move=False), kinematics.forward(HOME), HOME)
    assert not hold.gripper_closed


def test_world_ik_is_the_kinematic_model(kinematics):
    """The simulator's IK is the PyBullet kinematic model's (the lock-step safety layer's): same
    answer from the same posture; the live safety node's numpy model reaches the same pose."""
    from core.panda_kinematics import PandaModel
    from sim_handover.trial.runner import TrialConfig, TrialKey, build_world

    world, _ = build_world(TrialKey("mug", "middle", 0, 0), TrialConfig())
    try:
        target = world.T_world_ee() @ pose_from_delta([0.04, 0.01, 0.05, 0.0, 0.2, 0.1])
        q_world, e_world, _ = world.solve_ik(target)
        q_kin, e_kin, _ = kinematics.solve_ik(target, world.joint_positions())
        np.testing.assert_allclose(q_world, q_kin, atol=1e-9)
        assert e_world == pytest.approx(e_kin)
        _, e_live, r_live = PandaModel(HOME).solve_ik(target, world.joint_positions())
        assert e_live < 1e-3 and r_live < 1e-2
    finally:
        world.close()
