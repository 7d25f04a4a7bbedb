"""The trial-event stream on ``handover/<ns>/trial/event`` (docs/architecture.md, "Message key space").

A :class:`app.runtime.messages.TrialEvent` carries a ``kind`` and a flat ``detail`` dict of scalars.
This module turns a trial (its key, its Trials JSON record, its timeline) into those flat
details and back, so the publisher (the simulator node) and the study recorder share one
definition. Pure: no transport, no store.

Every detail has ``trial_uid`` (str, unique per trial) and ``t_s`` (seconds since the trial
started). A trial's stream is ``trial_start`` (its key and session, :data:`START_FIELDS`),
then timeline events (:data:`TIMELINE_KINDS`), then ``trial_end`` (the Trials JSON result
fields, :func:`trial_end_detail`). Trials of one session run one after another.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping

from study.schema import EVENT_KINDS
from study.store import KEY_FIELDS

TIMELINE_KINDS = tuple(k for k in EVENT_KINDS if k not in ("trial_start", "trial_end"))

#: trial_start detail fields beyond trial_uid / t_s -> type; ``seed`` is the batch seed,
#: ``trial_seed`` the trial's own (the Trials JSON ``seed``); ``checkpoint`` may be "".
START_FIELDS: dict[str, type] = {"session_uid": str, "object": str, "setting": str, "repeat": int, "seed": int,
                                 "trial_seed": int, "policy": str, "checkpoint": str}
#: optional trial_start fields: the participant's pseudonymous code, the session mode
OPTIONAL_START_FIELDS: dict[str, type] = {"participant": str, "mode": str}

#: Trials JSON result fields a trial_end carries (besides extra scalar fields such as grip)
END_FIELDS = ("outcome", "failures", "time_to_handover_s", "grasp_attempts", "min_hand_distance_m",
              "max_ee_speed_mps", "protective_stops", "sim_time_s")


class TrialEventError(ValueError):
    """A trial event the stream contract refuses; the message names the kind and field."""


def _scalar(v):
    """``v`` as a plain str, bool, int or float (numpy scalars too), or None if it is none of them."""
    if isinstance(v, (str, bool)):
        return v
    if isinstance(v, numbers.Integral):
        return int(v)
    if isinstance(v, numbers.Real) and math.isfinite(v):
        return float(v)
    return None


def _flat(where: str, fields: Mapping) -> dict:
    out = {k: _scalar(v) for k, v in fields.items()}
    bad = {k: fields[k] for k, v in out.items() if v is None}
    if bad:
        raise TrialEventError(f"{where}: detail values must be str, int, finite float or bool, got {bad!r}")
    return out


def _typed(where: str, detail: Mapping, field: str, kind: type):
    if field not in detail:
        raise TrialEventError(f"{where}: missing detail field {field!r} ({kind.__name__})")
    v = detail[field]
    if kind is float:
        ok = isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v) and v >= 0
        expected = "a finite number >= 0"
    elif kind is int:
        ok = isinstance(v, numbers.Integral) and not isinstance(v, bool)
        expected = "an integer"
    else:
        ok = isinstance(v, str) and (bool(v) or field == "checkpoint")
        expected = "a string" if field == "checkpoint" else "a non-empty string"
    if not ok:
        raise TrialEventError(f"{where}: detail field {field!r} must be {expected}, got {v!r}")
    return float(v) if kind is float else v


def stamp(detail: Mapping) -> tuple[str, float]:
    """``(trial_uid, t_s)`` of any event's detail; TrialEventError if either is missing or bad."""
    return _typed("trial event", detail, "trial_uid", str), _typed("trial event", detail, "t_s", float)


def trial_start_detail(*, trial_uid: str, session_uid: str, object: str, setting: str, repeat: int, seed: int,
                       trial_seed: int, policy: str, checkpoint: str = "", **optional) -> dict:
    """The ``trial_start`` detail (``t_s`` = 0); ``optional``: :data:`OPTIONAL_START_FIELDS`."""
    unknown = sorted(set(optional) - set(OPTIONAL_START_FIELDS))
    if unknown:
        raise TrialEventError(f"trial_start: unknown fields {unknown}; optional ones are {list(OPTIONAL_START_FIELDS)}")
    detail = {"trial_uid": trial_uid, "t_s": 0.0, "session_uid": session_uid, "object": object, "setting": setting,
              "repeat": repeat, "seed": seed, "trial_seed": trial_seed, "policy": policy, "checkpoint": checkpoint,
              **optional}
    parse_trial_start(detail)
    return detail


def parse_trial_start(detail: Mapping) -> dict:
    """The checked :data:`START_FIELDS` (and any optional ones) of a ``trial_start`` detail."""
    stamp(detail)
    out = {f: _typed("trial_start", detail, f, kind) for f, kind in START_FIELDS.items()}
    out.update({f: _typed("trial_start", detail, f, kind) for f, kind in OPTIONAL_START_FIELDS.items() if f in detail})
    return out


def trial_end_detail(result_json: Mapping, *, trial_uid: str, t_s: float) -> dict:
    """The ``trial_end`` detail of a Trials JSON record (``TrialResult.to_json()``): the
    result fields flat, ``failures`` and ``close_reasons`` comma-separated ("" when none; an
    unknown reason "-"), null fields omitted,
    extra scalar fields (``grip``, ``error``) kept; the key fields (``KEY_FIELDS``) are left
    to trial_start."""
    missing = [f for f in END_FIELDS if f not in result_json and f != "sim_time_s"]
    if missing:
        raise TrialEventError(f"trial_end: the result lacks Trials JSON fields {missing}")
    failures = result_json["failures"]
    if not isinstance(failures, (list, tuple)) or not all(isinstance(f, str) and f and "," not in f
                                                         for f in failures):
        raise TrialEventError(f"trial_end: 'failures' must be a list of failure kinds, got {failures!r}")
    fields = {k: v for k, v in result_json.items() if k not in KEY_FIELDS and v is not None}
    fields["failures"] = ",".join(failures)
    if "close_reasons" in fields:  # per attempt, "-" where the reason is unknown (a live trial)
        fields["close_reasons"] = ",".join("-" if r is None else str(r) for r in fields["close_reasons"])
    return _flat("trial_end", {"trial_uid": trial_uid, "t_s": float(t_s), **fields})


def result_from_end_detail(detail: Mapping) -> dict:
    """The result part of the Trials JSON record a ``trial_end`` detail was made from (the
    inverse of :func:`trial_end_detail`; add the key fields from trial_start). Field types
    are left to the store's validation, which names the field."""
    stamp(detail)
    failures = detail.get("failures")
    if not isinstance(failures, str):
        raise TrialEventError(f"trial_end: detail field 'failures' must be a comma-separated string, got {failures!r}")
    out = {k: v for k, v in detail.items() if k not in ("trial_uid", "t_s")}
    out["failures"] = failures.split(",") if failures else []
    if isinstance(out.get("close_reasons"), str):
        out["close_reasons"] = [None if r == "-" else r for r in out["close_reasons"].split(",")] if out["close_reasons"] else []
    for f in END_FIELDS:
        out.setdefault(f, None)
    return out


def timeline_detail(event: Mapping, *, trial_uid: str) -> tuple[str, dict]:
    """``(kind, detail)`` of a timeline event ``{"t_s", "kind", "detail"?}`` (as in
    ``TrialRunner.timeline()``), its own detail flattened in beside trial_uid and t_s."""
    kind = event.get("kind")
    if kind not in TIMELINE_KINDS:
        raise TrialEventError(f"timeline event: kind {kind!r} is not one of {list(TIMELINE_KINDS)}")
    own = dict(event.get("detail") or {})
    clash = sorted(set(own) & {"trial_uid", "t_s"})
    if clash:
        raise TrialEventError(f"timeline event {kind}: detail may not carry {clash}")
    return kind, _flat(f"timeline event {kind}", {"trial_uid": trial_uid, "t_s": float(event["t_s"]), **own})


def trial_stream(start: Mapping, result_json: Mapping, timeline: Iterable[Mapping]) -> list[tuple[str, dict]]:
    """The whole stream of a finished trial, ``[(kind, detail), ...]``: ``start`` (a
    :func:`trial_start_detail`), the timeline's events, then the trial_end at the time of
    the timeline's ``trial_end`` (else its last event)."""
    uid = start["trial_uid"]
    timeline = list(timeline)
    body = [timeline_detail(e, trial_uid=uid) for e in timeline if e["kind"] not in ("trial_start", "trial_end")]
    ends = [float(e["t_s"]) for e in timeline if e["kind"] == "trial_end"]
    t_end = ends[-1] if ends else max((float(e["t_s"]) for e in timeline), default=0.0)
    return [("trial_start", dict(start)), *body, ("trial_end", trial_end_detail(result_json, trial_uid=uid, t_s=t_end))]


def stored_event(kind: str, detail: Mapping) -> dict:
    """The study-store event ``{"t_s", "kind", "detail"}`` of a stream event: the stamp and
    what the store keeps in columns (a trial_start's key and session fields, a trial_end's
    result) are left out of ``detail``, so it equals the timeline event it came from."""
    _, t_s = stamp(detail)
    if kind == "trial_start":
        drop = {"trial_uid", "t_s", *START_FIELDS, *OPTIONAL_START_FIELDS}
    elif kind == "trial_end":
        drop = set(detail)
    else:
        drop = {"trial_uid", "t_s"}
    return {"t_s": t_s, "kind": kind, "detail": {k: v for k, v in detail.items() if k not in drop}}
