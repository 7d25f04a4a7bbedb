"""Policy names usable on the command line (DESIGN.md): ``expert``, ``servo``, ``gaddpg`` (the
shipped checkpoint), or the path of any gaddpg checkpoint (``*.pt``);
``servo+gate`` and ``gaddpg+gate`` close by the shipped grasp-score gate (policy/grasp_gate.py)."""

from __future__ import annotations

from pathlib import Path

from perception.pipeline import PerceptionConfig
from policy.servo import ServoConfig, ServoPolicy
from sim_handover.expert import ExpertConfig, ExpertPlanner
from sim_handover.interface import Policy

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


def make_policy(name: str, expert: ExpertConfig = ExpertConfig()) -> Policy:
    """The policy of a name; ``expert`` configures the privileged planner (the trial configuration's)."""
    if name == "expert":
        return ExpertPlanner(expert)
    if name == "servo":
        return ServoPolicy()
    if name == "servo+gate":
        return ServoPolicy(close_gate=_shipped_gate(name))
    checkpoint = checkpoint_of(name)
    if checkpoint is not None:
        import torch

        from policy.gaddpg import GADDPGPolicy

        gate = _shipped_gate(name) if name == "gaddpg+gate" else None
        try:  # batch-1 inference: the CPU, also in forked trial workers
            return GADDPGPolicy.from_checkpoint(checkpoint, device=torch.device("cpu"), close_gate=gate)
        except (FileNotFoundError, ValueError) as e:
            raise SystemExit(f"policy {name!r}: {e}") from None
    raise SystemExit(f"unknown policy {name!r}; available: {', '.join(POLICY_NAMES)} or a checkpoint path (*.pt)")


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
        raise SystemExit(f"policy {name!r}: {e}") from None


def _shipped_gate(name: str):
    from policy.checkpoint import CheckpointError
    from policy.grasp_gate import ScoreGate
    from policy.grasp_score import DEFAULT_CHECKPOINT as GRASP_SCORE_CHECKPOINT, GraspScorer

    try:
        return ScoreGate(GraspScorer.from_checkpoint(GRASP_SCORE_CHECKPOINT))
    except (FileNotFoundError, CheckpointError) as e:
        raise SystemExit(f"policy {name!r}: grasp-score weights: {e} (train them with `handover train-grasp-score`)") from None
