"""Model selection during training: the actor runs the evaluation's own trials on validation scenes.

The last actor of a run is one draw among its snapshots: with the BatchNorm statistics training
leaves, the validation success of one run went 40, 2, 6, 64% at iterations 19-31 (mostly those
statistics: recomputed, 58, 62, 60, 66%, then up to 74%). Every ``validation.every`` iterations after the bc phase the actor is saved as a snapshot and
run through the trials ``handover trials --policy SNAPSHOT`` runs (lock-step, the safety layer
on, no expert steps, no exploration noise, judged by the outcome judge) on the validation
scenes: the evaluation's objects and settings under another batch seed, so never the trials a
policy is then tested on. The run's ``policy.pt`` is the snapshot that did best there.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import torch

from core.outcomes import summarize
from policy.gaddpg import GADDPGPolicy
from policy.training.config import TrainConfig
from sim_handover.trial.batch import BatchJob, expand_trials, run_job, trial_record


def due(config: TrainConfig, iteration: int) -> bool:
    """Whether this iteration's actor is validated: every ``every`` iterations after bc, and the
    last, whatever its phase (a bc-only schedule would otherwise end without a ``policy.pt``)."""
    every, s = config.validation.every, config.schedule
    if not every:
        return False
    if iteration == s.iterations - 1:
        return True
    return s.phase(iteration) != "bc" and (iteration + 1) % every == 0


def validation_jobs(config: TrainConfig, actor_path: Path) -> list[BatchJob]:
    """The validation trials of one snapshot, as `handover trials` builds them."""
    from sim_handover.trial.lockstep import LockstepSafety  # the evaluation's robot side

    v = config.validation
    make = functools.partial(GADDPGPolicy.from_checkpoint, str(actor_path), device=torch.device("cpu"))
    return [BatchJob(key, make, config.trial, None, None, LockstepSafety)
            for key in expand_trials(list(v.objects), list(v.settings), v.repeats, v.seed)]


def validate(config: TrainConfig, actor_path: Path, map_fn) -> dict:
    """The snapshot's validation figures (``map_fn`` runs the jobs, e.g. the rollout pool's map)."""
    start = time.perf_counter()
    records = [trial_record(r) for r in map_fn(run_job, validation_jobs(config, actor_path))]
    summary = summarize(records)
    return {"validation_success": summary["success_rate"], "validation_trials": summary["n"],
            "validation_hand_contact": summary["failure_rates"]["hand_contact"],
            "validation_errors": sum(t["outcome"] == "error" for t in records),
            "validation_s": time.perf_counter() - start}


def best_row(rows: list[dict]) -> dict | None:
    """The validated iteration with the highest success; of equals, the later (more trained)."""
    validated = [r for r in rows if r.get("validation_success") is not None]
    return max(validated, key=lambda r: (r["validation_success"], r["iteration"]), default=None)


def best_of_each_phase(rows: list[dict]) -> dict[str, dict]:
    """Per phase, its best validated iteration (of equals, the later): a phase's own choice, e.g.
    the TD3 phase's snapshot to set against the DAgger actor it started from."""
    phases = dict.fromkeys(r["phase"] for r in rows)
    best = {phase: best_row([r for r in rows if r["phase"] == phase]) for phase in phases}
    return {phase: row for phase, row in best.items() if row is not None}
