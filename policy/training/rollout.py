"""Training rollouts: one handover trial whose policy steps are recorded for the replay buffers.

Two behaviours share one recorder:

* ``expert``: a demonstration. The expert acts, its action executed with DART noise (some
  steps perturbed, then it re-plans from wherever it ended up); the clean action is the label.
* ``learner``: the actor acts (after 0..k expert steps, the expert-initialised start), with
  exploration noise in the td3 phase; the expert re-plans from every learner state and its
  first action and goal are the labels (DAgger).
* ``hindsight``: the actor acts on an object no expert sees; if the trial succeeds, the hand
  pose at which the final attempt closed is the goal label of each of that attempt's states,
  in the state's hand frame (``T_t^-1 T_T``, paper section 3.4); no action labels.

Every step records the policy input (perception on the camera frames, as at inference), the
executed action, the expert's action and goal. The reward is sparse and comes from the trial's
outcome as the judge saw it: 1 on the closing step of the final attempt of a successful trial.
An episode is one grasp attempt: it ends when the gripper closes or the trial ends.
"""

from __future__ import annotations

import dataclasses
import signal
import time
import traceback
from pathlib import Path

import numpy as np
import torch

from core.interface import Action, Observation
from core.transforms import invert, point_matching_distance, quat_from_rotation
from policy.gaddpg import GADDPGConfig, GADDPGPolicy, PolicyObserver, load_policy
from policy.training.replay import GOAL_CANDIDATES
from sim_handover.expert import ExpertPlanner
from sim_handover.objects import resolve_object
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner, build_world


@dataclasses.dataclass(frozen=True)
class RolloutJob:
    """Everything a worker needs for one rollout; picklable."""

    key: TrialKey
    behaviour: str  # expert | learner
    policy: GADDPGConfig
    trial: TrialConfig
    actor_path: str | None = None  # learner weights (written by the trainer each iteration)
    dart: tuple[float, float, float] = (0.0, 0.0, 0.0)  # probability, translation m, rotation rad
    noise: tuple[float, float] = (0.0, 0.0)  # learner exploration, uniform: translation m, rotation rad
    expert_steps: int = 0  # learner rollouts: the expert acts for this many first steps
    # learner rollouts: a successful trial's final attempt takes the grasp it closed at as its
    # states' goal labels, in place of the expert's (hindsight relabelling, paper section 3.4)
    hindsight_goals: bool = False
    safety_layer: bool = True  # through the safety stage `handover trials` evaluates with

    def __post_init__(self):
        if self.behaviour not in ("expert", "learner", "hindsight"):
            raise ValueError(f"behaviour must be expert, learner or hindsight, got {self.behaviour!r}")
        if self.behaviour != "expert" and self.actor_path is None:
            raise ValueError(f"a {self.behaviour} rollout needs actor_path")


@dataclasses.dataclass
class RolloutResult:
    key: TrialKey
    behaviour: str
    outcome: str  # the judge's outcome, or "error"
    episode: dict[str, np.ndarray]  # replay fields (policy.training.replay), one row per recorded step
    goal_error_m: float | None  # learner goal head vs the expert's goal, mean point-matching distance
    cpu_s: float  # CPU time of the rollout in its worker (load-independent cost)
    error: str | None = None


def _goal_vector(T_ee_goal: np.ndarray) -> np.ndarray:
    return np.concatenate([quat_from_rotation(T_ee_goal[:3, :3]), T_ee_goal[:3, 3]])


def _uniform_noise(rng: np.random.Generator, translation: float, rotation: float) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, 6) * np.array([translation] * 3 + [rotation] * 3)


class RecordingPolicy:
    """Acts as the job's behaviour and records every approach step."""

    needs_camera = True

    def __init__(self, job: RolloutJob, learner: GADDPGPolicy | None):
        self.job = job
        self.name = f"record-{job.behaviour}"
        self.learner = learner
        self.observer = learner.observer if learner is not None else PolicyObserver(job.policy)
        self.expert = ExpertPlanner(job.trial.expert)
        self.bound = job.policy.network.bounds.scale().double().numpy()
        self.reset(job.key.trial_seed)

    def reset(self, seed: int) -> None:
        self.observer.reset(seed)
        self.expert.reset(seed)
        self.rng = np.random.default_rng([seed, 1])
        self.steps: list[dict] = []
        self.goal_errors: list[float] = []
        self.approach_steps = 0

    def act(self, obs: Observation) -> Action:
        seen = self.observer.observe(obs)
        if self.job.behaviour == "hindsight":
            return self._act_alone(seen, obs)
        # the expert plans with the same step budget the learner sees
        label = self.expert.act(dataclasses.replace(obs, remaining_steps=seen.remaining))
        if obs.gripper_closed or seen.input is None:
            # fingers closing, or perception not ready: not a learned step, not recorded; the
            # learner does what it would do at inference
            return label if self.learner is None else self.learner.respond(seen, obs)
        expert_turn = self.job.behaviour == "expert" or self.approach_steps < self.job.expert_steps
        self.approach_steps += 1
        if expert_turn:
            executed = label
            p, dt, dr = self.job.dart
            if not label.close and self.rng.random() < p:
                noisy = np.clip(label.delta + _uniform_noise(self.rng, dt, dr), -self.bound, self.bound)
                executed = Action(noisy, close=False, T_ee_goal=label.T_ee_goal)
        if self.learner is not None:
            delta, goal = self.learner.predict(seen.input)
            if label.T_ee_goal is not None:
                self.goal_errors.append(point_matching_distance(goal, label.T_ee_goal))
            if not expert_turn:
                delta = np.clip(delta + _uniform_noise(self.rng, *self.job.noise), -self.bound, self.bound)
                executed = self.learner.decide(seen, obs, delta, goal)
        self._record(seen, obs, executed, label if label.T_ee_goal is not None else None)
        return executed

    def _act_alone(self, seen, obs: Observation) -> Action:
        """A hindsight step: the learner (with exploration noise) and no expert at all."""
        if obs.gripper_closed or seen.input is None:
            return self.learner.respond(seen, obs)
        delta, goal = self.learner.predict(seen.input)
        delta = np.clip(delta + _uniform_noise(self.rng, *self.job.noise), -self.bound, self.bound)
        executed = self.learner.decide(seen, obs, delta, goal)
        self._record(seen, obs, executed, None)
        return executed

    def _goal_candidates(self, obs: Observation, label: Action | None) -> tuple[np.ndarray, np.ndarray]:
        """The candidate grasps nearest the hand, in the hand frame, where the expert planned."""
        candidates = np.zeros((GOAL_CANDIDATES, 7), np.float32)
        mask = np.zeros(GOAL_CANDIDATES, bool)
        if label is not None:
            T_ee_world = invert(obs.T_world_ee)
            for i, grasp in enumerate(self.expert.nearest_grasps(obs, GOAL_CANDIDATES)):
                candidates[i], mask[i] = _goal_vector(T_ee_world @ grasp), True
        return candidates, mask

    def _record(self, seen, obs: Observation, executed: Action, label: Action | None) -> None:
        """One approach step: the policy input, the executed action and, if the expert planned
        from this state, its action and goal (and the grasps near it) as labels (the hand pose
        for hindsight goals)."""
        candidates, candidates_mask = self._goal_candidates(obs, label)
        self.steps.append({
            "points": seen.input.points, "labels": seen.input.labels, "remaining": seen.input.remaining,
            "action": np.asarray(executed.delta, np.float32),
            "expert_action": np.asarray(label.delta if label else np.zeros(6), np.float32),
            "has_expert": label is not None, "goal": _goal_vector(label.T_ee_goal) if label else np.zeros(7),
            "has_goal": label is not None, "goal_candidates": candidates,
            "goal_candidates_mask": candidates_mask,
            "close": bool(executed.close), "T_world_ee": np.array(obs.T_world_ee),
        })

    def _final_attempt(self) -> int:
        """Index of the first step of the last attempt (the steps after the last earlier close)."""
        last_close = len(self.steps) - 1
        return max((i + 1 for i, st in enumerate(self.steps[:last_close]) if st["close"]), default=0)

    def _relabel_hindsight(self) -> None:
        """The final attempt's states get the grasp it closed at as their goal."""
        T_close = self.steps[-1]["T_world_ee"]
        for st in self.steps[self._final_attempt():]:
            st["goal"], st["has_goal"] = _goal_vector(invert(st["T_world_ee"]) @ T_close), True

    def episode(self, success: bool) -> dict[str, np.ndarray]:
        """The recorded steps as replay fields: done at every close and at the end, reward 1
        on the last step of a successful trial (its final, successful attempt), ``success`` on
        every step of that attempt; a successful hindsight trial's final attempt (a learner's
        too, with ``hindsight_goals``) gets its goals from where it closed."""
        n = len(self.steps)
        relabel = self.job.behaviour == "hindsight" or (self.job.behaviour == "learner" and self.job.hindsight_goals)
        if n and success and relabel:
            self._relabel_hindsight()
        fields = ("points", "labels", "remaining", "action", "expert_action", "has_expert", "goal", "has_goal",
                  "goal_candidates", "goal_candidates_mask")
        episode = {k: np.array([s[k] for s in self.steps]) for k in fields} if n else {}
        done = np.array([s["close"] for s in self.steps], dtype=bool)
        reward = np.zeros(n, np.float32)
        succeeded = np.zeros(n, bool)
        if n:
            done[-1] = True
            reward[-1] = float(success)
            succeeded[self._final_attempt():] = success
        episode["done"], episode["reward"], episode["success"] = done, reward, succeeded
        return episode


_ACTOR_CACHE: dict[tuple[str, int], GADDPGPolicy] = {}


def _learner(job: RolloutJob) -> GADDPGPolicy:
    """The learner of this job's weights file, loaded once per worker and file version."""
    path = Path(job.actor_path)
    key = (str(path), path.stat().st_mtime_ns)
    if key not in _ACTOR_CACHE:
        _ACTOR_CACHE.clear()
        actor, config = load_policy(path, torch.device("cpu"))
        _ACTOR_CACHE[key] = GADDPGPolicy(actor, config, torch.device("cpu"))
    return _ACTOR_CACHE[key]


def run_rollout(job: RolloutJob) -> RolloutResult:
    """One recorded trial; an exception becomes an ``error`` result instead of killing the run."""
    start = time.process_time()
    try:
        learner = _learner(job) if job.behaviour != "expert" else None
        recorder = RecordingPolicy(job, learner)
        to_joints = None
        if job.safety_layer:
            from sim_handover.trial.lockstep import LockstepSafety  # the evaluation's robot side, in training too

            to_joints = LockstepSafety()
        result = TrialRunner(job.key, recorder, job.trial, model=resolve_object(job.key.object),
                             to_joints=to_joints).run()
        errors = recorder.goal_errors
        return RolloutResult(job.key, job.behaviour, result.outcome, recorder.episode(result.outcome == "success"),
                             float(np.mean(errors)) if errors else None, time.process_time() - start)
    except Exception:
        return RolloutResult(job.key, job.behaviour, "error", {}, None, time.process_time() - start,
                             traceback.format_exc())


def holdable(name: str, trial: TrialConfig) -> bool:
    """Whether a person can offer the object at all (some grip leaves the robot a grasp);
    some pool objects are covered by the hand whichever way it holds them."""
    try:
        world, _ = build_world(TrialKey(name, "middle", 0, 0), trial, model=resolve_object(name))
    except ValueError:
        return False
    world.close()
    return True


def worker_init() -> None:
    torch.set_num_threads(1)  # one core per rollout process; the trainer keeps its own threads
    # the trainer's SIGTERM handler unwinds the trainer; a worker just ends (the pool terminates it so)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
