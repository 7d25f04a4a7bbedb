"""GA-DDPG training: the policy input, the replay buffer, and a tiny training run end to end."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from core.config import load_config
from core.suite import SETTINGS
from core.transforms import make_pose, rotation_from_euler_xyz, transform_points
from policy.features import FeatureConfig, policy_input
from policy.gaddpg import build_actor, load_policy, network_inputs
from policy.training.agent import Agent
from policy.training.config import SceneConfig, TrainConfig, ValidationConfig
from policy.training.loop import iteration_jobs, scene_objects, train
from policy.training.losses import bc_loss
from policy.training.replay import GOAL_CANDIDATES, ReplayBuffer
from sim_handover.motion_families import generated_motion_names
from sim_handover.procedural import procedural_names

TINY = Path(__file__).resolve().parents[2] / "configs" / "train" / "smoke.toml"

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


def test_a_lead_moves_object_and_hand_points_where_the_track_will_have_them():
    T_world_ee = make_pose((0.5, 0.0, 0.4))
    objects, hand, velocity = np.array([[0.5, 0.0, 0.5]]), np.array([[0.6, 0.0, 0.5]]), np.array([0.0, 0.2, 0.0])
    seen = FeatureConfig(n_object_points=1, hand_points=1)
    led = FeatureConfig(n_object_points=1, hand_points=1, lead_s=0.15)
    x = policy_input(objects, T_world_ee, 3, led, np.random.default_rng(0), hand, object_velocity_world=velocity)
    np.testing.assert_allclose(x.points, [[0.0, 0.03, 0.1], [0.1, 0.03, 0.1]], atol=1e-6)
    as_seen = policy_input(objects, T_world_ee, 3, seen, np.random.default_rng(0), hand, object_velocity_world=velocity)
    np.testing.assert_allclose(as_seen.points, [[0.0, 0.0, 0.1], [0.1, 0.0, 0.1]], atol=1e-6)
    with pytest.raises(ValueError, match="lead_s"):
        FeatureConfig(lead_s=-0.1)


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


def test_replay_without_goal_candidates_stores_none_and_needs_the_other_fields(tmp_path):
    """Episodes without candidate grasps and buffers saved before those fields existed: no
    candidates, also where the ring overwrites steps that had some; the other fields stay required."""
    with_candidates = dict(_episode(3, 0.0), goal_candidates=np.ones((3, GOAL_CANDIDATES, 7)),
                           goal_candidates_mask=np.ones((3, GOAL_CANDIDATES), bool))
    buffer = ReplayBuffer(capacity=5, n_points=4)
    buffer.add_episode(with_candidates)
    buffer.add_episode(_episode(3, 10.0))  # slots 3, 4, 0: slot 0 had candidates
    assert buffer.data["goal_candidates_mask"].sum(1).tolist() == [0, GOAL_CANDIDATES, GOAL_CANDIDATES, 0, 0]
    assert not buffer.data["goal_candidates"][[0, 3, 4]].any()
    old = {k: v[: buffer.size] for k, v in buffer.data.items() if not k.startswith("goal_candidates")}
    np.savez(tmp_path / "old.npz", size=buffer.size, ptr=buffer.ptr, capacity=5, **old)
    again = ReplayBuffer.load(tmp_path / "old.npz", 5, 4)
    assert not again.data["goal_candidates_mask"].any() and not again.data["goal_candidates"].any()
    np.testing.assert_array_equal(again.data["points"], buffer.data["points"])
    with pytest.raises(KeyError, match="has_goal"):
        buffer.add_episode({k: v for k, v in _episode(2, 0.0).items() if k != "has_goal"})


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


@pytest.mark.slow
def test_tiny_training_lowers_the_bc_loss_and_resumes_through_every_phase(tmp_path, monkeypatch):
    full = _tiny()
    bc_only = _tiny(dagger_iterations=0, td3_iterations=0)
    rows = train(bc_only, tmp_path, progress=False, provenance={"recipe": str(TINY), "commit": "a" * 40})
    assert [r["phase"] for r in rows] == ["bc", "bc"] and rows[0]["expert_buffer"] > 0
    # the run's record: its config spelled out, which loads back as itself, and where it came from
    assert load_config(TrainConfig, tmp_path / "recipe.toml") == bc_only
    assert json.loads((tmp_path / "provenance.json").read_text()) == {"recipe": str(TINY), "commit": "a" * 40,
                                                                     "seed": bc_only.seed}
    searched = json.loads((tmp_path / "objects.json").read_text())
    assert searched["search_s"] > 0 and searched["library"]  # what the search cost is part of the run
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
    assert (tmp_path / "policy_bc.pt").exists() and not (tmp_path / "policy_dagger.pt").exists()

    with pytest.raises(FileExistsError):
        train(bc_only, tmp_path, progress=False)
    wider = dataclasses.replace(full, policy=dataclasses.replace(
        full.policy, features=dataclasses.replace(full.policy.features, n_object_points=64)))
    with pytest.raises(ValueError, match=r"\[policy\]"):
        train(wider, tmp_path, resume=True, progress=False)

    # the schedule grew (schedules may change on resume): dagger and td3 follow, with fewer
    # updates; the objects found holdable are not searched again
    def no_search(*args):
        raise AssertionError("resume searched the training objects again")

    monkeypatch.setattr("policy.training.loop.training_objects", no_search)
    synced = []
    sync_targets = Agent.sync_targets
    monkeypatch.setattr(Agent, "sync_targets", lambda agent: synced.append(agent.updates) or sync_targets(agent))
    full = _tiny(updates_per_iteration=10)
    rows = train(full, tmp_path, resume=True, progress=False, version="9.9+gresumed", machine="another CPU, 2 cores",
                 provenance={"commit": "b" * 40})
    assert [r.get("version") for r in _rows(tmp_path)] == [None, None, "9.9+gresumed", "9.9+gresumed"]
    assert load_config(TrainConfig, tmp_path / "recipe.toml") == full  # the config that runs on
    record = json.loads((tmp_path / "provenance.json").read_text())
    assert record["commit"] == "a" * 40 and record["resumed"] == [{"from_iteration": 2, "commit": "b" * 40,
                                                                  "seed": full.seed}]
    assert [r.get("machine") for r in _rows(tmp_path)] == [None, None] + 2 * ["another CPU, 2 cores"]
    assert synced == [rows[0]["updates"]]  # once, as td3 starts from the actor dagger left
    assert (tmp_path / "policy_dagger.pt").exists() and (tmp_path / "policy_td3.pt").exists()
    assert [(r["iteration"], r["phase"]) for r in rows] == [(2, "dagger"), (3, "td3")]
    assert rows[0]["updates"] == 2 * bc_only.schedule.updates_per_iteration + 10  # the count went on
    assert all(not r["errors"] for r in rows), rows
    assert rows[0]["onpolicy_buffer"] > 0 and rows[0]["goal_error_m"] is not None
    assert all(r["heldout_bc_loss"] > 0 for r in _rows(tmp_path))  # every iteration brought labelled steps
    assert np.isfinite(rows[1]["critic_loss"]) and np.isfinite(rows[1]["actor_loss"])
    assert [r["iteration"] for r in _rows(tmp_path)] == [0, 1, 2, 3]
    assert json.loads((tmp_path / "objects.json").read_text()) == searched  # kept, time included
    assert torch.load(tmp_path / "state.pt", weights_only=True)["iteration"] == 3
    assert len(list(tmp_path.glob("replay_*.npz"))) == 2  # only the last checkpoint's buffers
    assert (tmp_path / "training.png").stat().st_size > 0


def _synthetic_steps(config: TrainConfig, n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """``n`` made-up steps (a third without an expert label) with their successors."""
    rng = np.random.default_rng(seed)
    n_points = config.policy.features.n_points
    steps = {"action": rng.uniform(-0.05, 0.05, (n, 6)).astype(np.float32),
             "expert_action": rng.uniform(-0.05, 0.05, (n, 6)).astype(np.float32),
             "has_expert": np.arange(n) % 3 != 0, "goal": np.tile([1, 0, 0, 0, 0, 0, 0.1], (n, 1)).astype(np.float32),
             "has_goal": np.ones(n, bool), "goal_candidates": np.zeros((n, GOAL_CANDIDATES, 7), np.float32),
             "goal_candidates_mask": np.zeros((n, GOAL_CANDIDATES), bool),
             "reward": (np.arange(n) == n - 1).astype(np.float32), "done": np.arange(n) == n - 1}
    for prefix in ("", "next_"):
        steps[prefix + "points"] = rng.normal(scale=0.1, size=(n, n_points, 3)).astype(np.float32)
        steps[prefix + "labels"] = np.zeros((n, n_points), np.uint8)
        steps[prefix + "remaining"] = rng.random(n).astype(np.float32)
    return steps


def test_the_heldout_bc_loss_is_the_actors_loss_and_leaves_training_as_it_was():
    config = _tiny()
    agent = Agent(config.policy, config.optim, torch.device("cpu"))
    n = 40
    steps = _synthetic_steps(config, n)
    weights = [p.clone() for p in agent.actor.parameters()]
    rng_state = torch.get_rng_state()
    loss = agent.heldout_bc_loss(steps, chunk=7)  # chunks that do not divide the steps
    assert torch.equal(torch.get_rng_state(), rng_state)
    assert all(torch.equal(a, b) for a, b in zip(weights, agent.actor.parameters()))
    labelled = {k: v[steps["has_expert"]] for k, v in steps.items()}
    assert loss == pytest.approx(_bc_loss(agent.actor, labelled, config), rel=1e-5)
    assert agent.heldout_bc_loss(dict(steps, has_expert=np.zeros(n, bool))) is None


def test_the_goal_set_loss_takes_the_nearest_pose_of_the_set_in_both_updates():
    """Agents alike but for OptimConfig.goal_loss: with candidates far away, "set" trains exactly
    as "expert"; without a goal its candidates do not count; with the goal far away too, not."""
    config = _tiny()
    steps = _synthetic_steps(config, 24)
    n = len(steps["goal"])
    far = np.tile([0.0, 1, 0, 0, 2.0, 2.0, 2.0], (n, 1)).astype(np.float32)  # 3.5 m off, turned
    candidates = np.zeros((n, GOAL_CANDIDATES, 7), np.float32)
    candidates[:, 0], candidates[:, 1] = far, far
    mask = np.zeros((n, GOAL_CANDIDATES), bool)
    mask[:, :2] = True
    with_set = dict(steps, goal_candidates=candidates, goal_candidates_mask=mask)

    def run(goal_loss: str, batch) -> list[dict]:
        torch.manual_seed(0)
        optim = dataclasses.replace(config.optim, goal_loss=goal_loss, policy_delay=1)
        agent = Agent(config.policy, optim, torch.device("cpu"))
        return [agent.bc_update(batch), agent.td3_update(batch, use_q=True)]

    expert, same = run("expert", steps), run("set", with_set)
    for a, b in zip(expert, same):
        for k in ("goal_loss", "critic_loss", "bc_loss"):
            if k in a:
                assert b[k] == pytest.approx(a[k], rel=1e-6), k
    without_goal = run("set", dict(with_set, has_goal=np.zeros(n, bool), goal_candidates_mask=mask))
    assert without_goal[0]["goal_loss"] == 0.0  # no goal: its candidates do not count either
    far_goal = run("set", dict(with_set, goal=far))
    assert far_goal[0]["goal_loss"] > expert[0]["goal_loss"] + 1.0  # only the far poses left
    assert far_goal[1]["critic_loss"] > expert[1]["critic_loss"] + 1.0


def _tiny_critic(fusion: str, **optim) -> TrainConfig:
    """The tiny recipe with the critic taking the action by ``fusion`` and ``optim`` changed."""
    config = _tiny()
    network = dataclasses.replace(config.policy.network, critic_fusion=fusion)
    return dataclasses.replace(config, optim=dataclasses.replace(config.optim, **optim),
                               policy=dataclasses.replace(config.policy, network=network))


@pytest.mark.parametrize("fusion", ["points", "features"])
def test_the_critic_fits_a_fixed_batch_by_its_own_metrics(fusion):
    # td_error and the critic goal head's error fall as the critic fits one batch; Q1 of the
    # expert's and of the actor's actions comes with the actor updates asked to report it, and
    # the report leaves the critic's normalisation statistics as they were
    config = _tiny_critic(fusion, policy_delay=1, lr_decay=1.0)
    torch.manual_seed(0)
    agent = Agent(config.policy, config.optim, torch.device("cpu"))
    batch = _synthetic_steps(config, 24)
    rows = [agent.td3_update(batch, use_q=False) for _ in range(120)]
    for k in ("td_error", "critic_goal_error_m"):
        assert all(np.isfinite(r[k]) for r in rows), k
    assert np.mean([r["td_error"] for r in rows[-10:]]) < 0.7 * np.mean([r["td_error"] for r in rows[:10]])
    assert rows[-1]["critic_goal_error_m"] < 0.5 * rows[0]["critic_goal_error_m"]
    assert "q_expert" not in rows[-1]
    twin = copy.deepcopy(agent)
    torch.manual_seed(1)  # the same target-policy noise for both
    reported = agent.td3_update(batch, use_q=False, report_q=True)
    torch.manual_seed(1)
    plain = twin.td3_update(batch, use_q=False)
    assert np.isfinite(reported["q_expert"]) and np.isfinite(reported["q_actor"])
    assert reported["critic_loss"] == plain["critic_loss"]
    for (k, v), w in zip(agent.critic.state_dict().items(), twin.critic.state_dict().values()):
        assert torch.equal(v, w), k


@pytest.mark.parametrize("fusion", ["points", "features"])
def test_td3_logs_the_gradient_norm_of_each_action_term_of_the_actor_loss(fusion):
    config = _tiny_critic(fusion, bc_weight=0.7, policy_delay=1)
    agent = Agent(config.policy, config.optim, torch.device("cpu"))
    batch = _synthetic_steps(config, 24)
    before = copy.deepcopy(agent)
    metrics = agent.td3_update(batch, use_q=True)
    # the same norms by hand: the actor as it was before the update, the critic as the update's
    # actor step saw it (after its critic step); a state-only trunk's feature is the one its
    # critic step computed
    b = before.tensors(batch, with_next=False)
    before._train_mode(freeze_trunks=False)
    action, _ = before._act(before.actor, b)
    if fusion == "features":
        encoded = before.critic.encode(b["points"], b["channels"], b["action"], groups=b["groups"]).detach()
    else:  # train mode: the batch's statistics, whatever the running ones
        encoded = agent.critic.encode(b["points"], b["channels"], action, groups=b["groups"])
    q = agent.critic.head_q1(encoded, action, b["remaining"])
    for name, term in (("actor_bc_grad_norm", 0.7 * bc_loss(action, b["expert_action"], b["has_expert"])),
                       ("actor_q_grad_norm", 0.3 * -q.mean())):
        norm = torch.autograd.grad(term, action, retain_graph=True)[0].norm()
        assert metrics[name] == pytest.approx(norm.item(), rel=1e-4) and metrics[name] > 0
    warm_up = Agent(config.policy, config.optim, torch.device("cpu")).td3_update(batch, use_q=False)
    assert "actor_q_grad_norm" not in warm_up and "actor_loss" in warm_up  # no Q term while the critic warms up


@pytest.mark.slow
def test_the_weight_average_follows_every_actor_step_and_is_what_a_run_saves(tmp_path):
    config = _tiny(dagger_iterations=0, td3_iterations=0, bc_iterations=1)
    config = dataclasses.replace(config, optim=dataclasses.replace(config.optim, actor_average=0.9))
    agent = Agent(config.policy, config.optim, torch.device("cpu"))
    initial = [p.clone() for p in agent.actor.parameters()]
    agent.bc_update(_synthetic_steps(config, 24))
    for avg, start, now in zip(agent.actor_average.parameters(), initial, agent.actor.parameters()):
        assert torch.allclose(avg, 0.9 * start + 0.1 * now, atol=1e-6)
    assert not all(torch.equal(a, b) for a, b in zip(agent.actor_average.parameters(), agent.actor.parameters()))
    # resuming a state saved without the average starts it from the saved actor
    state = agent.state_dict()
    resumed = Agent(config.policy, config.optim, torch.device("cpu"))
    resumed.load_state_dict({k: v for k, v in state.items() if k != "actor_average"})
    assert all(torch.equal(a, b) for a, b in zip(resumed.actor_average.parameters(), agent.actor.parameters()))
    resumed.load_state_dict(state)
    assert all(torch.equal(a, b) for a, b in zip(resumed.actor_average.parameters(), agent.actor_average.parameters()))

    train(config, tmp_path, progress=False)
    saved, _ = load_policy(tmp_path / "policy.pt", torch.device("cpu"))
    stored = torch.load(tmp_path / "state.pt", weights_only=True)["agent"]
    assert all(torch.equal(saved.state_dict()[k], v) for k, v in stored["actor_average"].items())
    assert not all(torch.equal(saved.state_dict()[k], v) for k, v in stored["actor"].items())


def test_sync_targets_copies_the_trained_networks():
    config = _tiny()
    agent = Agent(config.policy, config.optim, torch.device("cpu"))
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.add_(0.1)
    def same(a, b):
        return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert not same(agent.actor, agent.actor_target)
    agent.sync_targets()
    assert same(agent.actor, agent.actor_target) and same(agent.critic, agent.critic_target)


@pytest.mark.slow
def test_hindsight_fine_tuning_labels_goals_from_the_closing_pose_and_keeps_the_trunks(tmp_path):
    """bc, then a hindsight phase on an object no expert sees: goals only on successful final
    attempts, no action labels, trunk weights untouched, heads tuned."""
    base = _tiny(dagger_iterations=0, td3_iterations=0, rollouts_per_iteration=2)
    base = dataclasses.replace(base, scenes=dataclasses.replace(base.scenes, hindsight_objects=("mug",)))
    config = dataclasses.replace(base, schedule=dataclasses.replace(base.schedule, hindsight_iterations=1))
    train(base, tmp_path, progress=False)
    before = torch.load(tmp_path / "state.pt", weights_only=True)["agent"]
    rows = train(config, tmp_path, resume=True, progress=False)
    assert [r["phase"] for r in rows] == ["hindsight"] and not rows[0]["errors"], rows
    assert set(rows[0]["outcomes"]) <= {"success", "drop", "timeout", "hand_contact"}
    after = torch.load(tmp_path / "state.pt", weights_only=True)
    for net in ("actor", "critic"):
        trunk = [k for k in before[net] if ".trunk." in f".{k}"]
        heads = [k for k in before[net] if ".trunk." not in f".{k}" and before[net][k].is_floating_point()]
        assert trunk and all(torch.equal(before[net][k], after["agent"][net][k]) for k in trunk)
        assert any(not torch.equal(before[net][k], after["agent"][net][k]) for k in heads)
    onpolicy = ReplayBuffer.load(tmp_path / after["replay"]["onpolicy"], config.optim.onpolicy_capacity,
                                 config.policy.features.n_points)
    data = {k: v[: len(onpolicy)] for k, v in onpolicy.data.items()}
    assert len(onpolicy) > 0 and not data["has_expert"].any()  # no expert was asked
    success = rows[0]["outcomes"].get("success", 0)
    assert data["has_goal"].any() == (success > 0) and (data["reward"] > 0).sum() == success


def test_hindsight_needs_objects():
    with pytest.raises(ValueError, match="hindsight_objects"):
        _tiny(hindsight_iterations=1)


@pytest.mark.parametrize("behaviour, hindsight_goals, relabelled", [
    ("hindsight", False, True), ("learner", True, True), ("learner", False, False)])
def test_hindsight_goal_is_the_final_closing_pose_in_each_state_hand_frame(behaviour, hindsight_goals, relabelled):
    from core.transforms import quat_from_rotation
    from policy.training.rollout import RecordingPolicy, RolloutJob
    from sim_handover.trial.runner import TrialKey

    config = _tiny()
    recorder = RecordingPolicy(RolloutJob(TrialKey("mug", "middle", 0, 0), behaviour, config.policy, config.trial,
                                          actor_path="unused.pt", hindsight_goals=hindsight_goals), learner=None)
    n = config.policy.features.n_points
    poses = [make_pose((0.1 * i, 0.0, 0.5), rotation_from_euler_xyz(0.0, 0.0, 0.2 * i)) for i in range(5)]
    closes = [False, True, False, False, True]  # attempt 1 (steps 0-1) failed; attempt 2 closed at step 4
    recorder.steps = [{"points": np.zeros((n, 3), np.float32), "labels": np.zeros(n, np.uint8), "remaining": 1.0,
                       "action": np.zeros(6, np.float32), "expert_action": np.zeros(6, np.float32), "has_expert": False,
                       "goal": np.zeros(7), "has_goal": False, "goal_candidates": np.zeros((GOAL_CANDIDATES, 7), np.float32),
                       "goal_candidates_mask": np.zeros(GOAL_CANDIDATES, bool), "close": c, "T_world_ee": T}
                      for T, c in zip(poses, closes)]
    failed = recorder.episode(success=False)
    assert not failed["has_goal"].any() and not failed["success"].any()
    episode = recorder.episode(success=True)
    assert episode["success"].tolist() == [False, False, True, True, True]  # the final attempt's steps
    if not relabelled:  # a learner's goals stay the expert's (none here)
        assert not episode["has_goal"].any()
        return
    assert episode["has_goal"].tolist() == [False, False, True, True, True]
    for t in (2, 3, 4):
        relative = np.linalg.inv(poses[t]) @ poses[4]  # where the final grasp is, seen from state t
        np.testing.assert_allclose(episode["goal"][t][4:], relative[:3, 3], atol=1e-9)
        q = quat_from_rotation(relative[:3, :3])
        assert min(np.abs(episode["goal"][t][:4] - q).max(), np.abs(episode["goal"][t][:4] + q).max()) < 1e-9
    assert episode["reward"].tolist() == [0, 0, 0, 0, 1] and not episode["has_expert"].any()
    assert not episode["goal_candidates_mask"].any()  # the hindsight goal is the only right answer


@pytest.mark.slow
def test_a_run_with_parallel_workers_finishes_and_exits(tmp_path):
    """Forked rollout workers: the command returns once the run is done."""
    import subprocess
    import sys

    config = tmp_path / "two_workers.toml"
    config.write_text(f'extends = "{TINY}"\nworkers = 2\n[schedule]\nbc_iterations = 1\ndagger_iterations = 0\n'
                      'td3_iterations = 0\ndemos_per_iteration = 2\nupdates_per_iteration = 5\n')
    done = subprocess.run([sys.executable, "-m", "app.cli.main", "train", "--config", str(config), "--out", str(tmp_path / "run"),
                           "--no-progress"], cwd=Path(__file__).resolve().parents[2], capture_output=True, text=True,
                          timeout=240)
    assert done.returncode == 0, done.stderr[-2000:]
    assert [r["rollouts"] for r in _rows(tmp_path / "run")] == [2]
    record = json.loads((tmp_path / "run" / "provenance.json").read_text())  # the command says where it came from
    assert record["recipe"] == str(config) and f"train --config {config}" in record["command"]


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return load_policy(path, torch.device("cpu"))[0].state_dict()


@pytest.mark.slow
def test_validation_makes_the_best_snapshot_the_runs_policy_and_leaves_training_as_it_was(tmp_path, monkeypatch):
    import policy.training.loop as loop
    from policy.training.config import ValidationConfig

    plain = _tiny(dagger_iterations=2, td3_iterations=0, updates_per_iteration=10)
    validated = dataclasses.replace(plain, validation=ValidationConfig(
        every=1, objects=("medicine_box",), settings=("middle",), repeats=2, seed=3))
    train(plain, tmp_path / "plain", progress=False)

    # the real validation trials run; their success is then scripted so that the selection is
    # tested against a known best (iteration 2, not the last)
    scripted = {2: 0.5, 3: 0.0, 4: 0.5}
    seen = []

    def validate(config, snapshot, map_fn):
        figures = loop_validate(config, snapshot, map_fn)
        seen.append(figures)
        return dict(figures, validation_success=scripted[_iteration_of(snapshot)])

    loop_validate = loop.validate
    monkeypatch.setattr(loop, "validate", validate)
    rows = train(validated, tmp_path / "validated", progress=False)
    assert [r.get("validation_success") for r in rows] == [None, None, 0.5, 0.0]  # none in bc
    assert all(f["validation_trials"] == 2 and f["validation_errors"] == 0 and 0 <= f["validation_success"] <= 1
               for f in seen), seen
    run = tmp_path / "validated"
    assert sorted(p.name for p in (run / "snapshots").iterdir()) == ["policy_00002.pt", "policy_00003.pt"]
    assert (run / "policy.pt").read_bytes() == (run / "snapshots" / "policy_00002.pt").read_bytes()
    # validation changes nothing of the training itself
    for name in ("policy_bc.pt", "policy_dagger.pt"):
        a, b = _weights(tmp_path / "plain" / name), _weights(run / name)
        assert all(torch.equal(a[k], b[k]) for k in a)
    assert _rows(tmp_path / "plain")[-1]["bc_loss"] == _rows(run)[-1]["bc_loss"]

    # resumed for one more iteration: a tie goes to the later snapshot
    longer = dataclasses.replace(validated, schedule=dataclasses.replace(validated.schedule, dagger_iterations=3))
    rows = train(longer, run, resume=True, progress=False)
    assert [r["iteration"] for r in rows] == [4] and rows[0]["validation_success"] == 0.5
    assert (run / "policy.pt").read_bytes() == (run / "snapshots" / "policy_00004.pt").read_bytes()


def _iteration_of(snapshot: Path) -> int:
    return int(snapshot.stem.split("_")[1])


def test_validation_is_due_every_so_many_iterations_after_bc_and_at_the_end():
    from policy.training.config import ValidationConfig
    from policy.training.validation import best_row, due

    config = dataclasses.replace(_tiny(bc_iterations=4, dagger_iterations=5, td3_iterations=2),
                                 validation=ValidationConfig(every=4))
    assert [i for i in range(11) if due(config, i)] == [7, 10]  # 3 is bc; 10 is the last
    assert not any(due(dataclasses.replace(config, validation=ValidationConfig(every=0)), i) for i in range(11))
    bc_only = dataclasses.replace(_tiny(bc_iterations=4, dagger_iterations=0, td3_iterations=0),
                                  validation=ValidationConfig(every=4))
    assert [i for i in range(4) if due(bc_only, i)] == [3]  # the last, though bc: policy.pt is written
    rows = [{"iteration": 5}, {"iteration": 6, "validation_success": 0.4}, {"iteration": 7, "validation_success": 0.4},
            {"iteration": 8, "validation_success": 0.2}]
    assert best_row(rows) is rows[2] and best_row(rows[:1]) is None


def test_each_phase_has_its_own_best_snapshot():
    from policy.training.validation import best_of_each_phase

    rows = [{"iteration": 3, "phase": "bc"}, {"iteration": 7, "phase": "dagger", "validation_success": 0.6},
            {"iteration": 11, "phase": "td3", "validation_success": 0.5},
            {"iteration": 15, "phase": "td3", "validation_success": 0.55}]
    best = best_of_each_phase(rows)
    assert list(best) == ["dagger", "td3"]  # bc was not validated
    assert best["dagger"] is rows[1] and best["td3"] is rows[3]  # the td3 phase's own, below the run's best


@pytest.mark.parametrize("field, value, message", [
    ("seed", 0, "batch seed of the test trials"),
    ("objects", None, "not library, pool_train"),  # a held-out test object
    ("settings", ("sideways",), "unknown"),
    ("every", -1, "every must be >= 0"),
])
def test_validation_config_refuses_the_test_trials_and_unknown_scenes(field, value, message):
    from sim_handover.objects import pool_split

    if field == "objects":
        value = (pool_split("test")[0],)
    with pytest.raises(ValueError, match=message):
        ValidationConfig(**{field: value})


def test_the_acting_actor_gets_batchnorm_statistics_of_its_own_weights():
    config = _tiny()
    config = dataclasses.replace(config, optim=dataclasses.replace(config.optim, actor_average=0.9))
    agent = Agent(config.policy, config.optim, torch.device("cpu"))
    for seed in range(3):
        agent.bc_update(_synthetic_steps(config, 24, seed))
    batch = _synthetic_steps(config, 64, seed=7)
    b = agent.tensors(batch, with_next=False)
    live = copy.deepcopy(agent.actor.state_dict())
    with torch.no_grad():
        as_trained = agent._act(agent.actor_average.train(), b)[0]  # normalised by the batch itself
        stale = agent._act(agent.actor_average.eval(), b)[0]  # the live actor's statistics
        before = torch.get_rng_state()
        agent.refresh_statistics([batch])
        assert torch.equal(torch.get_rng_state(), before)
        refreshed = agent._act(agent.actor_average, b)[0]
    assert not agent.actor_average.training
    # on the batch it was refreshed on, eval mode normalises as train mode does (up to the
    # running variance's unbiased estimate), which the copied statistics do not
    assert (refreshed - as_trained).abs().max() < 0.1 * (stale - as_trained).abs().max()
    norms = [m for m in agent.actor_average.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    assert norms and all(m.momentum == 0.1 for m in norms)  # restored after the cumulative pass
    assert all(torch.equal(v, agent.actor.state_dict()[k]) for k, v in live.items())  # the average's only
    # without an average the live actor is the acting one and gets them
    plain = Agent(config.policy, dataclasses.replace(config.optim, actor_average=0.0), torch.device("cpu"))
    plain.bc_update(_synthetic_steps(config, 24))
    means = [m.running_mean.clone() for m in plain.actor.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    plain.refresh_statistics([batch])
    assert not any(torch.equal(a, m.running_mean) for a, m in
                   zip(means, [m for m in plain.actor.modules() if isinstance(m, torch.nn.BatchNorm1d)]))


def test_a_weight_average_needs_statistics_of_its_own():
    config = _tiny()
    with pytest.raises(ValueError, match="statistics_batches"):
        dataclasses.replace(config, optim=dataclasses.replace(config.optim, actor_average=0.9, statistics_batches=0))


def test_an_unknown_goal_loss_is_refused_by_name():
    config = _tiny()
    with pytest.raises(ValueError, match="optim.goal_loss must be expert or set, got 'nearest'"):
        dataclasses.replace(config, optim=dataclasses.replace(config.optim, goal_loss="nearest"))


def test_training_figure_leaves_out_panels_without_data(tmp_path):
    from policy.training.plot import PANELS, panels_with_data, plot_training

    dagger_only = [{"iteration": 0, "phase": "bc", "bc_loss": 0.1, "success": 0.7, "goal_error_m": None},
                   {"iteration": 1, "phase": "dagger", "bc_loss": 0.09, "success": 0.6, "goal_error_m": 0.05}]
    assert [p[0] for p in panels_with_data(dagger_only)] == [p[0] for p in PANELS[:3]]
    with_td3 = dagger_only + [{"iteration": 2, "phase": "td3", "bc_loss": 0.09, "actor_q_grad_norm": 1.5,
                               "td_error": 0.2, "q_expert": 0.4}]
    assert panels_with_data(with_td3) == list(PANELS)
    assert panels_with_data([]) == [PANELS[0]]  # an empty run still draws its (empty) losses
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text("".join(json.dumps(r) + "\n" for r in dagger_only))
    out = plot_training(metrics, tmp_path / "training.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _uniform(**scenes) -> TrainConfig:
    """The shipped recipe with uniform object draws, half of them from the library, its scenes
    numbered from repeat 0; ``scenes``: other scene fields."""
    base = TrainConfig()
    fields = {"library_fraction": 0.5, "first_repeat": 0, "object_weights": (), **scenes}
    return dataclasses.replace(base, scenes=dataclasses.replace(base.scenes, **fields))


def test_uniform_object_draws_stay_the_same():
    config = _uniform()
    objects = scene_objects(config.scenes, config.seed)
    drawn = {it: [(j.key.object, j.key.setting) for j in iteration_jobs(config, it, None, objects)[:4]]
             for it in (0, 16)}
    assert drawn == {  # golden: a recipe without weights draws what it always drew, so its runs reproduce
        0: [("pool_559", "middle"), ("medicine_box", "left"), ("pool_653", "right_to_left"),
            ("pool_967", "left_to_right")],
        16: [("pool_256", "right"), ("pool_728", "right_to_left"), ("towel", "left"), ("spoon", "left_to_right")],
    }


def test_first_repeat_moves_training_off_the_evaluation_scenes():
    """``handover trials --seed S --repeats R`` runs repeats 0..R-1 of batch seed S: numbered
    from 0, the first iteration of a seed-S run draws some of those scenes (the medicine box,
    left, repeat 1 of the test trials for seed 0); offset as the shipped recipe is, none."""
    config = _uniform()
    objects = scene_objects(config.scenes, config.seed)
    evaluation = {(o, s, r, config.seed) for o in objects[0] for s in config.scenes.settings for r in range(9)}

    def keys(c):
        return {(j.key.object, j.key.setting, j.key.repeat, j.key.seed)
                for it in range(3) for j in iteration_jobs(c, it, None, objects)}

    assert keys(config) & evaluation == {("medicine_box", "left", 1, 0)}
    clear = _uniform(first_repeat=TrainConfig().scenes.first_repeat)
    assert not keys(clear) & evaluation
    # the same draws otherwise: only the scenes' numbers move
    offset = clear.scenes.first_repeat
    assert [(j.key.object, j.key.setting, j.key.repeat - offset) for j in iteration_jobs(clear, 0, None, objects)] \
        == [(j.key.object, j.key.setting, j.key.repeat) for j in iteration_jobs(config, 0, None, objects)]


def test_first_repeat_refuses_a_negative_number():
    with pytest.raises(ValueError, match="first_repeat must be >= 0"):
        SceneConfig(first_repeat=-1)


def test_object_weights_set_an_objects_share_of_its_groups_draws():
    config = _uniform(object_weights=(("mug", 4.0),))
    library, pool = objects = scene_objects(config.scenes, config.seed)
    drawn = [j.key.object for it in range(16, 56) for j in iteration_jobs(config, it, None, objects)]
    from_library = [n for n in drawn if n in library]
    # 4 of 13 library draws (the nine others weigh 1; uniform: 1 of 10), within 3 binomial sigmas
    share, expected = from_library.count("mug") / len(from_library), 4 / 13
    assert abs(share - expected) < 3 * np.sqrt(expected * (1 - expected) / len(from_library))
    assert set(from_library) == set(library) and len(set(drawn) & set(pool)) > 100  # the others still drawn


@pytest.mark.parametrize("weights, message", [
    ((("mug", 0.0),), "weight > 0"),
    ((("mug", 2.0), ("mug", 3.0)), "each object once"),
])
def test_object_weights_refuse_repeats_and_weights_that_are_not_positive(weights, message):
    with pytest.raises(ValueError, match=message):
        SceneConfig(object_weights=weights)


def test_object_weights_refuse_an_object_the_scenes_do_not_train_on():
    with pytest.raises(ValueError, match="pool_559 not among the training objects"):
        scene_objects(SceneConfig(objects=("library",), object_weights=(("pool_559", 2.0),)), 0)


def test_generated_objects_and_motions_and_a_faulty_camera_take_their_shares_of_the_draws():
    config = _uniform(objects=("library", "procedural"), procedural_objects=24, settings=(*SETTINGS, "generated"),
                      generated_motions=20, generated_motion_fraction=0.4, faulty_camera_fraction=0.25)
    _, generated = objects = scene_objects(config.scenes, config.seed)
    assert generated == procedural_names(24, "train")
    jobs = [j for it in range(16, 40) for j in iteration_jobs(config, it, None, objects)]
    faulty = [j for j in jobs if j.trial.camera != config.trial.camera]
    for share, expected in ((sum(j.key.object in generated for j in jobs) / len(jobs), 0.5),
                            (sum(j.key.setting not in SETTINGS for j in jobs) / len(jobs), 0.4),
                            (len(faulty) / len(jobs), 0.25)):
        assert abs(share - expected) < 3 * np.sqrt(expected * (1 - expected) / len(jobs))
    assert {j.key.setting for j in jobs} - set(SETTINGS) <= set(generated_motion_names(20, "train"))
    assert {(j.trial.camera.drop_fraction, j.trial.camera.latency_s) for j in faulty} == {(0.2, 0.1)}


def test_the_scenes_refuse_generated_objects_and_motions_of_held_out_seeds():
    with pytest.raises(ValueError, match="proc-box-2000000 is of the test seeds"):
        scene_objects(SceneConfig(objects=("library", "proc-box-2000000")), 0)
    with pytest.raises(ValueError, match="gen-wander-1000005"):
        SceneConfig(settings=("left", "gen-wander-1000005"))
    with pytest.raises(ValueError, match="procedural_objects must be > 0"):
        SceneConfig(objects=("library", "procedural"))
    with pytest.raises(ValueError, match="validation seeds"):
        ValidationConfig(objects=("proc-box-2000000",))


def test_the_q_term_leaves_out_the_steps_of_successful_demonstrations():
    # as the released code: behaviour cloning fits those. On a batch of nothing else the actor's
    # update does not depend on the critic; one failed demonstration step brings the Q term in
    config = _tiny()
    config = dataclasses.replace(config, optim=dataclasses.replace(config.optim, bc_weight=0.5, policy_delay=1))
    batch = _synthetic_steps(config, 24)
    demonstrations = dict(batch, demonstration=np.ones(24, bool), success=np.ones(24, bool))
    one_failed = dict(demonstrations, success=np.arange(24) != 5)

    def actor_after(b, critic_seed):
        torch.manual_seed(0)
        agent = Agent(config.policy, config.optim, torch.device("cpu"))
        torch.manual_seed(critic_seed)
        with torch.no_grad():
            for p in agent.critic.twin1.parameters():
                p.add_(torch.randn_like(p))
        torch.manual_seed(1)
        agent.td3_update(b, use_q=True)
        return agent.actor.state_dict()

    def same(a, b):
        return all(torch.equal(v, b[k]) for k, v in a.items())

    assert same(actor_after(demonstrations, 2), actor_after(demonstrations, 3))
    assert not same(actor_after(one_failed, 2), actor_after(one_failed, 3))


def test_the_critics_learning_rate_decays_with_its_own_updates_from_the_first_td3_update():
    config = _tiny()
    config = dataclasses.replace(config, optim=dataclasses.replace(config.optim, lr_decay=0.5, lr_decay_every=2))
    agent = Agent(config.policy, config.optim, torch.device("cpu"))
    batch = _synthetic_steps(config, 8)
    for _ in range(4):
        agent.bc_update(batch)
    first, second, third = (agent.td3_update(batch, use_q=False) for _ in range(3))
    assert first["lr"] == config.optim.lr / 4 and first["critic_lr"] == config.optim.lr  # 4 actor updates before
    assert second["critic_lr"] == config.optim.lr and third["critic_lr"] == config.optim.lr / 2
    resumed = Agent(config.policy, config.optim, torch.device("cpu"))
    resumed.load_state_dict(agent.state_dict())
    assert (resumed.updates, resumed.critic_updates) == (7, 3)
