"""Policy names usable on the command line (README.md, "Policies"): ``expert``, ``servo``, ``gaddpg`` (the
shipped checkpoint), or the path of any gaddpg checkpoint (``*.pt``);
``servo+gate`` and ``gaddpg+gate`` close by the shipped grasp-score gate (policy/grasp_gate.py)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

from core.errors import PolicyError
from core.interface import Policy
from perception.pipeline import PerceptionConfig
from policy.servo import ServoConfig, ServoPolicy
from sim_handover.expert import ExpertConfig, ExpertPlanner

if TYPE_CHECKING:  # the gate's module loads torch: only where a +gate policy is made
    from policy.grasp_gate import GateConfig

POLICY_NAMES = ("expert", "servo", "gaddpg", "servo+gate", "gaddpg+gate")
#: Policies that read the simulator's truth, which no wire carries: live, they run inside the simulator node.
PRIVILEGED_POLICIES = ("expert",)
# what `handover train --out checkpoints/gaddpg` writes and `--policy gaddpg` loads
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "gaddpg" / "policy.pt"


def is_policy(name: str) -> bool:
    return name in POLICY_NAMES or name.endswith(".pt")


def checkpoint_of(name: str) -> str | None:
    """The checkpoint file a policy name stands for (None for the non-learned policies)."""
    if name in ("gaddpg", "gaddpg+gate"):
        return str(DEFAULT_CHECKPOINT)
    return name if name.endswith(".pt") else None


def make_policy(name: str, expert: ExpertConfig = ExpertConfig(), gate_overrides: dict | None = None) -> Policy:
    """The policy of a name; ``expert`` configures the privileged planner (the trial configuration's);
    ``gate_overrides``: fields of a ``+gate`` policy's own ``GateConfig`` (``gate_config``) to replace."""
    if name == "expert":
        return ExpertPlanner(expert)
    if name == "servo":
        return ServoPolicy()
    if name == "servo+gate":
        return ServoPolicy(close_gate=_shipped_gate(name, gate_overrides))
    checkpoint = checkpoint_of(name)
    if checkpoint is not None:
        import torch

        from policy.gaddpg import GADDPGPolicy

        close_gate = _shipped_gate(name, gate_overrides) if name == "gaddpg+gate" else None
        try:  # batch-1 inference: the CPU, also in forked trial workers
            return GADDPGPolicy.from_checkpoint(checkpoint, device=torch.device("cpu"), close_gate=close_gate)
        except (FileNotFoundError, ValueError) as e:
            raise PolicyError(f"policy {name!r}: {e}") from None
    raise PolicyError(f"unknown policy {name!r}; available: {', '.join(POLICY_NAMES)} or a checkpoint path (*.pt)")


def perception_of(name: str) -> PerceptionConfig:
    """How a policy perceives: a checkpoint's stored perception config (what its training rollouts
    saw), the servo's own; the live perception node runs this, so that tracks reach the policy node
    made as the policy's own perception makes them in lock-step trials."""
    checkpoint = checkpoint_of(name)
    if checkpoint is None:
        return ServoConfig().perception if name.startswith("servo") else PerceptionConfig()
    from policy.gaddpg import load_policy

    try:
        return load_policy(checkpoint)[1].perception
    except (FileNotFoundError, ValueError) as e:
        raise PolicyError(f"policy {name!r}: {e}") from None


def gate_config(name: str) -> GateConfig:
    """The gate a ``+gate`` policy closes by. ``gaddpg+gate``: an operating point chosen on the
    validation trials (`handover gate-trials --seed 1 --repeats 3`): at the evaluator's own
    threshold the score holds on the shipped policy's approach states too far from a grasp, and
    such closes often drop (8 handovers lost, 2 won)."""
    from policy.grasp_gate import GateConfig

    if name == "gaddpg+gate":
        return GateConfig(threshold=0.90, consecutive_steps=2)
    return GateConfig()


def _shipped_gate(name: str, overrides: dict | None = None):
    from policy.checkpoint import CheckpointError
    from policy.grasp_gate import ScoreGate
    from policy.grasp_score import DEFAULT_CHECKPOINT as GRASP_SCORE_CHECKPOINT
    from policy.grasp_score import GraspScorer

    try:
        return ScoreGate(GraspScorer.from_checkpoint(GRASP_SCORE_CHECKPOINT),
                         dataclasses.replace(gate_config(name), **(overrides or {})))
    except (FileNotFoundError, CheckpointError) as e:
        raise PolicyError(f"policy {name!r}: grasp-score weights: {e} (train them with `handover train-grasp-score`)") from None
