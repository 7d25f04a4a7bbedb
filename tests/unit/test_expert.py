"""The expert's plan on a single grasp, without a simulator: it closes only at the grasp, it
approaches along the grasp's line, and its action is a continuous function of the hand pose
(the labels a learner imitates must not jump between nearby states) while it aims for the same
grasp (which of a grasp and its finger-swapped twin is nearer can flip where they tie)."""

from __future__ import annotations

import numpy as np
import pytest

from core.transforms import invert, make_pose, rotation_about_axis, rotation_angle, rotation_from_euler_xyz
from sim_handover.expert import ExpertConfig, ExpertPlanner

# approach direction +x in the world (toward the person), fingers along world y
GRASP = make_pose((0.6, 0.0, 0.3), rotation_about_axis([0, 1, 0], np.pi / 2))
STILL = np.zeros(3)


def plan(T_world_ee: np.ndarray, remaining_steps: int = 30):
    # a fresh planner each time: no grasp chosen before, so the action is a function of the pose
    return ExpertPlanner().plan(T_world_ee, np.eye(4), STILL, GRASP[None], lambda T: True, remaining_steps)


def hand_at(offset_in_grasp, euler=(0.0, 0.0, 0.0)) -> np.ndarray:
    return GRASP @ make_pose(offset_in_grasp, rotation_from_euler_xyz(*euler))


def test_closes_at_the_grasp_and_not_a_centimetre_off():
    assert plan(hand_at((0.0, 0.0, -0.002))).close
    assert not plan(hand_at((0.0, 0.0, -0.01))).close
    assert not plan(hand_at((0.01, 0.0, 0.0))).close


def test_goes_straight_in_on_the_line_and_backs_off_the_line_first():
    on_line = plan(hand_at((0.0, 0.0, -0.06)))
    np.testing.assert_allclose(on_line.delta[:2], 0.0, atol=1e-9)  # hand frame: straight along z
    assert on_line.delta[2] > 0.0
    off_line = plan(hand_at((0.05, 0.0, -0.03)))  # 5 cm beside the grasp: toward the line, not in
    assert off_line.delta[0] < 0.0 and off_line.delta[2] < 0.0


def test_out_of_steps_it_goes_straight_for_the_grasp():
    hand = hand_at((0.05, 0.0, -0.03))
    delta = plan(hand, remaining_steps=1).delta
    to_grasp = (invert(hand) @ GRASP)[:3, 3]
    cos = delta[:3] @ to_grasp / np.linalg.norm(delta[:3]) / np.linalg.norm(to_grasp)
    assert cos > 0.999


def sweep(poses: list[np.ndarray]) -> float:
    """The largest change of the translation action between neighbouring poses of a sweep,
    over the same grasp."""
    actions = [plan(T) for T in poses]
    jumps = [np.linalg.norm(a.delta[:3] - b.delta[:3]) for a, b in zip(actions, actions[1:])
             if not (a.close or b.close) and rotation_angle(a.T_ee_goal[:3, :3].T @ b.T_ee_goal[:3, :3]) < 0.1]
    return max(jumps)


@pytest.mark.parametrize("along", [-0.03, -0.06, -0.1, -0.2])
def test_the_action_is_continuous_across_the_approach_line(along):
    step = 5e-4
    across = sweep([hand_at((x, 0.0, along)) for x in np.arange(0.0, 0.06, step)])
    turned = sweep([hand_at((0.0, 0.0, along), (r, 0.0, 0.0)) for r in np.arange(0.0, 0.6, step * 10)])
    # Lipschitz: the aim point's blend (the full standoff over the tolerances between on the
    # line and the full blend) is the steepest part; a mode switch jumps by centimetres
    c = ExpertConfig()
    per_m = 1.0 + c.standoff_m / ((c.approach_blend - c.on_line) * c.align_tolerance_m)
    per_rad = 1.0 + c.standoff_m / ((c.approach_blend - c.on_line) * c.align_tolerance_rad)
    assert across <= 2 * per_m * step
    assert turned <= 2 * per_rad * step * 10


def test_the_action_is_continuous_along_the_approach_line():
    step = 5e-4
    for lateral in (0.003, 0.02):
        assert sweep([hand_at((lateral, 0.0, z)) for z in np.arange(-0.25, -0.005, step)]) <= 4 * step


def test_nearest_grasps_are_the_candidates_nearest_the_hand_where_the_object_will_be():
    from core.interface import Observation, PrivilegedState
    from core.transforms import point_matching_distances

    # three grasps along the approach line, 1, 5 and 20 cm further on; and one the filter drops
    # (approach against +x: from the person's side)
    grasps = np.stack([GRASP @ make_pose((0, 0, d)) for d in (0.20, 0.01, 0.05)]
                      + [make_pose((0.6, 0.0, 0.3), rotation_about_axis([0, 1, 0], -np.pi / 2))])
    hand = hand_at((0.0, 0.0, -0.1))
    velocity = np.array([0.0, 0.1, 0.0])
    obs = Observation(0.0, 0, 30, hand, np.zeros(7), 0.08, False, [],
                      PrivilegedState(np.eye(4), velocity, grasps, lambda T: True))
    nearest = ExpertPlanner().nearest_grasps(obs, 3)
    assert len(nearest) == 3
    distances = point_matching_distances(hand, nearest)
    assert np.all(np.diff(distances) >= 0)  # nearest first
    # the object moves 0.1 m/s for one policy step: the grasps move with it
    shift = velocity * ExpertConfig().policy_dt_s
    np.testing.assert_allclose(nearest[0][:3, 3], (GRASP @ make_pose((0, 0, 0.01)))[:3, 3] + shift, atol=1e-12)
    assert all(min(point_matching_distances(g, nearest)) > 1e-6 for g in grasps[3:])  # filtered out
    assert len(ExpertPlanner().nearest_grasps(obs, 1)) == 1


def follow(velocity, start_offset=(0.0, 0.0, -0.2), steps: int = 30):
    """The expert on a single grasp of an object moving at a constant ``velocity`` (world), with
    a hand that goes exactly where each action says: the hand's distance to the grasp (where the
    object is now) before every step, and the steps' actions, up to its close."""
    dt = ExpertConfig().policy_dt_s
    expert = ExpertPlanner()
    T_obj, hand = np.eye(4), GRASP @ make_pose(start_offset)
    distances, actions = [], []
    for i in range(steps):
        distances.append(float(np.linalg.norm((invert(T_obj @ GRASP) @ hand)[:3, 3])))
        action = expert.plan(hand, T_obj, velocity, GRASP[None], lambda T: True, 80 - i)
        actions.append(action)
        if action.close:
            break
        hand = hand @ make_pose(action.delta[:3], rotation_from_euler_xyz(*action.delta[3:]))
        T_obj = T_obj.copy()
        T_obj[:3, 3] += np.asarray(velocity) * dt
    return distances, actions


@pytest.mark.parametrize("velocity", [(0.0, 0.3, 0.0), (0.0, -0.3, 0.0), (0.0, 0.0, 0.3), (0.3, 0.0, 0.0),
                                      (-0.3, 0.0, 0.0), (0.0, 0.21, -0.21)])
def test_keeps_up_with_an_object_moving_at_0_3_mps(velocity):
    """Across, along (away from the robot and toward it) or diagonal to the approach: the hand
    follows the object and closes in on its grasp by the capped approach on top, so the distance
    shrinks every step; capping the hand's absolute motion instead, it fell behind by the
    object's 4.5 cm per step minus the 3 cm of the final approach."""
    c = ExpertConfig()
    distances, actions = follow(np.array(velocity))
    assert actions[-1].close, distances
    assert np.all(np.diff(distances) < 0), np.round(distances, 3)
    for a in actions:  # GA-DDPG's action bounds
        assert np.abs(a.delta[:3]).max() <= c.max_translation_m + 1e-9
        assert rotation_angle(rotation_from_euler_xyz(*a.delta[3:])) <= c.max_rotation_rad + 1e-9


def test_following_keeps_the_action_continuous_in_the_object_velocity():
    """The follow term is the object's displacement over the step: a small change of the object's
    velocity changes the action by no more than that change times the step (while the cap on the
    action's largest axis is not reached)."""
    hand = hand_at((0.01, 0.0, -0.05))
    dt = ExpertConfig().policy_dt_s
    v = np.array([0.0, 0.1, 0.0])
    a = ExpertPlanner().plan(hand, np.eye(4), v, GRASP[None], lambda T: True, 30).delta
    b = ExpertPlanner().plan(hand, np.eye(4), v + [0.0, 0.01, 0.0], GRASP[None], lambda T: True, 30).delta
    assert np.linalg.norm(a[:3] - b[:3]) <= 0.01 * dt * 1.5


def test_closes_a_little_early_when_the_object_comes_toward_the_fingers():
    """On the line a centimetre or two behind the grasp: an object moving against the approach
    comes into the fingers while they close, so the expert closes; a still object, not yet."""
    hand = hand_at((0.0, 0.0, -0.02))
    toward = -0.2 * GRASP[:3, 2]  # the object moves against the approach direction at 0.2 m/s
    moving = ExpertPlanner().plan(hand, np.eye(4), toward, GRASP[None], lambda T: True, 30)
    assert moving.close and moving.close_reason == "at_grasp"
    # and it aims where the grasp will be after the step: 3 cm nearer, a centimetre behind the hand
    np.testing.assert_allclose(moving.delta[:3], [0.0, 0.0, -0.01], atol=1e-9)
    assert not plan(hand).close
    assert plan(hand_at((0.0, 0.0, -0.006))).close  # within close_ahead_m of a still grasp
    away = ExpertPlanner().plan(hand, np.eye(4), -toward, GRASP[None], lambda T: True, 30)
    assert not away.close


def test_a_moving_object_is_met_along_its_motion_not_across_it():
    from core.transforms import point_matching_distances

    along = GRASP  # approached along +x
    down = np.array([0.0, 0.0, -1.0])  # both grasps' and the hand's x: the same finger assignment

    def facing(z):
        return np.stack([down, np.cross(z, down), z], axis=1)

    across = make_pose(GRASP[:3, 3], facing(np.array([0.0, 1.0, 0.0])))  # approached along +y
    grasps = np.stack([along, across])
    # the hand behind both, turned 50 degrees from +x toward +y: a little nearer the second
    z = np.array([np.cos(np.deg2rad(50)), np.sin(np.deg2rad(50)), 0.0])
    hand = make_pose(GRASP[:3, 3] - 0.12 * z, facing(z))
    assert np.argmin(point_matching_distances(hand, grasps)) == 1

    def approach_of(velocity):
        return ExpertPlanner().choose_grasp(hand, np.eye(4), grasps, lambda T: True, velocity)[:3, 2]

    np.testing.assert_allclose(approach_of(STILL), across[:3, 2], atol=1e-9)  # still: the nearer one
    # the object comes toward the robot at 0.3 m/s, along the first grasp's approach line
    np.testing.assert_allclose(approach_of(np.array([-0.3, 0.0, 0.0])), along[:3, 2], atol=1e-9)
