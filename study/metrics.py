"""Study metrics: pure functions over lists of trial dicts and event timelines.

Trial dicts are Trials JSON records or :class:`study.store.StudyStore` rows (which also
carry ``policy`` and ``participant_id``). Every trial counts in a denominator, ``error``
and ``aborted`` ones included (as ``sim_handover.trial.batch.summarize`` does); filter first to
exclude them. An undefined statistic (no trials, no successes) is ``None``.

Objective fluency follows Hoffman, G. (2019), "Evaluating Fluency in Human-Robot
Collaboration", IEEE Transactions on Human-Machine Systems 49(3):209-218, section IV
(objective metrics R-IDLE, H-IDLE, C-ACT, F-DEL); see :func:`fluency` for the exact
definitions used here.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable, Iterable, Mapping, Sequence

from study.schema import FAILURES

Key = str | Sequence[str] | Callable[[Mapping], object]


def _key_fn(by: Key) -> Callable[[Mapping], object]:
    if callable(by):
        return by
    fields = (by,) if isinstance(by, str) else tuple(by)

    def get(t: Mapping):
        missing = [f for f in fields if f not in t]
        if missing:
            raise KeyError(f"grouping key {missing[0]!r} not in trial (fields: {sorted(t)})")
        return t[fields[0]] if len(fields) == 1 else tuple(t[f] for f in fields)
    return get


def group_by(trials: Iterable[Mapping], by: Key) -> dict:
    """Trials grouped by a field name (``"object"``, ``"setting"``, ``"participant_id"``,
    ``"policy"``), a tuple of names (tuple keys) or a function; groups in first-seen order."""
    key = _key_fn(by)
    groups: dict = {}
    for t in trials:
        groups.setdefault(key(t), []).append(t)
    return groups


def _grouped(fn, trials, by):
    trials = list(trials)
    if by is None:
        return fn(trials)
    return {k: fn(v) for k, v in group_by(trials, by).items()}


def success_rate(trials: Iterable[Mapping], by: Key | None = None) -> dict:
    """``{"n", "successes", "success_rate"}`` (rate None when n = 0), or per group with ``by``."""
    def one(ts):
        n = len(ts)
        s = sum(t["outcome"] == "success" for t in ts)
        return {"n": n, "successes": s, "success_rate": s / n if n else None}
    return _grouped(one, trials, by)


def time_to_handover(trials: Iterable[Mapping], by: Key | None = None) -> dict:
    """Time to handover (start of robot motion to success, docs/architecture.md) over successful trials
    that have a time: ``{"n", "mean", "std", "median", "min", "max"}`` in seconds. ``std`` is
    the sample standard deviation (n - 1 denominator), None for n < 2."""
    def one(ts):
        xs = [float(t["time_to_handover_s"]) for t in ts
              if t["outcome"] == "success" and t.get("time_to_handover_s") is not None]
        n = len(xs)
        return {"n": n,
                "mean": statistics.fmean(xs) if n else None,
                "std": statistics.stdev(xs) if n >= 2 else None,
                "median": statistics.median(xs) if n else None,
                "min": min(xs) if n else None,
                "max": max(xs) if n else None}
    return _grouped(one, trials, by)


def grasp_attempts(trials: Iterable[Mapping], by: Key | None = None, *, successes_only: bool = False) -> dict:
    """Grasp attempts per trial: ``{"n", "mean", "total"}`` over all trials (or successes only)."""
    def one(ts):
        xs = [int(t["grasp_attempts"]) for t in ts if not successes_only or t["outcome"] == "success"]
        return {"n": len(xs), "mean": statistics.fmean(xs) if xs else None, "total": sum(xs)}
    return _grouped(one, trials, by)


def failure_rates(trials: Iterable[Mapping], by: Key | None = None) -> dict:
    """How often each failure kind happened: ``{"n", "counts": {kind: k}, "rates": {kind: k/n},
    "any": trials with at least one failure, "any_rate", "outcomes": {outcome: count}}``.

    A trial's ``failures`` list holds every flag raised (they may overlap: a dropped object
    can also time out), so rates count trials with that flag and need not sum to the failure
    rate; ``outcomes`` counts the first failure only (the trial's outcome), which does sum to n.
    """
    def one(ts):
        n = len(ts)
        counts = {f: sum(f in (t.get("failures") or ()) for t in ts) for f in FAILURES}
        any_ = sum(bool(t.get("failures")) for t in ts)
        outcomes: dict = {}
        for t in ts:
            outcomes[t["outcome"]] = outcomes.get(t["outcome"], 0) + 1
        return {"n": n, "counts": counts, "rates": {f: (c / n if n else None) for f, c in counts.items()},
                "any": any_, "any_rate": any_ / n if n else None, "outcomes": outcomes}
    return _grouped(one, trials, by)


def summary(trials: Iterable[Mapping], by: Key | None = None) -> dict:
    """All trial-level metrics at once (per group with ``by``)."""
    def one(ts):
        return {"success": success_rate(ts), "time_to_handover_s": time_to_handover(ts),
                "grasp_attempts": grasp_attempts(ts), "failures": failure_rates(ts)}
    return _grouped(one, trials, by)


# --- fluency ----------------------------------------------------------------------------

_AGENT_EVENTS = {"robot_motion_start": ("robot", True), "robot_motion_stop": ("robot", False),
                 "human_motion_start": ("human", True), "human_motion_stop": ("human", False)}


def activity_intervals(events: Iterable[Mapping], t_start: float, t_end: float) -> dict[str, list[tuple[float, float]]]:
    """Each agent's activity as disjoint ``(start, stop)`` intervals clipped to [t_start, t_end].

    Built from ``<agent>_motion_start`` / ``<agent>_motion_stop`` events taken in time order
    (stable for equal times). An interval still open at ``t_end`` is closed there. A start
    while the agent is already active, or a stop while it is idle, is a malformed timeline
    and raises ValueError. Other event kinds are ignored.
    """
    out: dict[str, list[tuple[float, float]]] = {"robot": [], "human": []}
    open_at: dict[str, float | None] = {"robot": None, "human": None}
    for ev in sorted((e for e in events if e["kind"] in _AGENT_EVENTS), key=lambda e: float(e["t_s"])):
        agent, start = _AGENT_EVENTS[ev["kind"]]
        t = float(ev["t_s"])
        if start:
            if open_at[agent] is not None:
                raise ValueError(f"{ev['kind']} at t={t}: {agent} already active since t={open_at[agent]}")
            open_at[agent] = t
        else:
            if open_at[agent] is None:
                raise ValueError(f"{ev['kind']} at t={t}: {agent} was not active")
            out[agent].append((open_at[agent], t))
            open_at[agent] = None
    for agent, t0 in open_at.items():
        if t0 is not None:
            out[agent].append((t0, max(t0, t_end)))
    return {a: [(max(s, t_start), min(e, t_end)) for s, e in iv if min(e, t_end) > max(s, t_start)]
            for a, iv in out.items()}


def _length(iv) -> float:
    return sum(e - s for s, e in iv)


def _intersect(a, b) -> list[tuple[float, float]]:
    out, i, j = [], 0, 0
    while i < len(a) and j < len(b):
        s, e = max(a[i][0], b[j][0]), min(a[i][1], b[j][1])
        if e > s:
            out.append((s, e))
        if a[i][1] < b[j][1]:
            i += 1
        else:
            j += 1
    return out


def _trial_window(events: Sequence[Mapping], t_start, t_end) -> tuple[float, float]:
    times = [float(e["t_s"]) for e in events]
    if t_start is None:
        starts = [float(e["t_s"]) for e in events if e["kind"] == "trial_start"]
        t_start = starts[0] if starts else 0.0
    if t_end is None:
        ends = [float(e["t_s"]) for e in events if e["kind"] in ("trial_end", "success", "failure")]
        t_end = ends[0] if ends else (max(times) if times else t_start)
    return float(t_start), float(t_end)


def fluency(events: Iterable[Mapping], t_start: float | None = None, t_end: float | None = None) -> dict:
    """Hoffman's (2019) objective fluency metrics of one trial's event timeline.

    Trial window [t_start, t_end], duration T: by default from the ``trial_start`` event (else
    t = 0) to the first ``trial_end`` / ``success`` / ``failure`` event (else the last event).
    An agent is *active* inside its motion intervals (:func:`activity_intervals`), robot from
    ``robot_motion_start`` to ``robot_motion_stop``, human likewise.

    - **Robot idle time** (R-IDLE): the fraction of T in which the robot is not active,
      whatever the human does: ``robot_idle = 1 - |R| / T``.
    - **Human idle time** (H-IDLE): likewise ``1 - |H| / T``.
    - **Concurrent activity** (C-ACT): the fraction of T in which both are active,
      ``|R ∩ H| / T``.
    - **Functional delay** (F-DEL): the time between the end of one agent's action and the
      start of the other's during which neither acts. Precisely: the maximal intervals in
      which both agents are idle, counting only those whose left end is a stop of one agent
      and whose right end is a start of the other agent. Not counted: idle time before the
      first action or after the last (left end t_start, right end t_end), and a gap that one
      agent opens and the same agent closes (a pause, not waiting for the partner). When the
      partner starts before the other stops, the delay is zero (the overlap is C-ACT, not a
      negative delay). ``functional_delay`` is the total as a fraction of T;
      ``functional_delay_s`` the total in seconds, ``functional_delays_s`` each gap.

    Also returned: ``duration_s``, ``robot_active_s``, ``human_active_s``, ``concurrent_s``,
    ``both_idle_s`` (so the robot's idle time while the human is active, i.e. waiting on the
    human, is ``human_active_s - concurrent_s``).
    Raises ValueError for T <= 0 or a malformed timeline.
    """
    events = list(events)
    t0, t1 = _trial_window(events, t_start, t_end)
    T = t1 - t0
    if not T > 0:
        raise ValueError(f"trial window [{t0}, {t1}] is empty; pass t_start / t_end")
    iv = activity_intervals(events, t0, t1)
    R, H = iv["robot"], iv["human"]
    r_act, h_act = _length(R), _length(H)
    conc = _length(_intersect(R, H))
    union = r_act + h_act - conc
    # edges: (time, agent, is_start); find the both-idle gaps and who bounds them
    edges = [(s, "robot", True) for s, _ in R] + [(e, "robot", False) for _, e in R] + \
            [(s, "human", True) for s, _ in H] + [(e, "human", False) for _, e in H]
    busy = sorted(R + H)
    merged: list[list[float]] = []
    for s, e in busy:
        if merged and s <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], e)
        else:
            merged.append([s, e])
    delays = []
    for (_, gap_start), (gap_end, _) in zip(merged, merged[1:]):
        enders = {a for t, a, st in edges if not st and t == gap_start}
        starters = {a for t, a, st in edges if st and t == gap_end}
        if any(a != b for a in enders for b in starters):
            delays.append(gap_end - gap_start)
    delay = sum(delays)
    return {
        "duration_s": T,
        "robot_active_s": r_act, "human_active_s": h_act, "concurrent_s": conc, "both_idle_s": T - union,
        "robot_idle": 1.0 - r_act / T, "human_idle": 1.0 - h_act / T, "concurrent_activity": conc / T,
        "functional_delay": delay / T, "functional_delay_s": delay, "functional_delays_s": delays,
    }


FLUENCY_FRACTIONS = ("robot_idle", "human_idle", "concurrent_activity", "functional_delay")


def fluency_summary(per_trial: Iterable[Mapping]) -> dict:
    """Aggregate :func:`fluency` results of several trials: for each fraction, the mean of the
    per-trial fractions (``mean``) and the time-weighted (pooled) fraction (``pooled``:
    total seconds over total duration), plus ``n``."""
    rows = list(per_trial)
    n = len(rows)
    total = sum(r["duration_s"] for r in rows)
    seconds = {
        "robot_idle": sum(r["duration_s"] - r["robot_active_s"] for r in rows),
        "human_idle": sum(r["duration_s"] - r["human_active_s"] for r in rows),
        "concurrent_activity": sum(r["concurrent_s"] for r in rows),
        "functional_delay": sum(r["functional_delay_s"] for r in rows),
    }
    return {"n": n, **{k: {"mean": statistics.fmean(r[k] for r in rows) if n else None,
                           "pooled": seconds[k] / total if total > 0 else None} for k in FLUENCY_FRACTIONS}}


# --- questionnaires ---------------------------------------------------------------------

def likert_summary(answers: Iterable[Mapping], *, reverse: Iterable[str] = (), by: str = "statement_id") -> dict:
    """Per statement (or other ``by`` field): ``{"n", "mean", "median", "std", "counts"}`` of
    the answer values; statements in ``reverse`` are reverse-coded (``scale + 1 - value``)
    first. ``std`` is the sample standard deviation (None for n < 2); ``counts`` maps each
    value 1..scale to its frequency."""
    reverse = set(reverse)
    groups: dict = {}
    scales: dict = {}
    for a in answers:
        v = int(a["value"])
        if a["statement_id"] in reverse:
            v = int(a["scale"]) + 1 - v
        groups.setdefault(a[by], []).append(v)
        scales[a[by]] = max(scales.get(a[by], 0), int(a["scale"]))
    out = {}
    for k, xs in groups.items():
        out[k] = {"n": len(xs), "mean": statistics.fmean(xs), "median": statistics.median(xs),
                  "std": statistics.stdev(xs) if len(xs) >= 2 else None,
                  "counts": {v: xs.count(v) for v in range(1, scales[k] + 1)}}
    return out
