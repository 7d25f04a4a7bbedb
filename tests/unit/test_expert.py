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
