"""GA-DDPG training: the policy input, the replay buffer, and a tiny training run end to end."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from app.config import load_config
from policy.features import FeatureConfig, policy_input
from policy.gaddpg import build_actor, load_policy, network_inputs
from policy.losses import bc_loss
from policy.replay import ReplayBuffer
from policy.training.config import TrainConfig
from policy.training.loop import train
from sim_handover.transforms import make_pose, rotation_from_euler_xyz, transform_points

TINY = Path(__file__).resolve().parents[1] / "configs" / "train" / "tiny.toml"

angles = st.floats(-np.pi, np.pi, allow_nan=False)
offsets = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=25, deadline=None)
@given(rx=angles, ry=angles, rz=angles, x=offsets, y=offsets, z=offsets, seed=st.integers(0, 2**16))
def test_features_are_in_the_hand_frame(rx, ry, rz, x, y, z, seed):
    """Moving the hand and the points together by any rigid motion leaves the input unchanged."""
    rng = np.random.default_rng(seed)
    config = FeatureConfig(n_object_points=64, hand_points=16)
    objects = rng.uniform(-0.1, 0.1, (50, 3)) + [0.6, 0.0, 0.3]  # fewer than 64: resampled
    hand = rng.uniform(-0.05, 0.05, (30, 3)) + [0.7, 0.0, 0.3]
    T_world_ee = make_pose((0.4, 0.1, 0.5), rotation_from_euler_xyz(0.3, -0.2, 1.0))
    motion = make_pose((x, y, z), rotation_from_euler_xyz(rx, ry, rz))
    a = policy_input(objects, T_world_ee, 12, config, np.random.default_rng(1), hand_points_world=hand)
    b = policy_input(transform_points(motion, objects), motion @ T_world_ee, 12, config, np.random.default_rng(1),
                     hand_points_world=transform_points(motion, hand))
    np.testing.assert_allclose(a.points, b.points, atol=1e-5)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert a.points.shape == (80, 3) and a.labels[:64].sum() == 0 and a.labels[64:].all()
    assert a.remaining == pytest.approx(12 / config.horizon_steps)


def test_features_put_the_points_where_the_hand_sees_them():
    T_world_ee = make_pose((0.5, 0.0, 0.4))
    x = policy_input(np.array([[0.5, 0.0, 0.5]]), T_world_ee, 100, FeatureConfig(n_object_points=4),
                     np.random.default_rng(0))
    np.testing.assert_allclose(x.points, [[0.0, 0.0, 0.1]] * 4, atol=1e-6)
    assert x.remaining == 1.0  # clipped at the budget
    no_hand = policy_input(np.zeros((8, 3)), T_world_ee, 3, FeatureConfig(n_object_points=8, hand_points=4),
                           np.random.default_rng(0), hand_points_world=np.zeros((0, 3)))
    assert not no_hand.labels.any()  # no hand in view: no row claims to be one


def _episode(n: int, start: float) -> dict:
    fields = {"points": np.full((n, 4, 3), start) + np.arange(n)[:, None, None], "labels": np.zeros((n, 4)),
              "remaining": np.linspace(1, 0, n), "action": np.zeros((n, 6)), "expert_action": np.zeros((n, 6)),
              "has_expert": np.ones(n, bool), "goal": np.zeros((n, 7)), "has_goal": np.ones(n, bool),
              "reward": np.zeros(n), "done": np.arange(n) == n - 1}
    return fields


def test_replay_successors_stay_in_their_episode_across_the_ring(tmp_path):
    buffer = ReplayBuffer(capacity=10, n_points=4)
    for k in range(4):
        buffer.add_episode(_episode(4, 100.0 * k))  # 16 steps into 10 slots: the oldest are gone
    assert len(buffer) == 10
    batch = buffer.sample(200, np.random.default_rng(0))
    step = batch["points"][:, 0, 0] % 100
    assert np.all(batch["points"][:, 0, 0] >= 100.0)  # episode 0 is overwritten
    follows = ~batch["done"]
    np.testing.assert_array_equal(batch["next_points"][follows, 0, 0], batch["points"][follows, 0, 0] + 1)
    np.testing.assert_array_equal(batch["next_points"][~follows], batch["points"][~follows])
    assert set(np.unique(step[batch["done"]])) == {3.0}
    buffer.save(tmp_path / "r.npz")
    again = ReplayBuffer.load(tmp_path / "r.npz", 10, 4)
    np.testing.assert_array_equal(again.sample(50, np.random.default_rng(3))["points"],
                                  buffer.sample(50, np.random.default_rng(3))["points"])
    with pytest.raises(ValueError, match="end with done"):
        buffer.add_episode(dict(_episode(2, 0.0), done=np.zeros(2, bool)))


def _tiny(**schedule) -> TrainConfig:
    config = load_config(TrainConfig, TINY)
    return dataclasses.replace(config, schedule=dataclasses.replace(config.schedule, **schedule))


def _rows(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _bc_loss(actor, batch, config) -> float:
    with torch.no_grad():
        action, _ = actor.eval()(*network_inputs(batch["points"], batch["labels"], batch["remaining"],
                                                 config.policy.features, torch.device("cpu")))
    return bc_loss(action, torch.as_tensor(batch["expert_action"]), torch.as_tensor(batch["has_expert"])).item()


def test_tiny_training_lowers_the_bc_loss_and_resumes_through_every_phase(tmp_path):
    full = _tiny()
    bc_only = _tiny(dagger_iterations=0, td3_iterations=0)
    rows = train(bc_only, tmp_path, progress=False)
    assert [r["phase"] for r in rows] == ["bc", "bc"] and rows[0]["expert_buffer"] > 0
    # BC loss on the collected demonstrations: the trained actor against its initial weights
    state = torch.load(tmp_path / "state.pt", weights_only=True)
    assert state["iteration"] == 1
    demos = ReplayBuffer.load(tmp_path / state["replay"]["expert"], full.optim.expert_capacity,
                              full.policy.features.n_points)
    batch = demos.sample(256, np.random.default_rng(0))
    torch.manual_seed(full.seed)
    initial = build_actor(full.policy)
    trained, _ = load_policy(tmp_path / "policy.pt", torch.device("cpu"))
    assert _bc_loss(trained, batch, full) < 0.8 * _bc_loss(initial, batch, full)

    with pytest.raises(FileExistsError):
        train(bc_only, tmp_path, progress=False)
    wider = dataclasses.replace(full, policy=dataclasses.replace(
        full.policy, features=dataclasses.replace(full.policy.features, n_object_points=64)))
    with pytest.raises(ValueError, match=r"\[policy\]"):
        train(wider, tmp_path, resume=True, progress=False)

    # the schedule grew (schedules may change on resume): dagger and td3 follow, with fewer updates
    full = _tiny(updates_per_iteration=10)
    rows = train(full, tmp_path, resume=True, progress=False)
    assert [(r["iteration"], r["phase"]) for r in rows] == [(2, "dagger"), (3, "td3")]
    assert rows[0]["updates"] == 2 * bc_only.schedule.updates_per_iteration + 10  # the count went on
    assert all(not r["errors"] for r in rows), rows
    assert rows[0]["onpolicy_buffer"] > 0 and rows[0]["goal_error_m"] is not None
    assert np.isfinite(rows[1]["critic_loss"]) and np.isfinite(rows[1]["actor_loss"])
    assert [r["iteration"] for r in _rows(tmp_path)] == [0, 1, 2, 3]
    assert torch.load(tmp_path / "state.pt", weights_only=True)["iteration"] == 3
    assert len(list(tmp_path.glob("replay_*.npz"))) == 2  # only the last checkpoint's buffers
    assert (tmp_path / "training.png").stat().st_size > 0
