"""The live pipeline: policy and safety steps on messages, and whole trials through real node
processes over Zenoh on loopback (app/runtime/realtime.py), against the same trials in lock-step."""

from __future__ import annotations

import dataclasses
import functools
import uuid
from pathlib import Path

import numpy as np
import pytest

from app.nodes.policy_node import PolicyStage, gate_threshold_of, policy_step
from app.nodes.sim_node import SimNode
from app.policies import gate_config, make_policy
from app.runtime.messages import Array, Codec, EStop, Header, PerceptionTrack, RobotState, topics
from app.runtime.realtime import live_pipeline, run_realtime_trials
from policy.grasp_score import GraspScorer
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner

HOME_T = np.array([[0.0, 0.0, 1.0, 0.3], [0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.5], [0, 0, 0, 1.0]])


def robot_state(seq: int, uid: str, t: float) -> RobotState:
    return RobotState(header=Header(source="test", seq=seq, capture_time_s=1000.0 + t),
                      joint_positions_rad=(0.0, -0.4, 0.0, -2.6, 0.0, 3.1, 0.785), finger_width_m=0.08,
                      T_world_ee=Array.from_numpy(HOME_T), trial_uid=uid, trial_time_s=t)


def box_track(uid: str, t: float) -> PerceptionTrack:
    rng = np.random.default_rng(0)
    points = (np.array([0.6, 0.0, 0.3]) + rng.uniform(-0.03, 0.03, (1024, 3))).astype(np.float32)
    return PerceptionTrack(header=Header(source="test", seq=0, capture_time_s=1000.0 + t),
                           object_points_m=Array.from_numpy(points),
                           hand_points_m=Array.from_numpy(np.zeros((0, 3), np.float32)),
                           position_m=(0.6, 0.0, 0.3), velocity_mps=(0.0, 0.0, 0.0),
                           covariance=Array.from_numpy(np.eye(6) * 1e-4), status="tracking", trial_uid=uid)


def test_policy_step_answers_a_state_with_an_action_of_its_trial():
    stage = PolicyStage(functools.partial(make_policy, "servo"))
    action = policy_step(stage, robot_state(7, "a-0", 0.3), box_track("a-0", 0.28), seq=0)
    assert action.trial_uid == "a-0" and action.state_seq == 7 and action.phase == "approach"
    assert action.move and np.any(action.delta_pose)  # the servo heads for the box
    assert action.grasp_score is None  # the plain servo has no grasp score
    assert action.header.capture_time_s == pytest.approx(1000.28)  # the camera frame behind the decision
    # a track of another trial is not used: nothing to act on yet
    idle = policy_step(stage, robot_state(8, "a-1", 0.0), box_track("a-0", 0.3), seq=1)
    assert stage.trial_uid == "a-1" and not idle.move


def test_the_learned_policy_acts_on_the_perception_node_track(tmp_path):
    import torch

    from core.config import load_config
    from policy.gaddpg import build_actor, save_policy
    from policy.training.config import TrainConfig

    config = load_config(TrainConfig, Path(__file__).resolve().parents[2] / "configs" / "train" / "smoke.toml").policy
    torch.manual_seed(0)
    save_policy(tmp_path / "policy.pt", build_actor(config).eval(), config)
    stage = PolicyStage(functools.partial(make_policy, str(tmp_path / "policy.pt")))
    assert not policy_step(stage, robot_state(1, "l-0", 0.0), None, seq=0).move  # no track yet: hold
    action = policy_step(stage, robot_state(2, "l-0", 0.15), box_track("l-0", 0.12), seq=1)
    assert action.move and action.T_ee_goal is not None  # the actor's delta and its grasp goal
    assert action.header.capture_time_s == pytest.approx(1000.12)


STATIC = [TrialKey("mug", "left", 0, 0), TrialKey("remote", "right", 0, 0)]


@pytest.mark.slow
def test_realtime_trials_agree_with_lockstep_in_outcome_on_static_settings():
    lockstep = [TrialRunner(k, make_policy("expert")).run() for k in STATIC]
    realtime, stats = run_realtime_trials(STATIC, "expert", functools.partial(make_policy, "expert"))
    assert [r.outcome for r in realtime] == [r.outcome for r in lockstep]
    assert [r.grasp_attempts for r in lockstep] == [1, 1]
    for live, stepped in zip(realtime, lockstep):
        # each trial starts with the gripper open, whatever the last ended with: its first close
        # comes at the grasp, not with the first command. In wall-clock time a late frame can make
        # a close miss and retry, so the count may be higher than in lock-step, but every attempt is a close in the record
        closes = [e["t_s"] for e in live.events if e["kind"] == "grasp_close"]
        first_stepped = next(e["t_s"] for e in stepped.events if e["kind"] == "grasp_close")
        assert len(closes) == live.grasp_attempts >= 1 and closes[0] > 0.5 * first_stepped
    # everything the robot did came through the safety node
    assert len(stats["latency_s"]["command"]) >= sum(r.sim_time_s for r in realtime) / 0.15 * 0.8
    for r in realtime:
        # in wall-clock time a scheduling hiccup on a loaded machine can trip a stale-input
        # watchdog without changing the outcome: a stop is allowed,
        # but every one is in the trial's record, and none is the arm's collision reflex
        stops = [e for e in r.events if e["kind"] == "protective_stop"]
        assert r.grasp_attempts >= 1 and r.protective_stops == len(stops)
        assert not [e for e in stops if e.get("reason") == "collision_reflex"]


@pytest.mark.slow
def test_servo_runs_through_the_policy_node():
    key = TrialKey("mug", "middle", 0, 0)
    [result], stats = run_realtime_trials([key], "servo", functools.partial(make_policy, "servo"))
    assert result.outcome in ("success", "drop", "timeout", "hand_contact")
    assert len(stats["latency_s"]["action"]) > 5  # actions from the policy node process
    assert len(stats["latency_s"]["track"]) > 10  # tracks from the perception node process
    assert result.grasp_attempts >= 1


@pytest.mark.slow
def test_estop_mid_approach_stops_the_robot_until_the_trial_ends():
    key = TrialKey("plate", "middle", 0, 0)
    short = dataclasses.replace(TrialConfig().judge, timeout_s=8.0)
    with live_pipeline("expert") as (session, namespace):
        sim = SimNode(session, namespace, TrialConfig(judge=short), policy_name="expert", session_uid=uuid.uuid4().hex[:8],
                      privileged_policy=functools.partial(make_policy, "expert"))
        estop = session.declare_publisher(topics.key(namespace, topics.CONTROL_ESTOP))
        positions, pressed = [], []

        def press_once_moving(runner):
            # press once the hand has travelled 2 cm (by time, a loaded machine may not have moved
            # yet), or 4 s in: on a slow machine the stale-perception watchdog may still hold it
            positions.append((runner.time_s, runner.robot_reading().T_world_ee[:3, 3].copy()))
            moved = np.linalg.norm(positions[-1][1] - positions[0][1]) > 0.02
            if not pressed and (moved or runner.time_s > 4.0):
                pressed.append((runner.time_s, moved))
                estop.put(Codec().encode(EStop(header=Header(source="test", seq=0, capture_time_s=0.0),
                                               engaged=True, reason="test")))

        try:
            result = sim.run_trial(key, on_step=press_once_moving)
        finally:
            estop.undeclare()
            sim.close()
    assert result.outcome == "timeout" and result.grasp_attempts == 0
    # still from 0.5 s after the press (the hold settles within that)
    assert pressed
    t_press, moving = pressed[0]
    # a press while moving starts a protective stop that is never lifted (a loaded machine may add
    # an earlier, lifted stop for stale perception: counted, and not the one tested here); a press
    # while the watchdog's stop still holds keeps that one (no new stop: it is never lifted)
    stops = [e["t_s"] for e in result.events if e["kind"] == "protective_stop"]
    assert len(stops) == result.protective_stops >= 1
    assert stops[-1] <= t_press + 0.3 and (t_press <= stops[-1] or not moving)
    after = [p for t, p in positions if t > t_press + 0.5]
    assert len(after) > 5
    assert max(np.linalg.norm(p - after[0]) for p in after) < 0.005


def test_a_gated_policy_publishes_its_grasp_score():
    stage = PolicyStage(functools.partial(make_policy, "servo+gate"))
    action = policy_step(stage, robot_state(3, "g-0", 0.3), box_track("g-0", 0.28), seq=0)
    assert action.grasp_score is not None and 0.0 <= action.grasp_score <= 1.0
    # the line the dashboard draws is the gate's own: the servo's at the evaluator's threshold
    assert action.grasp_threshold == GraspScorer.from_checkpoint().threshold
    assert gate_threshold_of(make_policy("gaddpg+gate")) == gate_config("gaddpg+gate").threshold != action.grasp_threshold


def test_a_policy_without_a_gate_gets_its_score_shown_and_acts_as_without_it():
    shown = PolicyStage(functools.partial(make_policy, "servo"), display_scorer=GraspScorer.from_checkpoint())
    plain = PolicyStage(functools.partial(make_policy, "servo"))
    for seq, t in enumerate((0.3, 0.45, 0.6)):
        with_score = policy_step(shown, robot_state(seq, "d-0", t), box_track("d-0", t - 0.02), seq=seq)
        without = policy_step(plain, robot_state(seq, "d-0", t), box_track("d-0", t - 0.02), seq=seq)
        assert with_score.grasp_score is not None and 0.0 <= with_score.grasp_score <= 1.0
        assert with_score.grasp_threshold is None and without.grasp_score is None
        assert with_score.delta_pose == without.delta_pose and with_score.close == without.close
    # a step within a policy period of the last score (a bench steps on every frame): none
    assert policy_step(shown, robot_state(3, "d-0", 0.65), box_track("d-0", 0.63), seq=3).grasp_score is None
    assert policy_step(shown, robot_state(4, "d-0", 0.75), box_track("d-0", 0.73), seq=4).grasp_score is not None
    assert policy_step(shown, robot_state(9, "d-1", 0.0), None, seq=9).grasp_score is None  # no track: no score
