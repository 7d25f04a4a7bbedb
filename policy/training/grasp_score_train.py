"""`handover train-grasp-score` and the gate's trial comparison: the training-side code of the
grasp-score gate (it drives ``sim_handover``; inference lives in ``policy.grasp_score`` and
``policy.grasp_gate``)."""

from __future__ import annotations

import collections
import dataclasses
from pathlib import Path
from typing import Callable

import numpy as np

from core.interface import Action, Observation
from core.outcomes import summarize
from core.transforms import invert
from policy.grasp_score import TrainScoreConfig, fit_and_report
from policy.training.grasp_data import SPLITS, GraspDataConfig, build_datasets, load_dataset
from sim_handover.objects import resolve_object
from sim_handover.trial.batch import in_workers
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner


@dataclasses.dataclass(frozen=True)
class GraspScoreRunConfig:
    """What `handover train-grasp-score --config` reads: ``[data]``, ``[train]`` and ``[trial]``
    tables (``[trial]``: the simulated world the closes are tried in)."""

    data: GraspDataConfig = GraspDataConfig()
    train: TrainScoreConfig = TrainScoreConfig()
    trial: TrialConfig = TrialConfig()


def train_grasp_score(out: Path, samples: int, seed: int, config: GraspScoreRunConfig = GraspScoreRunConfig(),
                      workers: int = 1, data_dir: Path | None = None, progress: bool = True,
                      version: str = "", max_data_s: float | None = None) -> dict:
    """Generate the datasets into ``out`` (or reuse those in ``data_dir``), train, pick the
    threshold on validation, report on test; returns the metrics document. ``max_data_s``
    time-boxes the data generation (what is done by then is used)."""
    if data_dir is None:
        paths = build_datasets(out, samples, seed, config.trial, config.data, workers=workers, progress=progress,
                               version=version, max_wall_s=max_data_s)
    else:
        paths = {s: data_dir / f"data_{s}.npz" for s in SPLITS}
    datasets = {s: load_dataset(p) for s, p in paths.items()}
    meta = {"seed": seed, "version": version, "data": {s: str(p) for s, p in paths.items()},
            "data_counts": {s: {"n": int(len(d["label"])), "positives": int(d["label"].sum())}
                            for s, d in datasets.items()},
            "train_config": dataclasses.asdict(config.train),
            **({"trial_config": dataclasses.asdict(config.trial)} if data_dir is None else {})}

    def show(row: dict) -> None:
        if progress:
            auc = row["val_auc"] if row["val_auc"] is not None else float("nan")
            print(f"epoch {row['epoch']:3d}  loss {row['train_loss']:.4f}  val AUC {auc:.3f}", flush=True)

    return fit_and_report(datasets, out, dataclasses.replace(config.train, seed=seed), config.data.features, meta,
                          progress=show)


# ------------------------------------------------------------- the gate in trials


class ClosingClock:
    """Wraps a policy in a trial and records, per step, the hand in the object frame
    (simulator truth: an evaluation figure, never the policy's input) and whether it closed."""

    def __init__(self, inner):
        self.inner, self.name, self.needs_camera = inner, inner.name, inner.needs_camera
        self.steps: list[tuple[float, np.ndarray, bool]] = []

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)
        self.steps = []

    def act(self, obs: Observation) -> Action:
        action = self.inner.act(obs)
        T_obj_ee = invert(obs.privileged.T_world_obj) @ obs.T_world_ee
        self.steps.append((obs.time_s, T_obj_ee[:3, 3], bool(action.close and not obs.gripper_closed)))
        return action


def arrival_to_close_s(steps: list[tuple[float, np.ndarray, bool]], near_m: float) -> float | None:
    """Time from the first step the hand came within ``near_m`` of the place (in the object
    frame) where it first closed, to that close; None when it never closed."""
    closes = [i for i, (_, _, close) in enumerate(steps) if close]
    if not closes:
        return None
    t_close, where, _ = steps[closes[0]]
    arrived = next(t for t, p, _ in steps if np.linalg.norm(p - where) < near_m)
    return float(t_close - arrived)


@dataclasses.dataclass(frozen=True)
class GateTrialJob:
    key: TrialKey
    policy: str
    make_policy: Callable
    make_to_joints: Callable | None
    config: TrialConfig
    near_m: float


def _gate_trial(job: GateTrialJob) -> dict:
    clock = ClosingClock(job.make_policy(job.policy))
    runner = TrialRunner(job.key, clock, job.config, model=resolve_object(job.key.object),
                         to_joints=job.make_to_joints() if job.make_to_joints else None)
    record = runner.run().to_json()
    record["arrival_to_close_s"] = arrival_to_close_s(clock.steps, job.near_m)
    record["policy"] = job.policy
    return record


def first_close_counts(trials: list[dict]) -> dict[str, int]:
    """How many trials' first grasp attempt closed for each reason (``score``: the gate closed
    before any fallback); ``none``: the trial never closed, ``unknown``: a close without a reason."""
    counts = collections.Counter(
        (t["close_reasons"][0] or "unknown") if t.get("close_reasons") else "none" for t in trials)
    return dict(sorted(counts.items()))


def compare_gate(keys: list[TrialKey], policies: tuple[str, ...], make_policy: Callable, make_to_joints: Callable | None,
                 config: TrialConfig = TrialConfig(), workers: int = 1, near_m: float = 0.03,
                 progress: bool = True) -> dict:
    """The same trials under each policy: the Trials summary plus attempts per success and the
    time from arriving near the grasp to closing (first attempt)."""
    jobs = [GateTrialJob(k, p, make_policy, make_to_joints, config, near_m) for p in policies for k in keys]
    records = list(in_workers(_gate_trial, jobs, workers, progress, desc="gate trials"))
    report = {}
    for p in policies:
        trials = [r for r in records if r["policy"] == p]
        summary = summarize(trials)
        successes = sum(t["outcome"] == "success" for t in trials)
        waits = [t["arrival_to_close_s"] for t in trials if t["arrival_to_close_s"] is not None]
        report[p] = {
            "n": len(trials), "success_rate": summary["success_rate"], "failure_rates": summary["failure_rates"],
            "grasp_attempts": sum(t["grasp_attempts"] for t in trials),
            "attempts_per_success": sum(t["grasp_attempts"] for t in trials) / successes if successes else None,
            "closed_trials": len(waits), "first_close_reasons": first_close_counts(trials),
            "arrival_to_close_s_median": float(np.median(waits)) if waits else None,
            "arrival_to_close_s_mean": float(np.mean(waits)) if waits else None,
            "mean_time_to_handover_s": summary["mean_time_to_handover_s"],
        }
    return {"near_m": near_m, "policies": report, "trials": records}
