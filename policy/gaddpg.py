"""``gaddpg``: the learned GA-DDPG policy on perception output (paper section 3).

Each step: perception on the new frames, the object points in the current hand frame
(``policy.features``), the actor's delta pose (clipped to the action bounds) and grasp goal.
Closing is not learned: the cage test of the original system, or the goal head saying the
hand is at the grasp with a few points caged, or the attempt's step budget running out; with a
grasp-score gate (``gaddpg+gate``) the gate decides, those rules its cage fallback. With a
final approach (``final_approach_steps``) a cage or budget close first steps toward the predicted
grasp while that is still ahead. While the fingers close it steps toward the predicted grasp (the
trial limits that motion).

Inference only: imports no simulator internals beyond the observation types.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path

import numpy as np
import torch

from core.interface import Action, Observation
from core.transforms import delta_from_pose, make_pose
from perception.pipeline import PerceptionConfig, Track
from policy.cage import cage_count
from policy.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from policy.features import FeatureConfig, PolicyInput, aggregated_object_points, label_channels, policy_input
from policy.fused_actor import FusedActor
from policy.networks import ActionBounds, Actor, Critic
from policy.perceive import PerceptionFeed
from policy.pointnet import TrunkConfig

CHECKPOINT_SCHEMA = "handover.gaddpg/1"


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    trunk: TrunkConfig = TrunkConfig()
    hidden: tuple[int, ...] = (256, 256)
    bounds: ActionBounds = ActionBounds()
    # where the critic takes the action (policy.networks.Critic): "points", tiled on SA1's points
    # (the released code), or "features", beside its trunk's state feature (one trunk pass per state)
    critic_fusion: str = "points"


@dataclasses.dataclass(frozen=True)
class GADDPGConfig:
    """Everything inference needs besides the weights; stored in every checkpoint."""

    features: FeatureConfig = FeatureConfig()
    network: NetworkConfig = NetworkConfig()
    perception: PerceptionConfig = PerceptionConfig()
    cage_points: int = 25  # of 1024 object points between the fingers: close
    cage_points_at_goal: int = 6  # ... or this many once the goal head puts the hand at the grasp
    at_goal_m: float = 0.012
    # the attempt's step budget ran out with fewer points than this caged: closing would grasp
    # air and cost the fingers' close and reopen, so a new attempt starts instead (while the
    # trial has steps left)
    cage_points_at_budget_end: int = 0
    # a cage or budget close with the goal head's grasp still more than at_goal_m ahead first steps
    # toward that grasp, at most this many steps per attempt: the fingers would otherwise close
    # short of it (drops in the trace are closes 1-2 cm short of the predicted grasp)
    final_approach_steps: int = 0


def build_actor(config: GADDPGConfig) -> Actor:
    n = config.network
    return Actor(config.features.point_channels, n.trunk, n.bounds, n.hidden)


def build_critic(config: GADDPGConfig) -> Critic:
    n = config.network
    return Critic(config.features.point_channels, n.trunk, n.bounds, n.hidden, fusion=n.critic_fusion)


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def network_inputs(points: np.ndarray, labels: np.ndarray, remaining, features: FeatureConfig,
                   device: torch.device) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """Batched arrays ``(B, N, 3)``, ``(B, N)``, ``(B,)`` -> the networks' tensors."""
    pts = torch.as_tensor(np.asarray(points, dtype=np.float32), device=device)
    channels = None
    if features.point_channels:
        channels = torch.as_tensor(label_channels(np.asarray(labels), features), device=device)
    rem = torch.as_tensor(np.asarray(remaining, dtype=np.float32), device=device)
    return pts, channels, rem


def goal_pose(goal: np.ndarray) -> np.ndarray:
    """7-d goal ``[qw, qx, qy, qz, tx, ty, tz]`` -> 4x4 pose."""
    return make_pose(goal[4:7], goal[:4] / max(np.linalg.norm(goal[:4]), 1e-9))


class AttemptBudget:
    """Steps left in the current grasp attempt, and its final-approach steps taken; a new
    attempt starts when the gripper reopens."""

    def __init__(self, horizon_steps: int):
        self.horizon_steps = horizon_steps
        self.reset()

    def reset(self) -> None:
        self.steps = 0
        self.final_approach_steps = 0
        self._was_closed = False

    def tick(self, obs: Observation) -> int:
        """Remaining steps at this observation (then counts it, unless the gripper is closing)."""
        if self._was_closed and not obs.gripper_closed:
            self.steps = 0
            self.final_approach_steps = 0
        self._was_closed = obs.gripper_closed
        remaining = min(max(self.horizon_steps - self.steps, 0), obs.remaining_steps)
        if not obs.gripper_closed:
            self.steps += 1
        return remaining


@dataclasses.dataclass
class Observed:
    track: Track | None
    remaining: int
    input: PolicyInput | None  # None while perception has no track
    # the world-frame object points the policy acts on: the track's, or aggregated over its
    # last frames (FeatureConfig.aggregate_frames); None with the input
    object_points: np.ndarray | None


class PolicyObserver:
    """Observation -> policy input: perception on the frames, the attempt budget, the features."""

    def __init__(self, config: GADDPGConfig):
        self.config = config
        self.feed = PerceptionFeed(config.perception, history_frames=config.features.aggregate_frames)
        self.budget = AttemptBudget(config.features.horizon_steps)
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self.feed.reset(seed)
        self.budget.reset()
        self.rng = np.random.default_rng(seed)

    def observe(self, obs: Observation) -> Observed:
        track = self.feed.update(obs.frames)
        remaining = self.budget.tick(obs)
        if track is None:
            return Observed(None, remaining, None, None)
        features = self.config.features
        points = aggregated_object_points(self.feed.history, features.n_object_points, self.rng)
        x = policy_input(points, obs.T_world_ee, remaining, features, self.rng,
                         hand_points_world=track.hand_points, object_velocity_world=track.velocity)
        return Observed(track, remaining, x, points)


class GADDPGPolicy:
    name = "gaddpg"
    needs_camera = True

    def __init__(self, actor: Actor, config: GADDPGConfig = GADDPGConfig(), device: torch.device | None = None,
                 checkpoint: str | None = None, close_gate=None):
        self.config = config
        self.device = device or default_device()
        self.actor = actor.to(self.device).eval()
        # the same function with BatchNorm folded and fewer ops (policy/fused_actor.py): about half
        # the plain module's time a call (`handover bench policy`: policy_actor_inference_ms against
        # its module_median_ms); LayerNorm has no fold, so it runs as is
        self.network = FusedActor(self.actor) if self.actor.trunk.config.norm != "layer" else self.actor
        self.observer = PolicyObserver(config)
        self.checkpoint = checkpoint
        # optional grasp-score gate (policy/grasp_gate.ScoreGate): it decides when to close, the
        # close rules below (cage, at the goal) as its cage fallback; without it those rules close
        self.close_gate = close_gate
        if close_gate is not None:
            self.name = "gaddpg+gate"

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: torch.device | None = None, close_gate=None) -> "GADDPGPolicy":
        actor, config = load_policy(path, device)
        return cls(actor, config, device, checkpoint=str(path), close_gate=close_gate)

    def reset(self, seed: int) -> None:
        self.observer.reset(seed)
        if self.close_gate is not None:
            self.close_gate.reset(seed)

    def observe_track(self, track: Track) -> None:
        """A track from the live perception node in place of the policy's own perception."""
        self.observer.feed.observe(track)

    @torch.no_grad()
    def predict(self, x: PolicyInput) -> tuple[np.ndarray, np.ndarray]:
        """The actor's delta ``(6,)`` and grasp goal (4x4, relative to the current hand)."""
        pts, channels, rem = network_inputs(x.points[None], x.labels[None], [x.remaining], self.config.features,
                                            self.device)
        action, goal = self.network(pts, channels, rem)
        return action[0].double().cpu().numpy(), goal_pose(goal[0].double().cpu().numpy())

    def decide(self, seen: Observed, obs: Observation, delta: np.ndarray, T_ee_goal: np.ndarray) -> Action:
        c = self.config
        bound = c.network.bounds.scale().double().numpy()
        if obs.gripper_closed:  # fingers closing: follow the grasp (the trial limits this motion)
            return Action(np.clip(delta_from_pose(T_ee_goal), -bound, bound), T_ee_goal=T_ee_goal)
        caged = cage_count(seen.object_points, obs.T_world_ee)
        goal_distance = np.linalg.norm(T_ee_goal[:3, 3])
        at_goal = goal_distance < c.at_goal_m and caged >= c.cage_points_at_goal
        # what the cage fallback would close for: points between the fingers, or the goal head
        cage_reason = "cage" if caged >= c.cage_points else "at_goal" if at_goal else None
        out_of_budget = seen.remaining == 0
        if out_of_budget and caged < c.cage_points_at_budget_end and obs.remaining_steps > 0:
            self.observer.budget.reset()  # far from the object: a new attempt rather than a close on air
            out_of_budget = False
        score, reason = None, None
        if self.close_gate is not None:
            decision = self.close_gate.decide(seen.track, obs.T_world_ee, cage_reason is not None, obs.remaining_steps)
            score = decision.score
            if decision.close:
                reason = cage_reason if decision.reason == "cage" else decision.reason
        else:
            reason = cage_reason
        if reason is None and out_of_budget:
            reason = "budget"
        budget = self.observer.budget
        if (reason in ("cage", "budget") and goal_distance >= c.at_goal_m
                and budget.final_approach_steps < c.final_approach_steps and obs.remaining_steps > 1):
            budget.final_approach_steps += 1
            return Action(np.clip(delta_from_pose(T_ee_goal), -bound, bound), close=False, T_ee_goal=T_ee_goal,
                          grasp_score=score)
        if reason is not None:
            return Action(np.zeros(6), close=True, T_ee_goal=T_ee_goal, grasp_score=score, close_reason=reason)
        return Action(np.clip(delta, -bound, bound), close=False, T_ee_goal=T_ee_goal, grasp_score=score)

    def respond(self, seen: Observed, obs: Observation) -> Action:
        """The action for an observed step: hold still until perception has a track."""
        if seen.input is None:
            return Action(np.zeros(6))
        delta, T_ee_goal = self.predict(seen.input)
        return self.decide(seen, obs, delta, T_ee_goal)

    def act(self, obs: Observation) -> Action:
        return self.respond(self.observer.observe(obs), obs)


# ------------------------------------------------------------------ checkpoint (actor + config, policy.checkpoint)


def config_from_dict(cls, table: dict):
    """Rebuild a nested frozen dataclass from its ``dataclasses.asdict`` form."""
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        if f.name not in table:
            continue
        hint, value = hints[f.name], table[f.name]
        target = hint
        if typing.get_origin(hint) in (typing.Union, types.UnionType):  # X | None: the X
            target = next(a for a in typing.get_args(hint) if a is not type(None))
        if dataclasses.is_dataclass(target) and isinstance(value, dict):
            value = config_from_dict(target, value)
        elif typing.get_origin(target) is tuple and isinstance(value, (list, tuple)):
            value = tuple(value)
        values[f.name] = value
    return cls(**values)


def save_policy(path: str | Path, actor: Actor, config: GADDPGConfig, meta: dict | None = None) -> None:
    """Atomically write the inference checkpoint: actor weights, the policy config, meta."""
    save_checkpoint(path, {"actor": actor}, {"schema": CHECKPOINT_SCHEMA, **dataclasses.asdict(config)}, meta or {})


def load_policy(path: str | Path, device: torch.device | None = None) -> tuple[Actor, GADDPGConfig]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such gaddpg checkpoint (train one with `handover train --config ...`)")
    checkpoint = load_checkpoint(path)
    table = dict(checkpoint.config)
    if table.pop("schema", None) != CHECKPOINT_SCHEMA or "actor" not in checkpoint.state_dicts:
        raise CheckpointError(f"{path}: not a {CHECKPOINT_SCHEMA} policy (no gaddpg config and actor)")
    config = config_from_dict(GADDPGConfig, table)
    actor = build_actor(config)
    try:
        actor.load_state_dict(checkpoint.state_dicts["actor"])
    except RuntimeError as e:
        raise CheckpointError(f"{path}: the actor does not fit its saved weights: {e}") from e
    return actor.to(device or default_device()).eval(), config
