"""Export a study database: tidy tables (CSV + Parquet), summary JSON, figures, HTML report.

``export_study(db, out_dir)`` opens the store (which migrates an older schema first) and
writes, under ``out_dir``:

- ``trials.csv/.parquet``: one row per trial (session, participant code, policy, object,
  setting, repeat, seed, outcome, failure flags as booleans, time to handover, grasp
  attempts, safety numbers and the trial's Hoffman fluency metrics from its events);
- ``events.csv/.parquet``, ``answers.csv/.parquet`` (questionnaire answers, with the
  statement's construct and the reverse-coded value), ``sessions.csv/.parquet``;
- ``incomplete.csv/.parquet``: trials that never finished (``incomplete``: left in flight
  by a killed recorder, or still ``in_flight`` while a recorder writes), with their key and
  event count. They have no result, so they are in no other table and in no count or rate;
  ``summary.json`` counts them under ``incomplete``;
- ``summary_by_{object,setting,participant,policy}.csv/.parquet`` and
  ``summary_by_object_setting.csv/.parquet``: success rate with counts (n, successes), time
  to handover (n, mean, std, median, min, max over successes), grasp attempts, failure rates
  and mean fluency per group;
- ``likert.csv/.parquet``: per statement, the answer counts and agreement shares;
- ``summary.json``: the overall numbers under the same names and definitions as
  ``sim_handover.trial.batch.summarize`` (so they match the Trials JSON of the same runs: n,
  success_rate, by_setting, by_object, failure_rates, error_rate, mean_time_to_handover_s,
  mean_grasp_attempts), plus the grouped tables, fluency, questionnaire and sessions;
- the figures (:mod:`study.figures`) and ``report.html`` (:mod:`study.report`).
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from core.outcomes import summarize
from study import metrics
from study.questionnaire import Questionnaire, load_questionnaire
from study.schema import FAILURES, SCHEMA_VERSION
from study.store import StudyStore

FLUENCY_COLUMNS = ("duration_s", "robot_idle", "human_idle", "concurrent_activity", "functional_delay",
                   "functional_delay_s")


# --- rows ------------------------------------------------------------------------------

def trial_fluency(events: list[Mapping]) -> dict | None:
    """Hoffman fluency of one trial's events, or None when the timeline has no window or is malformed."""
    try:
        return metrics.fluency(events)
    except ValueError:
        return None


def without_free_text(detail: Mapping) -> dict:
    """An event's detail with its text values removed (researcher notes, messages): only
    numbers and flags remain, which identify no one."""
    return {k: v for k, v in detail.items() if isinstance(v, (bool, int, float))}


def trial_rows(store: StudyStore, drop_free_text: bool = False) -> tuple[list[dict], list[dict], dict]:
    """(trial rows, event rows, per-trial fluency dicts by trial id)."""
    codes = {p["id"]: p["code"] for p in store.participants()}
    events_by_trial: dict[int, list] = defaultdict(list)
    for e in store.events():
        events_by_trial[e["trial_id"]].append(e)
    rows, event_rows, flu = [], [], {}
    for t in store.trials():
        evs = events_by_trial.get(t["id"], [])
        f = trial_fluency(evs)
        flu[t["id"]] = f
        row = {
            "trial_id": t["id"], "session_id": t["session_id"], "participant_id": t["participant_id"],
            "participant": codes.get(t["participant_id"]), "policy": t["policy"], "object": t["object"],
            "setting": t["setting"], "repeat": t["repeat"], "seed": t["seed"], "outcome": t["outcome"],
            "success": t["outcome"] == "success", "failures": ";".join(t["failures"]),
            **{f"failure_{k}": k in t["failures"] for k in FAILURES},
            "error": t["outcome"] == "error",
            "time_to_handover_s": t["time_to_handover_s"], "grasp_attempts": t["grasp_attempts"],
            "min_hand_distance_m": t["min_hand_distance_m"], "max_ee_speed_mps": t["max_ee_speed_mps"],
            "protective_stops": t["protective_stops"], "sim_time_s": t["sim_time_s"],
            "n_events": len(evs),
            **{f"fluency_{k}": (float(f[k]) if f else None) for k in FLUENCY_COLUMNS},
            "recorded_at": t["recorded_at"],
        }
        rows.append(row)
        for e in evs:
            event_rows.append({"event_id": e["id"], "trial_id": t["id"], "session_id": t["session_id"],
                               "participant": row["participant"], "policy": t["policy"], "object": t["object"],
                               "setting": t["setting"], "repeat": t["repeat"], "t_s": float(e["t_s"]),
                               "kind": e["kind"],
                               "detail": json.dumps(without_free_text(e["detail"]) if drop_free_text else e["detail"],
                                                    sort_keys=True)})
    return rows, event_rows, flu


def incomplete_rows(store: StudyStore) -> list[dict]:
    """Trials without a result (``incomplete`` or ``in_flight``): their key and event count."""
    codes = {p["id"]: p["code"] for p in store.participants()}
    return [{"trial_id": t["id"], "session_id": t["session_id"], "participant": codes.get(t["participant_id"]),
             "policy": t["policy"], "object": t["object"], "setting": t["setting"], "repeat": t["repeat"],
             "seed": t["seed"], "status": t["status"], "n_events": len(store.events(t["id"])),
             "recorded_at": t["recorded_at"]}
            for t in store.trials(status=None) if t["status"] != "complete"]


def group_rows(trials: list[Mapping], fluency_by_id: Mapping, by: str | tuple[str, ...]) -> list[dict]:
    """One summary row per group: success with counts, time, attempts, failures, fluency."""
    fields = (by,) if isinstance(by, str) else tuple(by)
    out = []
    for key, ts in metrics.group_by(trials, fields if len(fields) > 1 else fields[0]).items():
        key = key if isinstance(key, tuple) else (key,)
        s, tt = metrics.success_rate(ts), metrics.time_to_handover(ts)
        ga, fr = metrics.grasp_attempts(ts), metrics.failure_rates(ts)
        flu = metrics.fluency_summary([fluency_by_id[t["trial_id"]] for t in ts
                                       if fluency_by_id.get(t["trial_id"])])
        row = dict(zip(fields, key))
        row.update({"n": s["n"], "successes": s["successes"], "success_rate": s["success_rate"],
                    "time_n": tt["n"], "time_mean_s": tt["mean"], "time_std_s": tt["std"],
                    "time_median_s": tt["median"], "time_min_s": tt["min"], "time_max_s": tt["max"],
                    "attempts_mean": ga["mean"], "attempts_total": ga["total"]})
        for k in FAILURES:
            row[f"{k}_n"] = fr["counts"][k]
            row[f"{k}_rate"] = fr["rates"][k]
        row["any_failure_rate"] = fr["any_rate"]
        row["error_rate"] = sum(t["outcome"] == "error" for t in ts) / len(ts)
        row["fluency_n"] = flu["n"]
        for k in metrics.FLUENCY_FRACTIONS:
            row[f"{k}_mean"] = flu[k]["mean"]
        out.append(row)
    return out


def answer_rows(store: StudyStore, q: Questionnaire) -> list[dict]:
    codes = {p["id"]: p["code"] for p in store.participants()}
    rows = []
    for a in store.answers():
        st = q.statement(a["statement_id"])
        reverse = bool(st and st.reverse)
        rows.append({"answer_id": a["id"], "participant_id": a["participant_id"],
                     "participant": codes.get(a["participant_id"]), "session_id": a["session_id"],
                     "statement_id": a["statement_id"], "construct": st.construct if st else None,
                     "text": st.text if st else None, "reverse": reverse, "value": a["value"],
                     "scale": a["scale"], "value_coded": (a["scale"] + 1 - a["value"]) if reverse else a["value"],
                     "answered_at": a["answered_at"]})
    return rows


def likert_rows(answers: list[Mapping], q: Questionnaire) -> list[dict]:
    """Per statement (questionnaire order first, then unknown ids): raw answer counts
    (agreement as worded) and the reverse-coded mean."""
    summ = metrics.likert_summary(answers, reverse=q.reverse_ids)
    raw = metrics.likert_summary(answers)
    ids = [s.id for s in q.statements if s.id in raw] + [k for k in raw if q.statement(k) is None]
    rows = []
    for sid in ids:
        st = q.statement(sid)
        r = raw[sid]
        scale = max(int(a["scale"]) for a in answers if a["statement_id"] == sid)
        mid = (scale + 1) / 2
        counts = {v: sum(1 for a in answers if a["statement_id"] == sid and int(a["value"]) == v)
                  for v in range(1, scale + 1)}
        n = r["n"]
        rows.append({"statement_id": sid, "text": st.text if st else sid, "construct": st.construct if st else None,
                     "reverse": bool(st and st.reverse), "n": n, "scale": scale,
                     "mean": r["mean"], "median": r["median"], "std": r["std"], "mean_coded": summ[sid]["mean"],
                     "agree_share": sum(c for v, c in counts.items() if v > mid) / n,
                     "neutral_share": sum(c for v, c in counts.items() if v == mid) / n,
                     "disagree_share": sum(c for v, c in counts.items() if v < mid) / n,
                     **{f"count_{v}": c for v, c in counts.items()}})
    return rows


# --- writers ---------------------------------------------------------------------------

def _columns(rows: list[Mapping], columns: Iterable[str] | None) -> list[str]:
    cols = list(columns or [])
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    return cols


def write_table(rows: list[Mapping], out_dir: Path, name: str, columns: Iterable[str] | None = None) -> list[Path]:
    """``name.csv`` and ``name.parquet`` (same columns; an empty table keeps its header)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = _columns(rows, columns)
    csv_path, pq_path = out_dir / f"{name}.csv", out_dir / f"{name}.parquet"
    with csv_path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})
    full = [{k: r.get(k) for k in cols} for r in rows]
    table = pa.Table.from_pylist(full) if full else pa.table({k: pa.array([], pa.null()) for k in cols})
    pq.write_table(table, pq_path)
    return [csv_path, pq_path]


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def export_study(db_path: str | Path, out_dir: str | Path, questionnaire: str | Path | Questionnaire | None = None,
                 *, figures: bool = True, report: bool = True, drop_free_text: bool = False) -> dict:
    """Export the study in ``db_path`` to ``out_dir``; returns ``{"out_dir", "files", "summary"}``.

    Raises FileNotFoundError for a missing database (opening would create an empty one),
    :class:`study.questionnaire.QuestionnaireError` for a bad questionnaire file.
    """
    db_path, out_dir = Path(db_path), Path(out_dir)
    if not db_path.is_file():
        raise FileNotFoundError(f"{db_path}: no such study database")
    q = questionnaire if isinstance(questionnaire, Questionnaire) else load_questionnaire(questionnaire)
    out_dir.mkdir(parents=True, exist_ok=True)
    with StudyStore(db_path) as store:      # opening migrates an older schema
        sessions = store.sessions()
        trials, events, flu = trial_rows(store, drop_free_text)
        answers = answer_rows(store, q)
        stored = store.trials()
        unfinished = incomplete_rows(store)
    files: list[Path] = []
    files += write_table(trials, out_dir, "trials")
    files += write_table(events, out_dir, "events", ["event_id", "trial_id", "session_id", "participant", "policy",
                                                     "object", "setting", "repeat", "t_s", "kind", "detail"])
    files += write_table(answers, out_dir, "answers", ["answer_id", "participant_id", "participant", "session_id",
                                                       "statement_id", "construct", "text", "reverse", "value",
                                                       "scale", "value_coded", "answered_at"])
    files += write_table(unfinished, out_dir, "incomplete", ["trial_id", "session_id", "participant", "policy",
                                                             "object", "setting", "repeat", "seed", "status",
                                                             "n_events", "recorded_at"])
    session_rows = [{"session_id": s["id"], "participant_id": s["participant_id"], "policy": s["policy"],
                     "checkpoint": s["checkpoint"], "software_version": s["software_version"], "seed": s["seed"],
                     "mode": s["mode"], "started_at": s["started_at"], "ended_at": s["ended_at"],
                     "n_trials": sum(t["session_id"] == s["id"] for t in trials),
                     "n_incomplete": sum(t["session_id"] == s["id"] for t in unfinished)} for s in sessions]
    files += write_table(session_rows, out_dir, "sessions")
    groups = {}
    for name, by in (("object", "object"), ("setting", "setting"), ("participant", "participant"),
                     ("policy", "policy"), ("object_setting", ("object", "setting"))):
        groups[name] = group_rows(trials, flu, by)
        files += write_table(groups[name], out_dir, f"summary_by_{name}")
    likert = likert_rows(answers, q) if answers else []
    files += write_table(likert, out_dir, "likert", ["statement_id", "text", "construct", "reverse", "n", "scale",
                                                     "mean", "median", "std", "mean_coded", "agree_share",
                                                     "neutral_share", "disagree_share"])
    flu_all = metrics.fluency_summary([f for f in flu.values() if f])
    summary = {
        **summarize(stored),
        "schema": "handover.study_export/1",
        "db_schema_version": SCHEMA_VERSION,
        "successes": sum(t["success"] for t in trials),
        "incomplete": {"n": len(unfinished), "in_flight": sum(t["status"] == "in_flight" for t in unfinished),
                       "trials": unfinished},
        "time_to_handover_s": metrics.time_to_handover(trials),
        "grasp_attempts": metrics.grasp_attempts(trials),
        "failures": metrics.failure_rates(stored),
        "fluency": flu_all,
        "groups": groups,
        "questionnaire": {"source": q.source, "points": q.points, "labels": list(q.labels),
                          "statements": [{"id": s.id, "text": s.text, "construct": s.construct, "reverse": s.reverse}
                                         for s in q.statements],
                          "n_answers": len(answers), "by_statement": likert},
        "sessions": session_rows,
        "participants": sorted({t["participant"] for t in trials if t["participant"]}),
    }
    summary_path = out_dir / "summary.json"
    summary_path.write_text(json.dumps(summary, indent=1, default=_json_default), encoding="utf-8")
    files.append(summary_path)
    figs: dict[str, Path] = {}
    if figures:
        from study.figures import make_figures

        figs = make_figures(trials, likert, q, out_dir)
        files += list(figs.values())
    if report:
        from study.report import write_report

        files.append(write_report(out_dir / "report.html", summary, groups, figs, db_path=db_path))
    return {"out_dir": out_dir, "files": files, "summary": summary, "figures": figs}
