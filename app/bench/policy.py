"""``handover bench policy``: GA-DDPG network cost on this machine's CPU threads.

Three figures (Bench JSON entries): batch-1 actor inference at 1024 points in the form the
policy runs it (``policy/fused_actor.FusedActor``: BatchNorm folded; the plain ``Actor``
module beside it, timed on the same clouds, for the ratio); the trainer's TD3 update
(``Agent.td3_update``: target actor and critic on s', both Q heads and the goal head on s, and
on its delayed schedule the actor step through Q1 with the BC and goal losses and the target
updates) per update over whole policy-delay cycles, beside the same update with the critic's
other fusion of the action; and the trainer's BC / DAgger update
(``Agent.bc_update``) on the same replay batches, with the indices the buffer stored and,
on the same batches, recomputed.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from policy.fused_actor import FusedActor
from policy.networks import FUSIONS, Actor
from policy.pointnet import TrunkConfig
from policy.training.config import OptimConfig
from policy.training.replay import GOAL_CANDIDATES, ReplayBuffer

POINTS = 1024
TRAIN_BATCH = 128  # the shipped recipe's batch_size (GA-DDPG's paper: 250)


def synthetic_clouds(batch: int, points: int = POINTS, seed: int = 0) -> dict:
    """Clouds of an object-sized box 0.3 m in front of the hand, flag channel 0, and remaining
    steps: cost does not depend on the values."""
    g = torch.Generator().manual_seed(seed)
    cloud = (torch.rand(batch, points, 3, generator=g) - 0.5) * torch.tensor([0.1, 0.06, 0.03]) + torch.tensor([0.0, 0.0, 0.3])
    return {"points": cloud, "features": torch.zeros(batch, points, 1),
            "remaining": torch.randint(1, 21, (batch,), generator=g).float()}


def _ms(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1e3


def time_inference(actors: dict[str, Callable], calls: int, warmup: int = 30, points: int = POINTS,
                   seed: int = 1) -> dict[str, list[float]]:
    """Batch-1 calls of each eval-mode actor (or its ``FusedActor``) under inference_mode, as
    a rollout makes them (sampling and grouping included); a new cloud every call, every
    actor called on it in turn so that the machine's drift touches each alike."""
    clouds = synthetic_clouds(calls + warmup, points, seed)
    times: dict[str, list[float]] = {name: [] for name in actors}
    with torch.inference_mode():
        for i in range(calls + warmup):
            pts, feats = clouds["points"][i : i + 1], clouds["features"][i : i + 1]
            for name, actor in actors.items():
                ms = _ms(lambda: actor(pts, feats, clouds["remaining"][i : i + 1]))
                if i >= warmup:
                    times[name].append(ms)
    return times


def synthetic_episode(steps: int, points: int, seed: int = 0) -> dict[str, np.ndarray]:
    """An episode of object-sized boxes of points (``synthetic_clouds``'), a tenth of them
    labelled hand, expert labels on three steps in four: cost does not depend on the values."""
    rng = np.random.default_rng(seed)
    return {"points": rng.uniform(-0.5, 0.5, (steps, points, 3)) * [0.1, 0.06, 0.03] + [0.0, 0.0, 0.3],
            "labels": (rng.random((steps, points)) < 0.1).astype(np.uint8), "remaining": np.linspace(1, 0, steps),
            "action": rng.uniform(-0.05, 0.05, (steps, 6)), "expert_action": rng.uniform(-0.05, 0.05, (steps, 6)),
            "has_expert": np.arange(steps) % 4 != 0, "goal": np.tile([1.0, 0, 0, 0, 0, 0, 0.1], (steps, 1)),
            "has_goal": np.ones(steps, bool), "goal_candidates": np.zeros((steps, GOAL_CANDIDATES, 7)),
            "goal_candidates_mask": np.zeros((steps, GOAL_CANDIDATES), bool), "reward": np.zeros(steps),
            "done": np.arange(steps) == steps - 1}


def replay_batches(policy, batch: int, count: int, seed: int, steps: int = 1024) -> tuple[list[dict], set[str]]:
    """``count`` batches of ``batch`` from a replay buffer of one synthetic episode at ``policy``'s
    input size, with the sampling and grouping indices it stored, and the names of those keys."""
    n_points = policy.features.n_points
    buffer = ReplayBuffer(steps, n_points, policy.network.trunk)
    buffer.add_episode(synthetic_episode(steps, n_points, seed))
    rng = np.random.default_rng(seed)
    return [buffer.sample(batch, rng) for _ in range(count)], set(buffer.batch_group_keys)


def time_bc_updates(policy, batches: list[dict], group_keys: set[str]) -> dict[str, list[float]]:
    """``Agent.bc_update`` (``OptimConfig`` defaults) on each batch with its stored indices
    (``stored``) and without them (``computed``); the first batch a warm-up."""
    from policy.training.agent import Agent

    agent = Agent(policy, dataclasses.replace(OptimConfig(), batch_size=len(batches[0]["action"])), torch.device("cpu"))
    out: dict[str, list[float]] = {"stored": [], "computed": []}
    for i, drawn in enumerate(batches):
        without = {k: v for k, v in drawn.items() if k not in group_keys}
        for name, b in (("stored", drawn), ("computed", without)):
            ms = _ms(lambda: agent.bc_update(b))
            if i:
                out[name].append(ms)
    return out


def time_td3_updates(policy, batches: list[dict]) -> dict[str, list[float]]:
    """``Agent.td3_update`` (``OptimConfig`` defaults, the Q term on), a policy-delay cycle of
    updates on each batch, the first cycle a warm-up: ``cycle`` each cycle's time per update,
    ``critic`` and ``actor`` the single updates without and with the actor step."""
    from policy.training.agent import Agent

    optim = dataclasses.replace(OptimConfig(), batch_size=len(batches[0]["action"]))
    agent = Agent(policy, optim, torch.device("cpu"))
    out: dict[str, list[float]] = {"cycle": [], "critic": [], "actor": []}
    for i, drawn in enumerate(batches):
        cycle = []
        for _ in range(optim.policy_delay):
            actor_steps = agent.updates % optim.policy_delay == 0
            cycle.append(_ms(lambda b=drawn: agent.td3_update(b, use_q=True)))
            if i:
                out["actor" if actor_steps else "critic"].append(cycle[-1])
        if i:
            out["cycle"].append(float(np.mean(cycle)))
    return out


def bench_policy(trunk: Optional[TrunkConfig] = None, calls: int = 300, updates: int = 10,
                 batch: int = TRAIN_BATCH, threads: int = 2, seed: int = 0,
                 checkpoint: Optional[Path] = None) -> dict:
    """The figures above; with ``checkpoint`` (a gaddpg ``policy.pt``) also that actor's
    inference at its own input size (object plus hand points), which the 1024-point figure
    does not cover when the policy sees the hand, and the updates at that policy's sizes."""
    from app.bench.benches import stats
    from policy.gaddpg import GADDPGConfig, NetworkConfig, load_policy

    trunk = NetworkConfig().trunk if trunk is None else trunk  # the shipped policy's trunk
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(seed)
        actor = Actor(trunk=trunk).eval()
        inference = time_inference({"fused": FusedActor(actor), "module": actor}, calls)
        policy_config = GADDPGConfig(network=NetworkConfig(trunk=trunk))  # the checkpoint's, given one
        if checkpoint is not None:
            shipped, policy_config = load_policy(checkpoint, torch.device("cpu"))
            shipped_points = policy_config.features.n_points
            shipped_inference = time_inference({"fused": FusedActor(shipped)}, calls, points=shipped_points)["fused"]
        batches, group_keys = replay_batches(policy_config, batch, updates + 1, seed)
        bc = time_bc_updates(policy_config, batches, group_keys)
        td3 = time_td3_updates(policy_config, batches)
        other_fusion = next(f for f in FUSIONS if f != policy_config.network.critic_fusion)
        td3_other = time_td3_updates(dataclasses.replace(policy_config, network=dataclasses.replace(
            policy_config.network, critic_fusion=other_fusion)), batches[: max(2, len(batches) // 2)])
    finally:
        torch.set_num_threads(previous_threads)
    sizes = {"trunk": f"sa1 nsample {trunk.sa1.nsample} mlp {trunk.sa1.mlp}, sa2 nsample {trunk.sa2.nsample} "
                      f"mlp {trunk.sa2.mlp}, sa3 mlp {trunk.sa3.mlp}, fc {trunk.fc}, norm {trunk.norm}",
             "threads": threads}
    update_sizes = {"batch": batch, "points": policy_config.features.n_points, "threads": threads}
    results = {
        "policy_actor_inference_ms": stats(
            inference["fused"], "ms", batch=1, points=POINTS, **sizes,
            module_median_ms=float(np.median(inference["module"])),
            note="the policy's actor call (FusedActor: eval-mode BatchNorm folded into the Linear layers), "
                 "sampling and grouping included; module_median_ms: the plain Actor module on the same clouds"),
        "td3_update": stats(
            td3["cycle"], "ms", **update_sizes, critic_fusion=policy_config.network.critic_fusion,
            policy_delay=OptimConfig().policy_delay,
            critic_only_median_ms=float(np.median(td3["critic"])),
            with_actor_median_ms=float(np.median(td3["actor"])),
            **{f"{other_fusion}_fusion_median_ms": float(np.median(td3_other["cycle"]))},
            note="the trainer's TD3 update (Agent.td3_update, Q term on) on replay batches with stored indices, "
                 "per update over each policy-delay cycle: target actor and critic on s', both Q heads and the goal "
                 "head on s, and on the delayed schedule the actor step through Q1 (BC + goal) and the targets; "
                 "critic_only / with_actor: the single updates without and with the actor step; "
                 "<other>_fusion: the same with the critic's other fusion of the action (policy.networks.Critic)"),
        "policy_bc_update_ms": stats(
            bc["stored"], "ms", **update_sizes, computed_groups_median_ms=float(np.median(bc["computed"])),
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
