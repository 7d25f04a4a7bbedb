"""The grasp executive's phases, from proprioception alone (policy/executive.py)."""

from __future__ import annotations

import numpy as np

from core.interface import Action
from policy.executive import ExecutiveConfig, GraspExecutive, RobotSnapshot

DT = 0.15
GOAL = (0.1, 0.0, 0.6)


def snapshot(t: float, width: float = 0.08, speed: float = 0.0, position=(0.5, 0.0, 0.3)) -> RobotSnapshot:
    T = np.eye(4)
    T[:3, 3] = position
    return RobotSnapshot(t, T, width, speed)


def closing_executive() -> GraspExecutive:
    ex = GraspExecutive(ExecutiveConfig(), DT, GOAL)
    command = ex.step(snapshot(0.0), lambda: Action(np.zeros(6), close=True))
    assert ex.phase == "closing" and command.gripper_closed
    return ex


def test_policy_moves_the_hand_while_approaching():
    ex = GraspExecutive(ExecutiveConfig(), DT, GOAL)
    command = ex.step(snapshot(0.0), lambda: Action(np.array([0.01, 0, 0, 0, 0, 0])))
    assert ex.phase == "approach" and not command.gripper_closed
    np.testing.assert_allclose(command.T_world_ee[:3, 3], [0.51, 0.0, 0.3])
    assert command.duration_s == DT


def test_closing_on_an_object_carries_it_to_the_goal():
    ex = closing_executive()
    asked = []
    # fingers still moving: keep closing, the policy may still nudge the hand (limited)
    command = ex.step(snapshot(0.15, width=0.03, speed=0.1), lambda: asked.append(1) or Action(np.array([0.05, 0, 0, 0, 0, 0])))
    assert ex.phase == "closing" and asked
    assert np.linalg.norm(command.T_world_ee[:3, 3] - [0.5, 0, 0.3]) <= ExecutiveConfig().closing_track_m + 1e-9
    # fingers stopped on something 3 cm wide: retreat toward the goal, without asking the policy
    command = ex.step(snapshot(0.45, width=0.03, speed=0.0), lambda: (_ for _ in ()).throw(AssertionError("asked")))
    assert ex.phase == "retreat" and command.gripper_closed
    step = command.T_world_ee[:3, 3] - np.array([0.5, 0, 0.3])
    assert np.isclose(np.linalg.norm(step), ExecutiveConfig().retreat_speed_mps * DT)
    assert step @ (np.array(GOAL) - [0.5, 0, 0.3]) > 0


def test_an_empty_grasp_reopens_backs_off_and_hands_back_to_the_policy():
    ex = closing_executive()
    command = ex.step(snapshot(0.45, width=0.0005, speed=0.0), lambda: Action(np.zeros(6)))
    assert ex.phase == "reopening" and not command.gripper_closed
    # backs off along the approach axis (hand z) over two policy steps
    np.testing.assert_allclose(command.T_world_ee[:3, 3], [0.5, 0, 0.3 - ExecutiveConfig().back_off_m])
    assert command.duration_s == 2 * DT
    command = ex.step(snapshot(0.6), lambda: (_ for _ in ()).throw(AssertionError("asked")))
    assert ex.phase == "reopening" and command.T_world_ee is None  # the back-off goes on
    ex.step(snapshot(0.75), lambda: Action(np.zeros(6)))
    assert ex.phase == "approach"


def test_losing_the_object_while_carrying_reopens():
    ex = closing_executive()
    ex.step(snapshot(0.45, width=0.03), lambda: Action(np.zeros(6)))
    assert ex.phase == "retreat"
    ex.step(snapshot(0.6, width=0.001), lambda: Action(np.zeros(6)))
    assert ex.phase == "reopening"


def test_closing_gives_up_waiting_after_max_close():
    ex = closing_executive()
    ex.step(snapshot(0.6, width=0.03, speed=0.2), lambda: Action(np.zeros(6)))
    assert ex.phase == "closing"
    ex.step(snapshot(ExecutiveConfig().max_close_s, width=0.03, speed=0.2), lambda: Action(np.zeros(6)))
    assert ex.phase == "retreat"


def test_policy_stage_config_defaults_are_the_trial_defaults():
    from policy.executive import PolicyStageConfig
    from sim_handover.trial.runner import TrialConfig

    assert TrialConfig().policy_stage() == PolicyStageConfig()
    assert PolicyStageConfig().horizon_steps == 87  # 13 s of 0.15 s steps, the last one partial
