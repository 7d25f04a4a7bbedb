"""Grasp-score gate: simulator labels, the evaluator network, its training, the gate's logic."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from core.transforms import invert, make_pose
from policy.features import FeatureConfig
from policy.grasp_gate import CloseGate, GateConfig, GateDecision, ScoreGate
from policy.grasp_score import (
    GraspScoreNet,
    GraspScorer,
    ScoreNetConfig,
    TrainScoreConfig,
    bce_loss,
    choose_threshold,
    operating_points,
    precision_recall,
    roc_auc,
    train_network,
)
from policy.training.grasp_data import GraspDataConfig, SampleSpec, generate_sample, split_objects
from policy.training.grasp_score_train import arrival_to_close_s, first_close_counts
from sim_handover.expert import ExpertPlanner
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner

# ------------------------------------------------------------------ labels from the simulator


def _sample(T_world_ee_for):
    """One sample on the medicine box in the middle setting with the pose ``T_world_ee_for(runner)``."""
    key = TrialKey("medicine_box", "middle", 0, 3)
    probe = TrialRunner(key, None, TrialConfig(), camera_on=False)
    try:
        T_world_obj = probe.world.T_world_obj()  # a static setting: the pose the sample starts from
        T_obj_ee = invert(T_world_obj) @ T_world_ee_for(probe)
    finally:
        probe.world.close()
    return generate_sample(SampleSpec(key, "near"), TrialConfig(), GraspDataConfig(), T_obj_ee=T_obj_ee)


def test_a_feasible_grasp_on_a_box_is_labelled_a_success_by_the_simulator():
    def expert_grasp(runner):
        w = runner.world
        return ExpertPlanner().choose_grasp(w.T_world_ee(), w.T_world_obj(), runner.grasps_obj, runner._reachable)

    sample = _sample(expert_grasp)
    assert sample["status"] == "ok"
    assert sample["outcome"] == "success" and sample["label"] == 1
    n = GraspDataConfig().features.n_points
    assert sample["points"].shape == (n, 3) and sample["labels"].shape == (n,)
    # the features are the object seen from the closing pose: points between the fingers
    between = np.all(np.abs(sample["points"][sample["labels"] == 0] - [0, 0, 0.094]) < [0.03, 0.05, 0.03], axis=1)
    assert between.sum() > 25


def test_a_pose_far_from_the_object_is_labelled_a_failure():
    def home(runner):  # where the arm starts, well short of the object
        return runner.world.T_world_ee()

    sample = _sample(home)
    assert sample["status"] == "ok"
    assert sample["label"] == 0 and sample["outcome"] == "empty"
    assert np.linalg.norm(sample["points"][sample["labels"] == 0].mean(0) - [0, 0, 0.094]) > 0.15


def test_splits_hold_out_their_objects():
    train_lib, train_pool = split_objects("train", 20, 0)
    for split in ("val", "test"):
        lib, pool = split_objects(split, 20, 0)
        assert not set(lib) & set(train_lib) and not set(pool) & set(train_pool)
    assert not set(split_objects("val", 20, 0)[1]) & set(split_objects("test", 20, 0)[1])
    with pytest.raises(ValueError, match="split"):
        split_objects("holdout", 1, 0)


# ------------------------------------------------------------------ network and training


def test_network_gives_one_logit_per_cloud_and_gradients_reach_every_weight():
    net = GraspScoreNet(ScoreNetConfig())
    points = torch.randn(5, 300, 3) * 0.05
    labels = (torch.rand(5, 300) < 0.1).float()
    logits = net(points, labels)
    assert logits.shape == (5,)
    p = torch.sigmoid(logits)
    assert torch.all((p >= 0) & (p <= 1))
    bce_loss(net, points, labels, torch.tensor([1.0, 0, 1, 0, 1])).backward()
    assert all(w.grad is not None and w.grad.abs().sum() > 0 for w in net.parameters())
    with pytest.raises(ValueError, match="points"):
        net(points[0], labels[0])


def _caged_clouds(n: int, rng: np.random.Generator) -> dict:
    """Synthetic task: label 1 when the cloud sits between the fingers (near z = 0.094)."""
    label = rng.random(n) < 0.5
    centre = np.where(label[:, None], [0, 0, 0.094], [0, 0, 0.25]) + rng.normal(0, 0.01, (n, 3))
    points = (centre[:, None, :] + rng.normal(0, 0.02, (n, 64, 3))).astype(np.float32)
    return {"points": points, "point_labels": np.zeros((n, 64), np.uint8), "label": label.astype(np.uint8)}


def test_a_short_training_run_lowers_the_loss_and_separates_the_classes():
    rng = np.random.default_rng(0)
    train, val = _caged_clouds(128, rng), _caged_clouds(64, rng)
    net, rows = train_network(train, val, TrainScoreConfig(epochs=6, batch_size=32, network=ScoreNetConfig((16, 32), (16,))))
    assert rows[-1]["train_loss"] < rows[0]["train_loss"]
    assert max(r["val_auc"] for r in rows) > 0.9


def test_roc_auc_threshold_and_precision_recall():
    scores = np.array([0.9, 0.8, 0.7, 0.3, 0.2])
    targets = np.array([1, 1, 0, 1, 0])
    assert roc_auc(scores, targets) == pytest.approx(5 / 6)  # 5 of the 6 positive-negative pairs in order
    assert roc_auc(scores, np.ones(5, int)) is None
    assert precision_recall(scores, targets, 0.75) == (1.0, pytest.approx(2 / 3))
    assert choose_threshold(scores, targets, beta=0.5) == pytest.approx(0.8)


def test_operating_points_count_the_closes_each_threshold_would_make():
    scores = np.array([0.95, 0.7, 0.6, 0.2])
    targets = np.array([1, 0, 1, 0])
    low, high, none = operating_points(scores, targets, [0.5, 0.9, 0.99])
    assert (low["closes"], low["precision"], low["recall"]) == (3, pytest.approx(2 / 3), 1.0)
    assert (high["closes"], high["precision"], high["recall"]) == (1, 1.0, 0.5)
    assert (none["closes"], none["precision"], none["recall"]) == (0, None, 0.0)


def test_grasp_score_eval_reports_the_shipped_evaluator_at_its_own_and_the_gates_thresholds(tmp_path, capsys):
    import json

    from app.cli.train import grasp_score_eval
    from app.policies import gate_config

    rng = np.random.default_rng(1)
    for split in ("val", "test"):
        data = _caged_clouds(40, rng)
        np.savez(tmp_path / f"data_{split}.npz", object=np.array(["box"] * 40), **data)
    grasp_score_eval(data=tmp_path, out=tmp_path / "report.json")
    report = json.loads((tmp_path / "report.json").read_text())
    own = GraspScorer.from_checkpoint().threshold
    assert report["own_threshold"] == own
    for split in ("val", "test"):
        data = dict(np.load(tmp_path / f"data_{split}.npz"))
        with torch.no_grad():
            scores = torch.sigmoid(GraspScorer.from_checkpoint().net(torch.as_tensor(data["points"]),
                                                                     torch.zeros(40, 64))).numpy()
        rows = report["splits"][split]["operating_points"]
        assert [r["threshold"] for r in rows] == sorted({own, gate_config("gaddpg+gate").threshold})
        for r in rows:  # counted again here from the network's raw output
            assert r["closes"] == int((scores >= r["threshold"]).sum())
    assert "the evaluator's own" in capsys.readouterr().out


def test_grasp_score_eval_names_what_is_wrong_with_its_input(tmp_path):
    from app.cli.train import grasp_score_eval
    from core.errors import InputError, UsageError

    with pytest.raises(UsageError, match="--thresholds: each must be in"):
        grasp_score_eval(data=tmp_path, thresholds="0.5,1.2")
    with pytest.raises(UsageError, match="--splits: expected some of"):
        grasp_score_eval(data=tmp_path, splits="holdout")
    with pytest.raises(InputError, match="data_test.npz: no such grasp-score dataset"):
        grasp_score_eval(data=tmp_path, splits="test")


def test_scorer_reads_world_points_in_the_hand_frame():
    torch.manual_seed(0)
    scorer = GraspScorer(GraspScoreNet(ScoreNetConfig((8,), (8,))), FeatureConfig(n_object_points=64, hand_points=16), 0.5)
    points = np.random.default_rng(0).normal([0.6, 0, 0.3], 0.02, (64, 3))
    T = make_pose((0.5, 0.0, 0.3))
    s = scorer.score(points, T, hand_points_world=None)
    assert 0.0 <= s <= 1.0
    # the same cloud and hand, moved together: the same score (it only sees hand-frame points)
    shift = make_pose((0.1, -0.2, 0.05))
    assert scorer.score(points + [0.1, -0.2, 0.05], shift @ T) == pytest.approx(s, abs=1e-5)


# ------------------------------------------------------------------ the gate


def test_gate_closes_only_after_enough_consecutive_steps_above_threshold():
    gate = CloseGate(GateConfig(consecutive_steps=3, budget_remaining_steps=None), threshold=0.6)
    decisions = [gate.step(s, cage=False, remaining_steps=50) for s in (0.7, 0.9, 0.4, 0.7, 0.8, 0.65)]
    assert [d.close for d in decisions] == [False, False, False, False, False, True]
    assert decisions[-1].reason == "score" and decisions[2].streak == 0
    assert gate.streak == 0  # a close starts the next attempt's count afresh
    assert not gate.step(0.9, cage=False, remaining_steps=50).close


def test_gate_missing_score_breaks_the_streak():
    gate = CloseGate(GateConfig(consecutive_steps=2, budget_remaining_steps=None), threshold=0.5)
    assert [gate.step(s, False, None).close for s in (0.9, None, 0.9, 0.9)] == [False, False, False, True]


def test_gate_fallbacks_cage_and_step_budget():
    gate = CloseGate(GateConfig(consecutive_steps=2, budget_remaining_steps=5), threshold=0.5)
    d = gate.step(0.1, cage=True, remaining_steps=40)
    assert d.close and d.reason == "cage"
    d = gate.step(0.1, cage=False, remaining_steps=5)
    assert d.close and d.reason == "budget"
    assert not gate.step(0.1, cage=False, remaining_steps=6).close
    no_cage = CloseGate(GateConfig(cage_fallback=False, budget_remaining_steps=None), threshold=0.5)
    assert not no_cage.step(0.1, cage=True, remaining_steps=1).close
    with pytest.raises(ValueError, match="consecutive_steps"):
        GateConfig(consecutive_steps=0)


class _FakeScorer:
    def __init__(self, scores):
        self.scores, self.threshold = list(scores), 0.5

    def reset(self, seed):
        pass

    def score(self, object_points, T_world_ee, hand_points=None):
        return self.scores.pop(0)


@dataclasses.dataclass
class _Track:
    object_points: np.ndarray
    hand_points: np.ndarray


def test_score_gate_scores_the_track_and_closes_on_a_streak():
    gate = ScoreGate(_FakeScorer([0.7, 0.8]), GateConfig(consecutive_steps=2))
    track = _Track(np.zeros((4, 3)), np.zeros((0, 3)))
    empty = gate.decide(_Track(np.zeros((0, 3)), np.zeros((0, 3))), np.eye(4), cage=False, remaining_steps=50)
    assert not empty.close and empty.score is None  # nothing seen: nothing scored
    first = gate.decide(track, np.eye(4), cage=False, remaining_steps=50)
    assert not first.close and first.score == 0.7
    second = gate.decide(track, np.eye(4), cage=False, remaining_steps=50)
    assert second.close and second.score == 0.8 and second.reason == "score"


def test_gate_score_can_veto_a_cage_close():
    gate = CloseGate(GateConfig(consecutive_steps=3, cage_min_score=0.2, budget_remaining_steps=None), threshold=0.6)
    assert not gate.step(0.1, cage=True, remaining_steps=30).close
    assert not gate.step(None, cage=True, remaining_steps=30).close
    assert gate.step(0.3, cage=True, remaining_steps=30).reason == "cage"


class _ScriptedGate:
    def __init__(self, decisions):
        self.decisions, self.calls = list(decisions), []

    def reset(self, seed):
        pass

    def decide(self, track, T_world_ee, cage, remaining_steps):
        self.calls.append(cage)
        return self.decisions.pop(0)


def test_servo_with_a_gate_keeps_approaching_until_the_gate_closes(monkeypatch):
    from perception.pipeline import Track
    from policy.servo import ServoPolicy

    points = np.random.default_rng(0).normal([0.62, 0.0, 0.30], [0.05, 0.015, 0.01], (1024, 3)).astype(np.float32)
    track = Track(0.0, "tracking", points.mean(0), np.zeros(3), np.eye(6), points, np.zeros((0, 3), np.float32), None)
    gate = _ScriptedGate([GateDecision(False, "", 0, 0.1), GateDecision(True, "score", 2, 0.9)])
    servo = ServoPolicy(close_gate=gate)
    monkeypatch.setattr(servo.feed, "update", lambda frames: track)
    obs = _Obs(make_pose((0.40, 0.0, 0.40)))
    approach = servo.act(obs)
    assert not approach.close and np.any(approach.delta) and approach.grasp_score == 0.1
    closing = servo.act(obs)
    assert closing.close and closing.grasp_score == 0.9
    assert gate.calls == [False, False]  # the hand is far: the cage test does not hold
    assert servo.name == "servo+gate" and ServoPolicy().name == "servo"
    closing = servo.act(dataclasses.replace(obs, gripper_closed=True))
    assert not closing.close and len(gate.calls) == 2  # the fingers are closing: the gate is not asked


@dataclasses.dataclass
class _Obs:
    T_world_ee: np.ndarray
    gripper_closed: bool = False
    remaining_steps: int = 50
    time_s: float = 0.0
    frames: tuple = ()


def test_first_closes_are_counted_by_the_reason_of_each_trials_first_attempt():
    trials = [{"close_reasons": ["score", "cage"]}, {"close_reasons": ["cage"]}, {"close_reasons": ["score"]},
              {"close_reasons": []}, {"close_reasons": [None]}]
    assert first_close_counts(trials) == {"cage": 1, "none": 1, "score": 2, "unknown": 1}


def test_arrival_to_close_is_measured_from_first_coming_near_where_it_closed():
    p = lambda x: np.array([x, 0.0, 0.0])  # noqa: E731
    steps = [(0.0, p(0.2), False), (0.15, p(0.025), False), (0.3, p(0.05), False), (0.45, p(0.0), True)]
    assert arrival_to_close_s(steps, near_m=0.03) == pytest.approx(0.3)
    assert arrival_to_close_s(steps[:3], near_m=0.03) is None


def test_a_gate_policy_closes_by_its_own_gate_unless_its_fields_are_overridden():
    from app.policies import gate_config, make_policy

    own = make_policy("servo+gate").close_gate
    assert own.config == gate_config("servo+gate")
    assert own.gate.threshold == (own.scorer.threshold if own.config.threshold is None else own.config.threshold)
    tuned = make_policy("gaddpg+gate", gate_overrides={"threshold": 0.9, "consecutive_steps": 3}).close_gate
    assert tuned.gate.threshold == 0.9 and tuned.config.consecutive_steps == 3
    assert tuned.config.budget_remaining_steps == gate_config("gaddpg+gate").budget_remaining_steps
    assert make_policy("gaddpg").close_gate is None


def test_gate_trials_refuses_a_threshold_outside_zero_to_one_before_running_a_trial():
    from app.cli.trials import gate_trials
    from core.errors import UsageError

    with pytest.raises(UsageError, match="threshold must be in"):
        gate_trials(policies="servo+gate", gate_threshold=1.5, progress=False)
