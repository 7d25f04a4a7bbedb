"""Outcome vocabulary and the Trials JSON summary: pure, shared by the simulator's batch
runner and the study export so both count the same way."""

from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np

OUTCOMES = ("success", "hand_contact", "drop", "timeout", "aborted", "error")
FAILURES = ("hand_contact", "drop", "timeout")


def _rate(rows: list[dict]) -> dict:
    n = len(rows)
    return {"n": n, "success_rate": (sum(r["outcome"] == "success" for r in rows) / n) if n else 0.0}


def _final_close(rows: list[dict]) -> dict:
    """Trials grouped by why their last grasp closed: how often each ended in each outcome, and
    how far from a grasp the hand was at that close (the median; None for records without it)."""
    errors = [r["final_close_grasp_error_m"] for r in rows if r.get("final_close_grasp_error_m") is not None]
    return {**_rate(rows), "outcomes": dict(Counter(r["outcome"] for r in rows)),
            "median_grasp_error_m": float(np.median(errors)) if errors else None}


# the joint figures of a trial (TrialResult): commanded, measured, measured in free motion
JOINT_FIGURES = {"commanded": "max_commanded_joint", "measured": "max_joint", "free_motion": "max_free_joint"}
RATIO_ROUNDING = 1e-9  # a ruckig trajectory at its limit computes to 1 + 5e-15 of it


def joint_peak(row: dict, kind: str = "measured") -> float | None:
    """A trial's largest fraction of a rated joint limit (velocity, acceleration or jerk) of one
    kind of joint figure; None for a record without the figures (no safety layer, errors)."""
    prefix = JOINT_FIGURES[kind]
    if row.get(f"{prefix}_acceleration_ratio") is None:
        return None
    return max(row[f"{prefix}_{q}_ratio"] for q in ("velocity", "acceleration", "jerk"))


def over_limit(peak: float) -> bool:
    return peak > 1 + RATIO_ROUNDING


def _joint_limits(rows: list[dict]) -> dict:
    """For each kind of joint figure: how many trials went over a rated limit and the largest
    fraction of a limit reached; trials without the figures are left out."""
    out = {}
    for kind in JOINT_FIGURES:
        peaks = [p for p in (joint_peak(r, kind) for r in rows) if p is not None]
        out[kind] = {"n": len(peaks), "over_limit": sum(map(over_limit, peaks)),
                     "max_ratio": max(peaks) if peaks else None}
    return out


def summarize(trials: list[dict]) -> dict:
    """The Trials JSON ``summary``: every trial counts, error ones included."""
    by_setting, by_object, by_final_close = defaultdict(list), defaultdict(list), defaultdict(list)
    for t in trials:
        by_setting[t["setting"]].append(t)
        by_object[t["object"]].append(t)
        reasons = t.get("close_reasons") or []  # records from before the field, or without a close
        if reasons and reasons[-1] is not None:
            by_final_close[reasons[-1]].append(t)
    n = len(trials)
    times = [t["time_to_handover_s"] for t in trials if t["time_to_handover_s"] is not None]
    return {
        "n": n,
        "success_rate": _rate(trials)["success_rate"],
        "by_setting": {k: _rate(v) for k, v in by_setting.items()},
        "by_object": {k: _rate(v) for k, v in by_object.items()},
        "failure_rates": {f: (sum(f in t["failures"] for t in trials) / n if n else 0.0) for f in FAILURES},
        "error_rate": (sum(t["outcome"] == "error" for t in trials) / n) if n else 0.0,
        "mean_time_to_handover_s": float(np.mean(times)) if times else None,
        "mean_grasp_attempts": float(np.mean([t["grasp_attempts"] for t in trials])) if n else 0.0,
        "by_final_close_reason": {k: _final_close(v) for k, v in sorted(by_final_close.items())},
        "joint_limits": _joint_limits(trials),
    }
