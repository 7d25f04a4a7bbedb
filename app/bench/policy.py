"""``handover bench policy``: GA-DDPG network cost on this machine's CPU threads.

Three figures (Bench JSON entries): batch-1 actor inference at 1024 points in the form the
policy runs it (``policy/fused_actor.FusedActor``: BatchNorm folded; the plain ``Actor``
module beside it, timed on the same clouds, for the ratio); one TD3-style
training update at the training batch size (critic step on both twins with the target
networks' Bellman target and goal losses, then an actor step through Q1 with BC and goal
losses, Polyak-averaged targets), sampling/grouping indices computed once per update for
the current and the next states and shared by every network; and the trainer's own BC /
DAgger update (``Agent.bc_update``, the shipped recipe's only kind) on batches of a replay
buffer, with the indices the buffer stored and, on the same batches, recomputed.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from policy.fused_actor import FusedActor
from policy.networks import ActionBounds, Actor, Critic, normalise_goal
from policy.pointnet import TrunkConfig, sample_groups
from policy.training import losses
from policy.training.replay import GOAL_CANDIDATES, ReplayBuffer

POINTS = 1024
TRAIN_BATCH = 128  # the shipped recipe's batch_size (GA-DDPG's paper: 250)


def synthetic_batch(batch: int, points: int = POINTS, seed: int = 0) -> dict:
    """Clouds of an object-sized box 0.3 m in front of the hand, flag channel 0, and random
    actions, goals, rewards: cost does not depend on the values."""
    g = torch.Generator().manual_seed(seed)

    def cloud():
        return (torch.rand(batch, points, 3, generator=g) - 0.5) * torch.tensor([0.1, 0.06, 0.03]) + torch.tensor([0.0, 0.0, 0.3])

    bounds = ActionBounds().scale()
    return {
        "points": cloud(), "next_points": cloud(), "features": torch.zeros(batch, points, 1),
        "action": (torch.rand(batch, 6, generator=g) * 2 - 1) * bounds,
        "goal": normalise_goal(torch.randn(batch, 7, generator=g)),
        "remaining": torch.randint(1, 21, (batch,), generator=g).float(),
        "reward": (torch.rand(batch, generator=g) < 0.1).float().unsqueeze(1),
        "done": (torch.rand(batch, generator=g) < 0.1).float().unsqueeze(1),
    }


class TD3Step:
    """Networks, targets and optimisers of one TD3 update with the goal auxiliary losses."""

    def __init__(self, trunk: TrunkConfig, polyak: float = 0.999):
        self.trunk = trunk
        self.actor, self.critic = Actor(trunk=trunk), Critic(trunk=trunk)
        self.actor_target, self.critic_target = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=3e-4)
        self.polyak = polyak

    def critic_step(self, b: dict, groups, next_groups) -> float:
        with torch.no_grad():
            next_action, _ = self.actor_target(b["next_points"], b["features"], b["remaining"] - 1, next_groups)
            next_action = losses.target_policy_smoothing(next_action, self.actor.action_scale)
            t = self.critic_target(b["next_points"], b["features"], next_action, b["remaining"] - 1, next_groups)
            y = losses.td3_target(b["reward"], b["done"], t.q1, t.q2)
        out = self.critic(b["points"], b["features"], b["action"], b["remaining"], groups)
        loss = losses.critic_loss(out.q1, out.q2, y, out.goal1, out.goal2, b["goal"])
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        return loss.item()

    def actor_step(self, b: dict, groups) -> float:
        action, goal = self.actor(b["points"], b["features"], b["remaining"], groups)
        self.critic.requires_grad_(False)  # Q1's gradient w.r.t. the action only: no weight grads
        try:
            q = self.critic.q1(b["points"], b["features"], action, b["remaining"], groups)
        finally:
            self.critic.requires_grad_(True)
        loss = losses.actor_loss(action, q_of_pred=q, action_expert=b["action"], goal_pred=goal, goal_target=b["goal"])
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.actor_opt.step()
        with torch.no_grad():
            for net, target in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
                for p, tp in zip(net.parameters(), target.parameters()):
                    tp.lerp_(p, 1.0 - self.polyak)
                for buf, tbuf in zip(net.buffers(), target.buffers()):  # BatchNorm statistics
                    tbuf.copy_(buf)
        return loss.item()

    def groups(self, b: dict):
        return sample_groups(b["points"], self.trunk), sample_groups(b["next_points"], self.trunk)


def _ms(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1e3


def time_inference(actors: dict[str, Callable], calls: int, warmup: int = 30, points: int = POINTS,
                   seed: int = 1) -> dict[str, list[float]]:
    """Batch-1 calls of each eval-mode actor (or its ``FusedActor``) under inference_mode, as
    a rollout makes them (sampling and grouping included); a new cloud every call, every
    actor called on it in turn so that the machine's drift touches each alike."""
    clouds = synthetic_batch(calls + warmup, points, seed)
    times: dict[str, list[float]] = {name: [] for name in actors}
    with torch.inference_mode():
        for i in range(calls + warmup):
            pts, feats = clouds["points"][i : i + 1], clouds["features"][i : i + 1]
            for name, actor in actors.items():
                ms = _ms(lambda: actor(pts, feats, clouds["remaining"][i : i + 1]))
                if i >= warmup:
                    times[name].append(ms)
    return times


def time_updates(step: TD3Step, batch: int, updates: int, warmup: int = 1) -> dict[str, list[float]]:
    """Per update: sampling of both states' groups, critic step, actor step (ms)."""
    b = synthetic_batch(batch, seed=2)
    step.actor.train(), step.critic.train()
    out: dict[str, list[float]] = {"groups": [], "critic": [], "actor": [], "update": []}
    for i in range(updates + warmup):
        t0 = time.perf_counter()
        groups, next_groups = step.groups(b)
        t1 = time.perf_counter()
        step.critic_step(b, groups, next_groups)
        t2 = time.perf_counter()
        step.actor_step(b, groups)
        t3 = time.perf_counter()
        if i >= warmup:
            for k, v in (("groups", t1 - t0), ("critic", t2 - t1), ("actor", t3 - t2), ("update", t3 - t0)):
                out[k].append(v * 1e3)
    return out


def synthetic_episode(steps: int, points: int, seed: int = 0) -> dict[str, np.ndarray]:
    """An episode of object-sized boxes of points (``synthetic_batch``'s), a tenth of them
    labelled hand, expert labels on three steps in four: cost does not depend on the values."""
    rng = np.random.default_rng(seed)
    return {"points": rng.uniform(-0.5, 0.5, (steps, points, 3)) * [0.1, 0.06, 0.03] + [0.0, 0.0, 0.3],
            "labels": (rng.random((steps, points)) < 0.1).astype(np.uint8), "remaining": np.linspace(1, 0, steps),
            "action": rng.uniform(-0.05, 0.05, (steps, 6)), "expert_action": rng.uniform(-0.05, 0.05, (steps, 6)),
            "has_expert": np.arange(steps) % 4 != 0, "goal": np.tile([1.0, 0, 0, 0, 0, 0, 0.1], (steps, 1)),
            "has_goal": np.ones(steps, bool), "goal_candidates": np.zeros((steps, GOAL_CANDIDATES, 7)),
            "goal_candidates_mask": np.zeros((steps, GOAL_CANDIDATES), bool), "reward": np.zeros(steps),
            "done": np.arange(steps) == steps - 1}


def time_bc_updates(policy, batch: int, updates: int, seed: int, steps: int = 1024) -> dict[str, list[float]]:
    """``Agent.bc_update`` (``OptimConfig`` defaults, batches of ``batch``) on replay batches of
    ``policy``'s input size: each batch with its stored indices, then without them (recomputed)."""
    from policy.training.agent import Agent
    from policy.training.config import OptimConfig

    optim = dataclasses.replace(OptimConfig(), batch_size=batch)
    n_points = policy.features.n_points
    buffer = ReplayBuffer(steps, n_points, policy.network.trunk)
    buffer.add_episode(synthetic_episode(steps, n_points, seed))
    group_keys = set(buffer.batch_group_keys)
    agent = Agent(policy, optim, torch.device("cpu"))
    rng = np.random.default_rng(seed)
    out: dict[str, list[float]] = {"stored": [], "computed": []}
    for i in range(updates + 1):  # the first of each is a warm-up
        drawn = buffer.sample(batch, rng)
        without = {k: v for k, v in drawn.items() if k not in group_keys}
        for name, b in (("stored", drawn), ("computed", without)):
            ms = _ms(lambda: agent.bc_update(b))
            if i:
                out[name].append(ms)
    return out


def bench_policy(trunk: Optional[TrunkConfig] = None, calls: int = 300, updates: int = 5,
                 batch: int = TRAIN_BATCH, threads: int = 2, seed: int = 0,
                 checkpoint: Optional[Path] = None, bc_updates: int = 10) -> dict:
    """The figures above; with ``checkpoint`` (a gaddpg ``policy.pt``) also that actor's
    inference at its own input size (object plus hand points), which the 1024-point figure
    does not cover when the policy sees the hand, and the BC update at that policy's sizes."""
    from app.bench.benches import stats
    from policy.gaddpg import GADDPGConfig, NetworkConfig, load_policy

    trunk = NetworkConfig().trunk if trunk is None else trunk  # the shipped policy's trunk
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(seed)
        step = TD3Step(trunk)
        actor = copy.deepcopy(step.actor).eval()
        inference = time_inference({"fused": FusedActor(actor), "module": actor}, calls)
        train = time_updates(step, batch, updates)
        policy_config = GADDPGConfig(network=NetworkConfig(trunk=trunk))  # the checkpoint's, given one
        if checkpoint is not None:
            shipped, policy_config = load_policy(checkpoint, torch.device("cpu"))
            shipped_points = policy_config.features.n_points
            shipped_inference = time_inference({"fused": FusedActor(shipped)}, calls, points=shipped_points)["fused"]
        bc = time_bc_updates(policy_config, batch, bc_updates, seed)
    finally:
        torch.set_num_threads(previous_threads)
    sizes = {"trunk": f"sa1 nsample {trunk.sa1.nsample} mlp {trunk.sa1.mlp}, sa2 nsample {trunk.sa2.nsample} "
                      f"mlp {trunk.sa2.mlp}, sa3 mlp {trunk.sa3.mlp}, fc {trunk.fc}, norm {trunk.norm}",
             "threads": threads}
    results = {
        "policy_actor_inference_ms": stats(
            inference["fused"], "ms", batch=1, points=POINTS, **sizes,
            module_median_ms=float(np.median(inference["module"])),
            note="the policy's actor call (FusedActor: eval-mode BatchNorm folded into the Linear layers), "
                 "sampling and grouping included; module_median_ms: the plain Actor module on the same clouds"),
        "policy_train_update_ms": stats(
            train["update"], "ms", batch=batch, points=POINTS, **sizes,
            critic_step_ms=float(torch.tensor(train["critic"]).median()),
            actor_step_ms=float(torch.tensor(train["actor"]).median()),
            sample_groups_ms=float(torch.tensor(train["groups"]).median()),
            note="one TD3 update: groups of s and s' once, critic step (targets, both twins, goal heads), "
                 "actor step through Q1 (BC + goal), Polyak targets"),
        "policy_bc_update_ms": stats(
            bc["stored"], "ms", batch=batch, points=policy_config.features.n_points,
            threads=threads, computed_groups_median_ms=float(np.median(bc["computed"])),
            note="the trainer's BC / DAgger update (Agent.bc_update) on replay batches with the indices the buffer "
                 "stored; computed_groups_median_ms: the same batches with sampling and grouping recomputed"),
    }
    if checkpoint is not None:
        results["policy_actor_inference_checkpoint_ms"] = stats(
            shipped_inference, "ms", batch=1, points=shipped_points, checkpoint=str(checkpoint), threads=threads,
            hand_points=policy_config.features.hand_points,
            note="the checkpoint's actor as the policy calls it (FusedActor) at its own input size, "
                 "sampling and grouping included")
    return results
