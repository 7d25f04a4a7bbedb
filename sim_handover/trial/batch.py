"""Batch evaluation: every object x setting x repeat, in worker processes, with a progress bar,
the paper's object x setting success table and the Trials JSON (docs/architecture.md)."""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing as mp
import os
import sys
import traceback
from collections import defaultdict
from pathlib import Path
from typing import Callable, Iterator

from tqdm import tqdm

from core.interface import Policy
from core.outcomes import summarize
from core.provenance import command_line
from sim_handover.mocap import MocapSpec
from sim_handover.motions import TrialSpec
from sim_handover.objects import resolve_object
from sim_handover.trial.runner import NotOfferable, TrialConfig, TrialKey, TrialResult, TrialRunner, offerable_grips
from sim_handover.trial.video import ClipRecorder

TRIALS_SCHEMA = "handover.trials/1"


def expand_trials(objects: list[str], settings: list[str], repeats: int, seed: int) -> list[TrialKey]:
    return [TrialKey(o, s, r, seed) for o in objects for s in settings for r in range(repeats)]


@dataclasses.dataclass(frozen=True)
class BatchJob:
    """Everything a worker needs to run one trial; picklable."""

    key: TrialKey
    make_policy: Callable[[], Policy]
    config: TrialConfig
    trial_spec: TrialSpec | MocapSpec | None
    video_dir: Path | None
    make_to_joints: Callable[[], Callable] | None = None  # the safety stage, fresh for each trial


def run_job(job: BatchJob) -> TrialResult | dict:
    """One trial; an exception becomes an ``error`` outcome instead of killing the batch."""
    try:
        clip = ClipRecorder(job.config.policy_dt_s) if job.video_dir else None
        runner = TrialRunner(job.key, job.make_policy(), job.config, job.trial_spec,
                             model=resolve_object(job.key.object),
                             to_joints=job.make_to_joints() if job.make_to_joints else None)
        result = runner.run(before_step=clip.capture if clip else None)
        if clip:
            k = job.key
            name = Path(k.object).stem if k.object.endswith(".toml") else k.object
            clip.save(job.video_dir / f"{name}_{k.setting}_r{k.repeat}_{result.outcome}.gif")
        return result
    except Exception:
        return {"key": job.key, "error": traceback.format_exc()}


def one_core_per_trial() -> None:
    """A trial worker's initializer: one thread for the numeric libraries. Batch-1 inference
    gains nothing from a second thread that the other trial processes need: with torch's default
    of one thread per core in every worker, the workers oversubscribe the cores and trials slow
    down, with the same outcomes."""
    os.environ.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")  # for a torch imported later
    torch = sys.modules.get("torch")  # and one imported already
    if torch is not None:
        torch.set_num_threads(1)


def in_workers(fn: Callable, jobs: list, workers: int = 1, progress: bool = True, desc: str = "trials") -> Iterator:
    """``fn`` over ``jobs`` in order, in ``workers`` processes (in this one for 1), with a
    progress bar; each result is yielded as soon as it is in."""
    bar = tqdm(total=len(jobs), desc=desc, unit="trial", disable=not progress, dynamic_ncols=True)
    with contextlib.ExitStack() as stack:
        stack.callback(bar.close)
        if workers <= 1:
            stream = map(fn, jobs)
        else:
            # forkserver, not fork: a parent that loaded a torch policy (to check it before the
            # batch) has thread pools whose locks a forked child inherits held, and hangs on
            pool = stack.enter_context(mp.get_context("forkserver").Pool(workers, initializer=one_core_per_trial,
                                                                         maxtasksperchild=20))
            stream = pool.imap(fn, jobs)
        for result in stream:
            yield result
            bar.update()


def run_batch(jobs: list[BatchJob], workers: int = 1, progress: bool = True,
              on_result: Callable[[TrialResult | dict], None] | None = None) -> list[TrialResult | dict]:
    """Run the jobs; ``on_result`` sees each result as soon as it is in (the study recorder
    stores it then, so a crash loses no finished trial)."""
    results = []
    for result in in_workers(run_job, jobs, workers, progress):
        results.append(result)
        if on_result is not None:
            on_result(result)
    return results


def _refusal(job: tuple[str, TrialConfig]) -> str | None:
    """Why the person cannot offer the object (None: they can); its grasp sets get cached."""
    name, config = job
    try:
        offerable_grips(resolve_object(name), config)
    except NotOfferable as e:
        return str(e)
    return None


def refused_objects(objects: list[str], config: TrialConfig, workers: int = 1, progress: bool = True) -> dict[str, str]:
    """The objects no one can offer, with the reason, checked once before a batch (in
    ``workers`` processes: the first check of an object samples its grasp sets)."""
    jobs = [(name, config) for name in dict.fromkeys(objects)]
    reasons = in_workers(_refusal, jobs, workers, progress, desc="objects")
    return {name: reason for (name, _), reason in zip(jobs, reasons) if reason is not None}


def error_trial(key: TrialKey, message: str) -> dict:
    return {"object": key.object, "setting": key.setting, "repeat": key.repeat, "seed": key.trial_seed,
            "outcome": "error", "failures": [], "time_to_handover_s": None, "grasp_attempts": 0,
            "min_hand_distance_m": None, "max_ee_speed_mps": None, "protective_stops": 0, "error": message}


def trial_record(result: TrialResult | dict) -> dict:
    """The Trials JSON record of a result (an error result has no events)."""
    return result.to_json() if isinstance(result, TrialResult) else error_trial(result["key"], result["error"])


def _repository_relative(path: str | None) -> str | None:
    """A checkpoint inside the repository as a path from its root, so documents carry no checkout's folder."""
    if path is None:
        return None
    root = Path(__file__).resolve().parents[2]
    resolved = Path(path).resolve()
    return str(resolved.relative_to(root)) if resolved.is_relative_to(root) else path


def trials_document(results: list[TrialResult | dict], policy: str, checkpoint: str | None, version: str,
                    seed: int, mode: str, config: dict, machine: str | None = None,
                    command: str | None = None, suite: str | None = None,
                    refused: dict[str, str] | None = None, timing_s: dict[str, float] | None = None) -> dict:
    """``machine``: what ran the trials (CPU model, cores); outcomes of the same trials can differ
    across CPU types, since the policy's actions differ by float rounding and trials amplify it.
    ``command``: the command line that ran them (default: this process's, program file name
    without its folder), so that a committed result says how to reproduce it. ``suite``: the
    named suite the trials are (sim_handover/suites.py); ``refused``: objects left out because
    no one can offer them, with the reason; ``timing_s``: wall seconds spent checking the objects
    (building them and sampling their grasp sets, unless cached) and running the trials."""
    if command is None:
        command = command_line()
    trials = [trial_record(r) for r in results]
    return {"schema": TRIALS_SCHEMA, "policy": policy, "checkpoint": _repository_relative(checkpoint), "version": version, "seed": seed,
            "mode": mode, "config": config, "machine": machine, "command": command, "suite": suite,
            "refused": refused or {}, "timing_s": timing_s, "trials": trials, "summary": summarize(trials)}


def format_table(doc: dict) -> str:
    """Object x setting success table (successes/trials), as in the paper's Table 6."""
    trials = doc["trials"]
    objects = list(dict.fromkeys(t["object"] for t in trials))
    settings = list(dict.fromkeys(t["setting"] for t in trials))
    cell = defaultdict(lambda: [0, 0])
    for t in trials:
        c = cell[(t["object"], t["setting"])]
        c[0] += t["outcome"] == "success"
        c[1] += 1
    width = max([len(o) for o in objects] + [8])
    col = max([len(s) for s in settings] + [7])
    lines = [" " * width + " | " + " | ".join(s.rjust(col) for s in settings) + " | success"]
    lines.append("-" * len(lines[0]))
    summary = doc["summary"]
    for o in objects:
        cells = [f"{cell[(o, s)][0]}/{cell[(o, s)][1]}".rjust(col) for s in settings]
        lines.append(o.ljust(width) + " | " + " | ".join(cells) + f" | {summary['by_object'][o]['success_rate']:6.1%}")
    lines.append("-" * len(lines[0]))
    totals = [f"{summary['by_setting'][s]['success_rate']:.0%}".rjust(col) for s in settings]
    lines.append("success".ljust(width) + " | " + " | ".join(totals) + f" | {summary['success_rate']:6.1%}")
    fr = summary["failure_rates"]
    mean_t = summary["mean_time_to_handover_s"]
    lines.append(
        f"n={summary['n']}  hand contact {fr['hand_contact']:.1%}  drop {fr['drop']:.1%}  timeout {fr['timeout']:.1%}"
        f"  errors {summary['error_rate']:.1%}  mean time to handover "
        + (f"{mean_t:.2f} s" if mean_t is not None else "n/a")
        + f"  mean grasp attempts {summary['mean_grasp_attempts']:.2f}"
    )
    closes = summary.get("by_final_close_reason") or {}
    if closes:
        def close(reason: str, g: dict) -> str:
            error = g.get("median_grasp_error_m")
            where = f", median {error * 100:.1f} cm from a grasp" if error is not None else ""
            return f"{reason} {g['n']} ({g['success_rate']:.0%} success{where})"
        lines.append("last close: " + "  ".join(close(reason, g) for reason, g in closes.items()))
    limits = {k: g for k, g in (summary.get("joint_limits") or {}).items() if g["n"]}
    if limits:
        lines.append("over a rated joint limit (trials, largest fraction): " + "  ".join(
            f"{kind.replace('_', ' ')} {g['over_limit']}/{g['n']} ({g['max_ratio']:.2f})" for kind, g in limits.items()))
    return "\n".join(lines)
