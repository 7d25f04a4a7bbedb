"""The safety stage's motion layer: jerk-limited following within the rated limits in a trial,
separation scaling and protective stops in a constructed scene, watchdog halt and resume."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.policies import make_policy
from core.transforms import make_pose
from safety.robot_model import PANDA_JOINT_LIMITS, PandaRobotModel
from safety.stage import PersonView, SafetyStage
from sim_handover.follower import JointFollower
from sim_handover.kinematics import PandaKinematics
from sim_handover.shapes import Part
from sim_handover.trial.lockstep import CameraOrTrueHand, LockstepSafety
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner
from sim_handover.world import WorldConfig

HOME = np.array(WorldConfig().home_joints)
DT = 1.0 / 240


@pytest.fixture(scope="module")
def kinematics():
    k = PandaKinematics(HOME)
    yield k
    k.close()


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-0.4, 0.4), min_size=7, max_size=7), st.floats(0.05, 1.0), st.integers(1, 60))
def test_follower_reference_stays_within_the_scaled_limits(offset, scale, switch_after):
    f = JointFollower(HOME, DT)
    f.move_to(HOME + np.array(offset), 0.15, PANDA_JOINT_LIMITS, scale * 0.5, 0.3, 0.05)
    q = [f.step()[0].copy() for _ in range(switch_after)]
    f.move_to(HOME - np.array(offset), 0.15, PANDA_JOINT_LIMITS, scale * 0.5, 0.3, 0.05)  # a new target mid-way
    q += [f.step()[0].copy() for _ in range(240)]
    v, a, j = _finite_differences(q)
    tol = 1.02  # finite differences of the sampled reference
    assert np.all(np.abs(v) <= PANDA_JOINT_LIMITS.velocity * scale * 0.5 * tol + 1e-9)
    assert np.all(np.abs(a) <= PANDA_JOINT_LIMITS.acceleration * 0.3 * tol + 1e-6)
    assert np.all(np.abs(j) <= PANDA_JOINT_LIMITS.jerk * 0.05 * tol + 1e-3)


def _finite_differences(q):
    v = np.diff(np.array(q), axis=0) / DT
    a = np.diff(v, axis=0) / DT
    return v, a, np.diff(a, axis=0) / DT


def test_reflex_brings_the_reference_back_to_the_held_arm_within_the_limits():
    f = JointFollower(HOME, DT)
    f.move_to(HOME + 0.5, 0.15, PANDA_JOINT_LIMITS, 0.5, 0.3, 0.05)
    q = [f.step()[0].copy() for _ in range(60)]
    held_back = q[-1] - 0.12  # where a contact kept the arm, behind its moving reference
    f.reflex(held_back)
    assert f.reflexing
    f.move_to(HOME + 0.5, 0.15, PANDA_JOINT_LIMITS, 0.5, 0.3, 0.05)  # commands wait for the reflex
    f.halt(PANDA_JOINT_LIMITS)
    q += [f.step()[0].copy() for _ in range(480)]
    assert not f.moving and not f.reflexing and np.all(f.dq == 0.0)
    np.testing.assert_allclose(q[-1], held_back, atol=1e-9)  # let go of the stored-up error
    # continuous through the reflex (no step to the measured state), braking within the rated limits
    v, a, j = _finite_differences(q)
    tol = 1.02  # finite differences of the sampled reference
    assert np.all(np.abs(v) <= PANDA_JOINT_LIMITS.velocity * tol + 1e-9)
    assert np.all(np.abs(a) <= PANDA_JOINT_LIMITS.acceleration * tol + 1e-6)
    assert np.all(np.abs(j) <= PANDA_JOINT_LIMITS.jerk * tol + 1e-3)
    assert np.abs(a).max() > PANDA_JOINT_LIMITS.acceleration.min() * 0.3  # harder than the HRI profile
    f.move_to(HOME, 0.15, PANDA_JOINT_LIMITS)  # at rest: commands move it again
    assert f.moving


def test_joint_motion_measured_in_a_trial_stays_within_the_rated_limits():
    safety = LockstepSafety()
    result = TrialRunner(TrialKey("remote", "left_to_right", 1, 0), make_policy("expert"), to_joints=safety).run()
    assert result.outcome == "success"
    for ratio in (result.max_joint_velocity_ratio, result.max_joint_acceleration_ratio, result.max_joint_jerk_ratio):
        assert 0.0 < ratio < 1.0
    assert result.max_ee_speed_mps < 0.5 * 1.1  # the Cartesian cap (sampled at 30 Hz)
    assert any(d.speed_scale < 0.5 for _, d in safety.decisions)  # slowed near the hand


def test_the_jolts_of_a_grasp_are_told_apart_from_free_motion():
    """The towel taken from a moving hand: a finger meeting the towel jolts the wrist (the peak
    acceleration is at a contact step), the arm's own motion stays within its rated limits."""
    result = TrialRunner(TrialKey("towel", "right_to_left", 0, 0), make_policy("expert"),
                         to_joints=LockstepSafety()).run()
    free = (result.max_free_joint_velocity_ratio, result.max_free_joint_acceleration_ratio,
            result.max_free_joint_jerk_ratio)
    assert all(0.0 < ratio < 1.0 for ratio in free)
    assert result.max_joint_acceleration_ratio > result.max_free_joint_acceleration_ratio  # the peak is a contact's
    assert result.max_joint_velocity_ratio >= result.max_free_joint_velocity_ratio


def _toward(kinematics, distance_m):
    """A stage, the TCP now, and hand points ``distance_m`` ahead of the TCP along the approach."""
    model = PandaRobotModel(kinematics)
    T = kinematics.forward(HOME)
    tcp = model.surface_points(HOME)[0]
    hand = tcp + T[:3, 2] * distance_m + np.random.default_rng(0).uniform(-0.01, 0.01, (50, 3))
    return SafetyStage(kinematics.solve_ik, robot=model), T, PersonView(hand, np.zeros(3))


def move(phase, goal=None):
    return {"delta_pose": [0.0, 0.0, 0.02, 0.0, 0.0, 0.0], "close": False, "duration_s": 0.15, "phase": phase,
            **({"T_ee_goal": goal} if goal is not None else {})}


def test_separation_slows_then_stops_when_the_robot_closes_in(kinematics):
    scales = []
    for d in np.arange(1.0, 0.02, -0.02):  # closing in, until the first stop
        stage, T, person = _toward(kinematics, float(d))
        decision = stage.step(move("retreat"), T, HOME, person)
        if decision.protective_stop:
            break
        assert decision.q_target is not None
        scales.append(decision.separation_scale)
    assert scales[0] == 1.0 and all(a >= b for a, b in zip(scales, scales[1:]))  # never faster nearer
    assert 0 < scales[-1] < stage.config.separation.min_scale  # slowed below S_p before the stop
    # a still hand (v_h = 0): stopped once within S_p at rest, C + Z_d + Z_r = 6 cm
    stage, T, person = _toward(kinematics, 0.07)
    stop = stage.step(move("retreat"), T, HOME, person)
    assert stop.protective_stop and stop.halt and stop.reason == "protective_stop"
    assert stop.hand_distance_m < 0.06


def test_the_final_approach_goes_on_slowed_until_contact_is_predicted(kinematics):
    goal = np.eye(4)
    goal[2, 3] = 0.1
    stage, T, person = _toward(kinematics, 0.10)
    slowed = stage.step(move("approach", goal), T, HOME, person)
    assert not slowed.protective_stop and slowed.reason is None and "final_approach" in slowed.reasons
    assert slowed.separation_scale == stage.config.separation.final_approach_scale
    stage, T, person = _toward(kinematics, 0.025)  # the target (2 cm on) touches the hand
    contact = stage.step(move("approach", goal), T, HOME, person)
    assert contact.protective_stop and contact.reason == "contact"


class GapInPerception(CameraOrTrueHand):
    def __call__(self, runner):
        sighting = super().__call__(runner)
        return None if 1.0 <= runner.world.time < 1.6 else sighting


def test_stale_perception_stops_and_fresh_perception_resumes():
    safety = LockstepSafety(hand_source=GapInPerception())
    result = TrialRunner(TrialKey("mug", "middle", 0, 0), make_policy("expert"), to_joints=safety).run()
    during = [d for t, d in safety.decisions if 1.2 <= t < 1.6]
    after = [d for t, d in safety.decisions if 1.6 <= t < 2.2]
    assert during and all(d.protective_stop and d.reason == "perception_stale" for d in during)
    assert any(d.q_target is not None and not d.halt for d in after)  # moving again
    assert result.protective_stops >= 1 and result.outcome == "success"


@pytest.mark.slow
def test_collision_reflex_bounds_the_tracking_error_when_a_contact_holds_the_arm():
    # a fixed wall 5 cm beyond the open fingertips, square to the approach, and a lawful move 20 cm
    # along it: without the reflex the arm falls ever further behind its reference and keeps
    # pushing into the wall; with it the reference brakes at the rated limits from where the
    # reflex fires, so the error ends within the reference's braking distance past the trigger,
    # and a jump to the measured state (far beyond the rated acceleration) never happens
    runner = TrialRunner(TrialKey("mug", "left", 0, 0), None, TrialConfig(), camera_on=False)
    w = runner.world
    try:
        T_ee = w.T_world_ee()
        approach = T_ee[:3, 2]
        tips = T_ee[:3, 3] + approach * 0.11
        w._create_body([Part("box", (0.3, 0.3, 0.03), make_pose(tips + approach * 0.055, T_ee[:3, :3]))], mass=0.0,
                       rgba=(0.5, 0.5, 0.5, 1))
        T_target = T_ee.copy()
        T_target[:3, 3] += approach * 0.2
        q_target, _, _ = w.solve_ik(T_target)
        w.follow_joints(q_target, 1.0, PANDA_JOINT_LIMITS, 0.8, 0.45, 0.05)  # the HRI profile's fractions
        worst, dq, at_trigger = 0.0, [], None
        for _ in range(int(2.5 / w.dt)):
            fired = w.reflexes
            w.step()
            dq.append(w.follower.dq.copy())
            worst = max(worst, float(np.abs(w.joint_positions() - w.reference_q).max()))
            if w.reflexes > fired and at_trigger is None:
                at_trigger = dq[-1]
    finally:
        runner.close()
    assert w.reflexes > 0
    rated = np.asarray(PANDA_JOINT_LIMITS.acceleration)
    braking = float(np.max(at_trigger**2 / (2 * rated)))
    assert worst <= w.config.reflex_tracking_error_rad + 1.1 * braking + 0.005
    ddq = np.diff(np.array(dq), axis=0) / w.dt
    assert np.all(np.abs(ddq) <= rated * 1.02 + 1e-6)  # the reference brakes lawfully
