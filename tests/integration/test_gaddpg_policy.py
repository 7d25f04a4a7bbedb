"""The learned policy at inference: its close rules, its step budget, checkpoints, a whole trial."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from app.policies import make_policy, perception_of
from app.runtime.graph import pipeline_specs
from core.config import load_config
from core.errors import PolicyError
from core.interface import Observation
from core.outcomes import OUTCOMES
from core.transforms import make_pose, transform_points
from perception.pipeline import PerceptionConfig, Track
from policy.cage import CAGE_MAX, CAGE_MIN
from policy.features import FeatureConfig, aggregated_object_points, policy_input
from policy.gaddpg import AttemptBudget, GADDPGPolicy, Observed, build_actor, save_policy
from policy.perceive import PerceptionFeed
from policy.training.config import TrainConfig
from sim_handover.judge import JudgeConfig
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner

TINY = Path(__file__).resolve().parents[2] / "configs" / "train" / "smoke.toml"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    config = load_config(TrainConfig, TINY).policy
    torch.manual_seed(3)
    path = tmp_path_factory.mktemp("ckpt") / "policy.pt"
    save_policy(path, build_actor(config).eval(), config)
    return path


def _observation(gripper_closed=False, remaining_steps=80) -> Observation:
    return Observation(time_s=1.0, step=5, remaining_steps=remaining_steps, T_world_ee=make_pose((0.4, 0.0, 0.4)),
                       joint_positions=np.zeros(7), finger_width_m=0.08, gripper_closed=gripper_closed, frames=[],
                       privileged=None)


def _track(t: float, position, points, status="tracking") -> Track:
    position = np.asarray(position, dtype=float)
    return Track(t, status, position, np.zeros(3), np.eye(6), np.asarray(points, np.float32),
                 np.zeros((0, 3), np.float32), position)


def _seen(policy: GADDPGPolicy, object_points: np.ndarray, obs: Observation, remaining: int) -> Observed:
    track = _track(0.0, object_points.mean(0), object_points)
    x = policy_input(track.object_points, obs.T_world_ee, remaining, policy.config.features, np.random.default_rng(0))
    return Observed(track, remaining, x, track.object_points)


def test_the_live_perception_node_perceives_as_the_checkpoint_was_trained_to(tmp_path):
    config = load_config(TrainConfig, TINY).policy
    cloud = dataclasses.replace(config.perception.cloud, min_object_points=3)
    config = dataclasses.replace(config, perception=dataclasses.replace(config.perception, cloud=cloud))
    path = tmp_path / "few_points.pt"
    save_policy(path, build_actor(config).eval(), config)
    assert perception_of(str(path)) == config.perception != PerceptionConfig()
    assert perception_of("servo") == perception_of("expert") == PerceptionConfig()
    perception = next(s for s in pipeline_specs(str(path), "tcp/127.0.0.1:7447", "ns") if s.name == "perception")
    assert perception.argv[-2:] == ("--policy", str(path))


def test_close_rules_and_action_bounds(checkpoint):
    policy = GADDPGPolicy.from_checkpoint(checkpoint, torch.device("cpu"))
    obs = _observation()
    rng = np.random.default_rng(0)
    far = transform_points(obs.T_world_ee, rng.uniform(-0.02, 0.02, (1024, 3)) + [0, 0, 0.3])
    caged = transform_points(obs.T_world_ee, rng.uniform(CAGE_MIN + 1e-3, CAGE_MAX - 1e-3, (1024, 3)))
    goal_far = make_pose((0.0, 0.0, 0.2))
    huge = np.array([1.0, -1.0, 1.0, 2.0, -2.0, 2.0])
    moving = policy.decide(_seen(policy, far, obs, 10), obs, huge, goal_far)
    bound = policy.config.network.bounds
    assert not moving.close and np.allclose(np.abs(moving.delta), [bound.translation_m] * 3 + [bound.rotation_rad] * 3)
    assert moving.close_reason is None
    spent = policy.decide(_seen(policy, far, obs, 0), obs, huge, goal_far)
    assert spent.close and spent.close_reason == "budget"
    cage = policy.decide(_seen(policy, caged, obs, 10), obs, huge, goal_far)
    assert cage.close and cage.close_reason == "cage"
    # at the predicted grasp with fewer points between the fingers than the cage test needs
    some = far.copy()
    n_at_goal = policy.config.cage_points_at_goal
    assert n_at_goal < policy.config.cage_points
    some[:n_at_goal] = caged[:n_at_goal]
    at_goal = policy.decide(_seen(policy, some, obs, 10), obs, huge, make_pose((0.0, 0.0, 0.001)))
    assert at_goal.close and at_goal.close_reason == "at_goal"
    closing = policy.decide(_seen(policy, far, obs, 10), _observation(gripper_closed=True), huge, goal_far)
    assert not closing.close and closing.delta[2] == pytest.approx(bound.translation_m)  # follows the goal


def test_out_of_budget_far_from_the_object_a_new_attempt_starts_instead_of_a_close(checkpoint):
    policy = GADDPGPolicy.from_checkpoint(checkpoint, torch.device("cpu"))
    policy.config = dataclasses.replace(policy.config, cage_points_at_budget_end=3)
    obs = _observation()
    rng = np.random.default_rng(0)
    far = transform_points(obs.T_world_ee, rng.uniform(-0.02, 0.02, (1024, 3)) + [0, 0, 0.3])
    few = far.copy()
    few[:3] = transform_points(obs.T_world_ee, np.full((3, 3), (CAGE_MIN + CAGE_MAX) / 2))  # 3 caged
    goal_far = make_pose((0.0, 0.0, 0.2))
    for _ in range(5):
        policy.observer.budget.tick(obs)
    went_on = policy.decide(_seen(policy, far, obs, 0), obs, np.full(6, 0.01), goal_far)
    assert not went_on.close and policy.observer.budget.steps == 0  # the budget starts over
    assert policy.decide(_seen(policy, few, obs, 0), obs, np.zeros(6), goal_far).close  # enough caged
    last_step = _observation(remaining_steps=0)
    assert policy.decide(_seen(policy, far, last_step, 0), last_step, np.zeros(6), goal_far).close  # trial's end


def test_final_approach_steps_to_the_predicted_grasp_before_a_cage_close(checkpoint):
    policy = GADDPGPolicy.from_checkpoint(checkpoint, torch.device("cpu"))
    policy.config = dataclasses.replace(policy.config, final_approach_steps=2)
    obs = _observation()
    rng = np.random.default_rng(0)
    caged = transform_points(obs.T_world_ee, rng.uniform(CAGE_MIN + 1e-3, CAGE_MAX - 1e-3, (1024, 3)))
    ahead = make_pose((0.0, 0.0, 0.02))  # the predicted grasp 2 cm further along the approach
    actor_delta = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
    for _ in range(2):
        step = policy.decide(_seen(policy, caged, obs, 10), obs, actor_delta, ahead)
        assert not step.close and step.delta[:3] == pytest.approx([0.0, 0.0, 0.02])  # toward the goal, not the actor
    assert policy.decide(_seen(policy, caged, obs, 10), obs, actor_delta, ahead).close  # the steps are spent
    # at the predicted grasp the close is at once; the gripper reopening starts the next attempt's count
    policy.observer.budget.tick(_observation(gripper_closed=True))
    policy.observer.budget.tick(obs)
    assert policy.decide(_seen(policy, caged, obs, 10), obs, actor_delta, make_pose((0.0, 0.0, 0.005))).close
    assert not policy.decide(_seen(policy, caged, obs, 10), obs, actor_delta, ahead).close
    last_step = _observation(remaining_steps=1)
    assert policy.decide(_seen(policy, caged, last_step, 10), last_step, actor_delta, ahead).close  # trial's end


class _ScriptedGate:
    """A grasp-score gate that closes when told to, and records what the policy handed it."""

    def __init__(self, close: bool):
        self.close, self.calls = close, []

    def reset(self, seed: int) -> None:
        self.calls.clear()

    def decide(self, track, T_world_ee, cage, remaining_steps):
        from policy.grasp_gate import GateDecision

        self.calls.append((cage, remaining_steps))
        return GateDecision(self.close, "score" if self.close else "", 0, 0.9 if self.close else 0.1)


def test_with_a_gate_the_gate_decides_and_the_close_rules_are_its_cage_fallback(checkpoint):
    obs = _observation()
    rng = np.random.default_rng(0)
    caged = transform_points(obs.T_world_ee, rng.uniform(CAGE_MIN + 1e-3, CAGE_MAX - 1e-3, (1024, 3)))
    far = transform_points(obs.T_world_ee, rng.uniform(-0.02, 0.02, (1024, 3)) + [0, 0, 0.3])
    goal = make_pose((0.0, 0.0, 0.2))
    holding = GADDPGPolicy.from_checkpoint(checkpoint, torch.device("cpu"), close_gate=_ScriptedGate(False))
    assert holding.name == "gaddpg+gate"
    held = holding.decide(_seen(holding, caged, obs, 10), obs, np.zeros(6), goal)
    assert not held.close and held.grasp_score == pytest.approx(0.1)  # caged, but the gate says no
    assert holding.close_gate.calls == [(True, obs.remaining_steps)]  # ... and it was told of the cage
    spent = holding.decide(_seen(holding, far, obs, 0), obs, np.zeros(6), goal)
    assert spent.close and spent.close_reason == "budget"  # the step budget still closes
    closing = GADDPGPolicy.from_checkpoint(checkpoint, torch.device("cpu"), close_gate=_ScriptedGate(True))
    shut = closing.decide(_seen(closing, far, obs, 10), obs, np.zeros(6), goal)
    assert shut.close and shut.grasp_score == pytest.approx(0.9) and closing.close_gate.calls == [(False, 80)]
    assert shut.close_reason == "score"


def test_attempt_budget_restarts_when_the_gripper_reopens():
    budget = AttemptBudget(horizon_steps=3)
    remaining = [budget.tick(_observation()) for _ in range(4)]
    assert remaining == [3, 2, 1, 0]
    assert budget.tick(_observation(gripper_closed=True)) == 0
    assert budget.tick(_observation()) == 3  # a new attempt
    assert budget.tick(_observation(remaining_steps=1)) == 1  # never past the trial's own end


def test_aggregated_points_follow_the_track_and_weigh_each_frame_alike():
    old = _track(0.0, (0.5, 0.0, 0.3), np.full((1024, 3), (0.5, 0.0, 0.3)))
    new = _track(0.1, (0.5, 0.02, 0.3), np.full((1024, 3), (0.5, 0.03, 0.3)))
    assert aggregated_object_points([new], 1024, np.random.default_rng(0)) is new.object_points
    points = aggregated_object_points([old, new], 1024, np.random.default_rng(0))
    assert points.shape == (1024, 3) and points.dtype == np.float32
    # the old frame's points moved by the track's 2 cm, the new frame's where they were seen
    moved, seen = np.isclose(points[:, 1], 0.02), np.isclose(points[:, 1], 0.03)
    assert np.all(moved | seen) and 400 < moved.sum() < 624


def test_the_feed_keeps_the_last_actable_tracks():
    feed = PerceptionFeed(history_frames=2)
    feed.observe(_track(0.0, (0.5, 0, 0.3), np.zeros((0, 3)), status="predicting"))  # no points: not kept
    for t in (0.1, 0.2, 0.3):
        feed.observe(_track(t, (0.5, 0, 0.3), np.zeros((1024, 3))))
    feed.observe(_track(0.4, (0.5, 0, 0.3), np.zeros((1024, 3)), status="lost"))
    assert [track.capture_time for track in feed.history] == [0.2, 0.3]
    assert feed.update([]) is None  # the latest track is lost: nothing to act on
    feed.reset(0)
    assert not feed.history and feed.update([]) is None


def test_an_aggregating_policy_acts_on_its_recent_frames(checkpoint):
    policy = GADDPGPolicy.from_checkpoint(checkpoint, torch.device("cpu"))
    config = dataclasses.replace(policy.config, features=dataclasses.replace(policy.config.features, aggregate_frames=3))
    aggregating = GADDPGPolicy(policy.actor, config, torch.device("cpu"))
    aggregating.reset(0)
    rng = np.random.default_rng(0)
    for i in range(4):  # the object sweeps 1 cm per frame in y; frame i shows the slice x + 2i cm of it
        centre = np.array([0.6, 0.01 * i, 0.3])
        offsets = rng.uniform(-0.005, 0.005, (1024, 3)) + [0.02 * i, 0, 0]
        aggregating.observe_track(_track(0.1 * i, centre, centre + offsets))
    seen = aggregating.observer.observe(_observation())
    n = config.features.n_object_points
    assert seen.object_points.shape == (n, 3)
    # frames 1-3, each moved to frame 3's position: three slices side by side, one sweep position
    slices = np.round((seen.object_points[:, 0] - 0.6) / 0.02).astype(int)
    assert set(slices) == {1, 2, 3} and min(np.bincount(slices)[1:]) > n / 5
    assert np.allclose(seen.object_points[:, 1], 0.03, atol=0.0051)
    with pytest.raises(ValueError, match="aggregate_frames"):
        FeatureConfig(aggregate_frames=0)


def test_a_checkpoint_reloads_to_identical_actions(checkpoint):
    a = GADDPGPolicy.from_checkpoint(checkpoint, torch.device("cpu"))
    b = make_policy(str(checkpoint))
    obs = _observation()
    points = transform_points(obs.T_world_ee, np.random.default_rng(1).uniform(-0.03, 0.03, (1024, 3)) + [0, 0, 0.2])
    x = _seen(a, points, obs, 7).input
    (delta_a, goal_a), (delta_b, goal_b) = a.predict(x), b.predict(x)
    np.testing.assert_array_equal(delta_a, delta_b)
    np.testing.assert_array_equal(goal_a, goal_b)
    with pytest.raises(PolicyError, match="no such gaddpg checkpoint"):
        make_policy(str(checkpoint.with_name("missing.pt")))


def test_gaddpg_runs_a_trial_from_a_checkpoint_on_perception_only(checkpoint):
    policy = GADDPGPolicy.from_checkpoint(checkpoint, torch.device("cpu"))
    config = TrialConfig(judge=dataclasses.replace(JudgeConfig(), timeout_s=3.0))
    runner = TrialRunner(TrialKey("medicine_box", "middle", 0, 0), policy, config)
    full_observation = runner.observation
    actions = []

    def without_truth():  # the learned policy must manage without the simulator's privileged state
        obs = full_observation()
        obs.privileged = None
        return obs

    def recording_act(obs, act=policy.act):
        action = act(obs)
        actions.append(action)
        return action

    runner.observation = without_truth
    policy.act = recording_act
    result = runner.run()
    assert result.outcome in OUTCOMES and result.outcome != "error"
    acted = [a for a in actions if a.T_ee_goal is not None]
    assert len(acted) > 5  # perception tracked the object and the actor drove the arm
    bound = policy.config.network.bounds.scale().numpy()
    assert all(np.all(np.abs(a.delta) <= bound + 1e-9) for a in actions)
    assert all(np.allclose(a.T_ee_goal[:3, :3] @ a.T_ee_goal[:3, :3].T, np.eye(3), atol=1e-6) for a in acted)


@pytest.mark.slow
def test_parallel_trials_of_a_learned_policy_finish(checkpoint, tmp_path):
    """The command loads the policy before the batch (to fail early); its trial workers must
    not inherit that process's torch thread pools (forked, they hung on their locks)."""
    import json
    import subprocess
    import sys

    out = tmp_path / "trials.json"
    done = subprocess.run([sys.executable, "-m", "app.cli.main", "trials", "--policy", str(checkpoint), "--objects", "mug",
                           "--settings", "middle,left", "--workers", "2", "--no-progress", "--out", str(out)],
                          cwd=Path(__file__).resolve().parents[2], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    trials = json.loads(out.read_text())["trials"]
    assert len(trials) == 2 and all(t["outcome"] in OUTCOMES and t["outcome"] != "error" for t in trials)


@pytest.mark.slow
def test_the_gate_comparison_runs_in_worker_processes_after_the_parent_loaded_torch(checkpoint):
    """`handover gate-trials --workers 2` loads the policy in the parent first (to fail early);
    with forked workers the children hung on the torch thread pools' inherited locks."""
    from policy.training.grasp_score_train import compare_gate
    from sim_handover.trial.lockstep import LockstepSafety

    make_policy(str(checkpoint))  # the parent loads the policy first, as the CLI does
    torch.ones(64, 64) @ torch.ones(64, 64)  # ... and its torch thread pools are up
    config = TrialConfig(judge=dataclasses.replace(JudgeConfig(), timeout_s=1.0))
    keys = [TrialKey("medicine_box", "middle", r, 0) for r in range(2)]
    doc = compare_gate(keys, (str(checkpoint),), make_policy, LockstepSafety, config=config, workers=2, progress=False)
    report = doc["policies"][str(checkpoint)]
    assert report["n"] == 2
    assert sum(report["failure_rates"].values()) + report["success_rate"] == pytest.approx(1.0)
    assert sum(report["first_close_reasons"].values()) == 2
