"""The grasp-score gate: when to close, as in GA-DDPG's real handover system (Wang et al., CoRL 2021, Sec. 4.3).

As in that system, the gripper closes when the grasp evaluator's score stays above
its threshold for ``consecutive_steps`` policy steps in a row, or when a fallback holds: the
policy's own cage test (object points between the fingers), or the step budget running out.

``CloseGate`` is the decision alone (scores and flags in, a decision out; pure, no network).
``ScoreGate`` adds the evaluator: the optional ``close_gate`` hook of a policy (the servo
baseline; the learned policy the same way). The policy keeps steering, runs its cage test and
hands it in; the gate says whether to close, with the score the policy puts in its Action.

The original system's fallbacks are unconditional; ``cage_min_score`` (off by default) lets
the score veto a cage close that it rates as hopeless, and the policy keeps approaching.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from policy.grasp_score import GraspScorer


@dataclasses.dataclass(frozen=True)
class GateConfig:
    threshold: float | None = None  # None: the threshold chosen on validation, stored with the weights
    consecutive_steps: int = 2  # the score must stay above the threshold this many policy steps
    cage_fallback: bool = True  # the policy's own cage test also closes
    cage_min_score: float | None = None  # ... only where the score is at least this (None: always)
    # step budget: close when at most this many policy steps remain (a grasp and the carry to
    # the goal take about 2 s, 14 steps of 0.15 s); None: no budget fallback
    budget_remaining_steps: int | None = 14

    def __post_init__(self):
        if self.consecutive_steps < 1:
            raise ValueError(f"gate: consecutive_steps must be >= 1, got {self.consecutive_steps}")
        if self.threshold is not None and not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"gate: threshold must be in [0, 1], got {self.threshold}")


@dataclasses.dataclass(frozen=True)
class GateDecision:
    close: bool
    reason: str  # "score", "cage", "budget", or "" (keep approaching)
    streak: int  # consecutive steps at or above the threshold so far
    score: float | None = None  # this step's grasp score (None: nothing to score)


class CloseGate:
    def __init__(self, config: GateConfig, threshold: float):
        self.config, self.threshold = config, threshold
        self.streak = 0

    def reset(self) -> None:
        self.streak = 0

    def step(self, score: float | None, cage: bool, remaining_steps: int | None) -> GateDecision:
        """One policy step. ``score`` None: nothing to score (no object points), which
        breaks a streak. A decision to close starts the count afresh for the next attempt."""
        c = self.config
        self.streak = self.streak + 1 if score is not None and score >= self.threshold else 0
        if self.streak >= c.consecutive_steps:
            reason = "score"
        elif c.cage_fallback and cage and (c.cage_min_score is None or (score is not None and score >= c.cage_min_score)):
            reason = "cage"
        elif c.budget_remaining_steps is not None and remaining_steps is not None \
                and remaining_steps <= c.budget_remaining_steps:
            reason = "budget"
        else:
            return GateDecision(False, "", self.streak, score)
        decision = GateDecision(True, reason, self.streak, score)
        self.streak = 0
        return decision


class ScoreGate:
    """The evaluator and the gate together: the hook a policy calls each step with its
    perception track and its own cage test (``ServoPolicy(close_gate=...)``)."""

    def __init__(self, scorer: GraspScorer, config: GateConfig = GateConfig()):
        self.scorer, self.config = scorer, config
        self.gate = CloseGate(config, scorer.threshold if config.threshold is None else config.threshold)

    @property
    def threshold(self) -> float:
        """The score at and above which this gate counts a step toward closing."""
        return self.gate.threshold

    def reset(self, seed: int) -> None:
        self.scorer.reset(seed)
        self.gate.reset()

    def decide(self, track, T_world_ee: np.ndarray, cage: bool, remaining_steps: int | None) -> GateDecision:
        """Close now? ``track``: the policy's perception track (world-frame object and hand
        points); ``cage``: the policy's own cage test. Ask only while the gripper is open."""
        score = None
        if track is not None and len(track.object_points):
            score = self.scorer.score(track.object_points, T_world_ee, track.hand_points)
        return self.gate.step(score, cage, remaining_steps)
