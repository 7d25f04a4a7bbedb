"""The study store: participants, sessions, trials, events and questionnaire answers in SQLite.

Durability: the database runs in WAL journal mode with ``synchronous = FULL``. A trial is
written either in one go, together with its events in ONE transaction (:meth:`StudyStore.record_trial`),
or as it happens (the recorder node): :meth:`~StudyStore.begin_trial` commits a row marked
``in_flight``, :meth:`~StudyStore.append_event` commits each event, and
:meth:`~StudyStore.finish_trial` fills in the result and marks it ``complete`` in one
transaction. Either way a writer killed at any moment loses at most the trial it was
writing, never a committed one, and never leaves a complete trial without its events; the
next recorder's :meth:`~StudyStore.recover` marks a trial left in flight ``incomplete``.

Readers return plain dicts and lists (JSON columns decoded). A trial dict is the stored
row: ``id, session_id, participant_id, trial_uid, status, policy, object, setting, repeat,
seed, outcome, failures, time_to_handover_s, grasp_attempts, min_hand_distance_m,
max_ee_speed_mps, protective_stops, sim_time_s, extra, recorded_at`` (``policy`` comes from
its session; the result fields are None unless ``status`` is ``complete``);
:func:`to_trial_json` turns a complete one back into the Trials JSON record it was recorded from.
"""

from __future__ import annotations

import json
import math
import numbers
import sqlite3
from collections.abc import Iterable, Mapping
from datetime import datetime, timezone
from pathlib import Path

from study.schema import EVENT_KINDS, FAILURES, OUTCOMES, TRIAL_STATUSES, migrate

# Trials JSON fields (docs/architecture.md, "Trials JSON") -> (kind, nullable, required)
TRIAL_FIELDS: dict[str, tuple[str, bool, bool]] = {
    "object": ("str", False, True),
    "setting": ("str", False, True),
    "repeat": ("int", False, True),
    "seed": ("int", False, True),
    "outcome": ("outcome", False, True),
    "failures": ("failures", False, True),
    "time_to_handover_s": ("float", True, True),
    "grasp_attempts": ("count", False, True),
    "min_hand_distance_m": ("float", True, True),
    "max_ee_speed_mps": ("float", True, True),
    "protective_stops": ("count", False, True),
    "sim_time_s": ("float", True, False),  # error records (batch.error_trial) carry none
}
_EXPECTED = {"str": "a non-empty string", "int": "an integer", "count": "a non-negative integer",
             "float": "a finite number", "outcome": f"one of {list(OUTCOMES)}",
             "failures": f"a list of distinct failure kinds from {list(FAILURES)}"}


class StudyDataError(ValueError):
    """Input that the store refuses; the message names the field and what was expected."""


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def _check_value(where: str, field: str, value, kind: str, nullable: bool):
    """The value converted to a plain Python type, or StudyDataError."""
    def bad():
        null = " or null" if nullable else ""
        return StudyDataError(f"{where}: field {field!r} must be {_EXPECTED[kind]}{null}, got {value!r}")
    if value is None:
        if nullable:
            return None
        raise bad()
    if kind == "str":
        if not isinstance(value, str) or not value:
            raise bad()
        return value
    if kind in ("int", "count"):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise bad()
        if kind == "count" and value < 0:
            raise bad()
        return int(value)
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(float(value)):
            raise bad()
        return float(value)
    if kind == "outcome":
        if value not in OUTCOMES:
            raise bad()
        return value
    if kind == "failures":
        if not isinstance(value, (list, tuple)) or any(f not in FAILURES for f in value) \
                or len(set(value)) != len(value):
            raise bad()
        return list(value)
    raise AssertionError(kind)


KEY_FIELDS = ("object", "setting", "repeat", "seed")  # identify a trial; known when it begins


def validate_trial(trial: Mapping) -> tuple[dict, dict]:
    """Split a Trials JSON record into (checked columns, extra fields); StudyDataError if bad."""
    if not isinstance(trial, Mapping):
        raise StudyDataError(f"trial: expected a dict (a Trials JSON record), got {type(trial).__name__}")
    cols = {}
    for field, (kind, nullable, required) in TRIAL_FIELDS.items():
        if field not in trial:
            if required:
                raise StudyDataError(f"trial: missing field {field!r} (expected {_EXPECTED[kind]}"
                                     f"{' or null' if nullable else ''})")
            cols[field] = None
            continue
        cols[field] = _check_value("trial", field, trial[field], kind, nullable)
    extra = {k: v for k, v in trial.items() if k not in TRIAL_FIELDS}
    try:
        json.dumps(extra, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise StudyDataError(f"trial: extra fields {sorted(extra)} are not JSON-serialisable: {e}") from None
    return cols, extra


def validate_answers(answers: Mapping[str, int] | Iterable[tuple[str, int]], scale: int) -> list[tuple[str, int]]:
    """(statement id, value) rows of questionnaire answers on a ``scale``-point scale; StudyDataError if bad."""
    if isinstance(scale, bool) or not isinstance(scale, numbers.Integral) or scale < 2:
        raise StudyDataError(f"answers: 'scale' must be an integer >= 2 (number of points), got {scale!r}")
    items = list(answers.items() if isinstance(answers, Mapping) else answers)
    if not items:
        raise StudyDataError("answers: no answers given")
    rows = []
    for statement, value in items:
        if not isinstance(statement, str) or not statement:
            raise StudyDataError(f"answers: statement id must be a non-empty string, got {statement!r}")
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 1 <= value <= scale:
            raise StudyDataError(f"answers: statement {statement!r}: value must be an integer in 1..{scale}, "
                                 f"got {value!r}")
        rows.append((statement, int(value)))
    return rows


def validate_event(index: int, event) -> tuple[float, str, str]:
    """(t_s, kind, detail JSON) of one event dict ``{"t_s", "kind", "detail"?}``."""
    where = f"event {index}"
    if not isinstance(event, Mapping):
        raise StudyDataError(f"{where}: expected a dict with 't_s' and 'kind', got {event!r}")
    for k in ("t_s", "kind"):
        if k not in event:
            raise StudyDataError(f"{where}: missing field {k!r}")
    t = event["t_s"]
    if isinstance(t, bool) or not isinstance(t, numbers.Real) or not math.isfinite(float(t)) or t < 0:
        raise StudyDataError(f"{where}: field 't_s' must be a finite number >= 0 (seconds since trial start), got {t!r}")
    kind = event["kind"]
    if kind not in EVENT_KINDS:
        raise StudyDataError(f"{where}: unknown kind {kind!r}; expected one of {list(EVENT_KINDS)}")
    unknown = set(event) - {"t_s", "kind", "detail"}
    if unknown:
        raise StudyDataError(f"{where}: unknown fields {sorted(unknown)}; put them in 'detail'")
    detail = event.get("detail") or {}
    if not isinstance(detail, Mapping):
        raise StudyDataError(f"{where}: field 'detail' must be a dict, got {detail!r}")
    try:
        text = json.dumps(dict(detail), allow_nan=False)
    except (TypeError, ValueError) as e:
        raise StudyDataError(f"{where}: 'detail' is not JSON-serialisable: {e}") from None
    return float(t), kind, text


def to_trial_json(row: Mapping) -> dict:
    """The Trials JSON record a stored trial was recorded from (columns + extra fields)."""
    out = {k: row[k] for k in TRIAL_FIELDS}
    out.update(row.get("extra") or {})
    return out


def _dict_row(cursor: sqlite3.Cursor, row: tuple) -> dict:
    return {d[0]: v for d, v in zip(cursor.description, row)}


_JSON_COLUMNS = {"config": dict, "failures": list, "extra": dict, "detail": dict}


def _decode(row: dict) -> dict:
    for k, _ in _JSON_COLUMNS.items():
        if k in row and isinstance(row[k], str):
            row[k] = json.loads(row[k])
    return row


class StudyStore:
    """A study database at ``path`` (created and migrated on open). Use as a context manager.

    The store is single-connection and not thread-safe; open one per process or thread
    (WAL lets readers in other processes run while a recorder writes).
    """

    def __init__(self, path: str | Path, *, timeout_s: float = 30.0):
        self.path = str(path)
        self.conn = sqlite3.connect(self.path, timeout=timeout_s, isolation_level=None)
        try:
            self.conn.row_factory = _dict_row
            mode = self.conn.execute("PRAGMA journal_mode = WAL").fetchone()["journal_mode"]
            if mode != "wal" and self.path != ":memory:" and not self.path.startswith("file::memory:"):
                raise RuntimeError(f"{self.path}: could not switch to WAL journal mode (got {mode!r})")
            self.conn.execute("PRAGMA synchronous = FULL")
            self.conn.execute(f"PRAGMA busy_timeout = {int(timeout_s * 1000)}")
            migrate(self.conn)
            self.conn.execute("PRAGMA foreign_keys = ON")
        except BaseException:
            self.conn.close()
            raise

    # -- lifecycle ------------------------------------------------------------------------
    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> "StudyStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _write(self):
        return _Transaction(self.conn)

    # -- writers --------------------------------------------------------------------------
    def add_participant(self, code: str, *, age: int | None = None, handedness: str | None = None,
                        notes: str | None = None, extra: Mapping | None = None) -> int:
        """A participant by pseudonymous ``code`` (unique); returns its id."""
        code = _check_value("participant", "code", code, "str", False)
        age = _check_value("participant", "age", age, "count", True)
        if handedness is not None and handedness not in ("left", "right", "ambidextrous"):
            raise StudyDataError(f"participant: field 'handedness' must be 'left', 'right', 'ambidextrous' "
                                 f"or null, got {handedness!r}")
        with self._write() as c:
            if c.execute("SELECT 1 FROM participants WHERE code = ?", (code,)).fetchone():
                raise StudyDataError(f"participant: code {code!r} already exists")
            cur = c.execute("INSERT INTO participants (code, age, handedness, notes, extra, created_at) "
                            "VALUES (?, ?, ?, ?, ?, ?)",
                            (code, age, handedness, notes, json.dumps(dict(extra or {})), now_iso()))
            return cur.lastrowid

    def ensure_participant(self, code: str) -> int:
        """The id of the participant with ``code``, added if new."""
        code = _check_value("participant", "code", code, "str", False)
        row = self.conn.execute("SELECT id FROM participants WHERE code = ?", (code,)).fetchone()
        return row["id"] if row else self.add_participant(code)

    def start_session(self, policy: str, software_version: str, *, checkpoint: str | None = None,
                      seed: int | None = None, mode: str | None = None, config: Mapping | None = None,
                      participant_id: int | None = None, started_at: str | None = None,
                      session_uid: str | None = None) -> int:
        """Open a session (everything needed to replay it: policy, checkpoint, software
        version, seed, config); returns its id. ``session_uid``: the id a trial-event stream
        gives the session (unique), so a restarted recorder finds it again."""
        policy = _check_value("session", "policy", policy, "str", False)
        session_uid = _check_value("session", "session_uid", session_uid, "str", True)
        software_version = _check_value("session", "software_version", software_version, "str", False)
        seed = _check_value("session", "seed", seed, "int", True)
        if config is not None and not isinstance(config, Mapping):
            raise StudyDataError(f"session: field 'config' must be a dict or null, got {type(config).__name__}")
        try:
            config_text = json.dumps(dict(config or {}), allow_nan=False, sort_keys=True)
        except (TypeError, ValueError) as e:
            raise StudyDataError(f"session: 'config' is not JSON-serialisable: {e}") from None
        with self._write() as c:
            if participant_id is not None:
                self._require(c, "participants", participant_id, "session: participant_id")
            if session_uid is not None and c.execute("SELECT 1 FROM sessions WHERE session_uid = ?",
                                                     (session_uid,)).fetchone():
                raise StudyDataError(f"session: session_uid {session_uid!r} already exists")
            cur = c.execute("INSERT INTO sessions (participant_id, policy, checkpoint, software_version, seed, "
                            "mode, config, started_at, session_uid) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                            (participant_id, policy, checkpoint, software_version, seed, mode, config_text,
                             started_at or now_iso(), session_uid))
            return cur.lastrowid

    def end_session(self, session_id: int, *, ended_at: str | None = None) -> None:
        with self._write() as c:
            row = self._require(c, "sessions", session_id, "end_session: session_id")
            if row["ended_at"] is not None:
                raise StudyDataError(f"end_session: session {session_id} already ended at {row['ended_at']}")
            c.execute("UPDATE sessions SET ended_at = ? WHERE id = ?", (ended_at or now_iso(), session_id))

    def record_trial(self, session_id: int, trial: Mapping, events: Iterable[Mapping] = (),
                     participant_id: int | None = None, *, recorded_at: str | None = None) -> int:
        """Store one Trials JSON record and its events atomically; returns the trial id.

        ``events`` are dicts ``{"t_s": seconds since trial start, "kind": one of EVENT_KINDS,
        "detail": dict (optional)}``. ``participant_id`` defaults to the session's. Fields
        outside the Trials JSON schema (``grip``, ``error``, ...) go to ``extra``. On any
        error nothing of the trial is written.
        """
        cols, extra = validate_trial(trial)
        events = list(events)
        with self._write() as c:
            participant_id = self._open_session_participant(c, "record_trial", session_id, participant_id)
            cur = c.execute(
                "INSERT INTO trials (session_id, participant_id, object, setting, repeat, seed, outcome, failures, "
                "time_to_handover_s, grasp_attempts, min_hand_distance_m, max_ee_speed_mps, protective_stops, "
                "sim_time_s, extra, recorded_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (session_id, participant_id, cols["object"], cols["setting"], cols["repeat"], cols["seed"],
                 cols["outcome"], json.dumps(cols["failures"]), cols["time_to_handover_s"], cols["grasp_attempts"],
                 cols["min_hand_distance_m"], cols["max_ee_speed_mps"], cols["protective_stops"],
                 cols["sim_time_s"], json.dumps(extra, allow_nan=False), recorded_at or now_iso()))
            trial_id = cur.lastrowid
            # events are checked as they are written: a bad one rolls back the trial too
            self._insert_events(c, trial_id, events)
            return trial_id

    def begin_trial(self, session_id: int, key: Mapping, events: Iterable[Mapping] = (), *, trial_uid: str,
                    participant_id: int | None = None, recorded_at: str | None = None) -> int:
        """Commit a trial that has started, with its first ``events``: its key (``object,
        setting, repeat, seed``, the Trials JSON fields) and stream id ``trial_uid``
        (unique), marked ``in_flight``; returns its id. More events follow with
        :meth:`append_event`, the result with :meth:`finish_trial`."""
        trial_uid = _check_value("begin_trial", "trial_uid", trial_uid, "str", False)
        if not isinstance(key, Mapping):
            raise StudyDataError(f"begin_trial: expected a dict with {list(KEY_FIELDS)}, got {type(key).__name__}")
        cols = {}
        for field in KEY_FIELDS:
            if field not in key:
                raise StudyDataError(f"begin_trial: missing field {field!r}")
            cols[field] = _check_value("begin_trial", field, key[field], *TRIAL_FIELDS[field][:2])
        with self._write() as c:
            participant_id = self._open_session_participant(c, "begin_trial", session_id, participant_id)
            if c.execute("SELECT 1 FROM trials WHERE trial_uid = ?", (trial_uid,)).fetchone():
                raise StudyDataError(f"begin_trial: trial_uid {trial_uid!r} already exists")
            trial_id = c.execute(
                "INSERT INTO trials (session_id, participant_id, trial_uid, status, object, setting, repeat, seed, "
                "recorded_at) VALUES (?, ?, ?, 'in_flight', ?, ?, ?, ?, ?)",
                (session_id, participant_id, trial_uid, cols["object"], cols["setting"], cols["repeat"],
                 cols["seed"], recorded_at or now_iso())).lastrowid
            self._insert_events(c, trial_id, list(events))
            return trial_id

    def append_event(self, trial_id: int, event: Mapping) -> int:
        """Commit one event ``{"t_s", "kind", "detail"?}`` of an in-flight trial; returns its id."""
        t, kind, detail = validate_event(0, event)
        with self._write() as c:
            self._in_flight(c, "append_event", trial_id)
            return c.execute("INSERT INTO events (trial_id, t_s, kind, detail) VALUES (?, ?, ?, ?)",
                             (trial_id, t, kind, detail)).lastrowid

    def finish_trial(self, trial_id: int, trial: Mapping, events: Iterable[Mapping] = (), *,
                     recorded_at: str | None = None) -> None:
        """Complete an in-flight trial with its Trials JSON record (whose key fields must be
        the ones it began with) and any last ``events``, in one transaction."""
        cols, extra = validate_trial(trial)
        events = list(events)
        with self._write() as c:
            row = self._in_flight(c, "finish_trial", trial_id)
            changed = [f for f in KEY_FIELDS if row[f] != cols[f]]
            if changed:
                began, says = {f: row[f] for f in changed}, {f: cols[f] for f in changed}
                raise StudyDataError(f"finish_trial: trial {trial_id} began as {began}, the result says {says}")
            c.execute(
                "UPDATE trials SET status = 'complete', outcome = ?, failures = ?, time_to_handover_s = ?, "
                "grasp_attempts = ?, min_hand_distance_m = ?, max_ee_speed_mps = ?, protective_stops = ?, "
                "sim_time_s = ?, extra = ?, recorded_at = ? WHERE id = ?",
                (cols["outcome"], json.dumps(cols["failures"]), cols["time_to_handover_s"], cols["grasp_attempts"],
                 cols["min_hand_distance_m"], cols["max_ee_speed_mps"], cols["protective_stops"],
                 cols["sim_time_s"], json.dumps(extra, allow_nan=False), recorded_at or now_iso(), trial_id))
            self._insert_events(c, trial_id, events)

    def mark_incomplete(self, session_id: int | None = None) -> list[int]:
        """Mark the in-flight trials (of one session, or all) ``incomplete``; returns their ids.
        They keep their key and events; exports count them apart, never as a result."""
        where, args = "status = 'in_flight'", ()
        if session_id is not None:
            where, args = where + " AND session_id = ?", (session_id,)
        with self._write() as c:
            ids = [r["id"] for r in c.execute(f"SELECT id FROM trials WHERE {where} ORDER BY id", args)]
            c.execute(f"UPDATE trials SET status = 'incomplete' WHERE {where}", args)
            return ids

    def recover(self) -> list[int]:
        """At a recorder's start: the trials a killed writer left in flight become
        ``incomplete`` (returns their ids). Call it only while no other recorder writes here;
        a plain reader never calls it."""
        return self.mark_incomplete()

    def import_trials_document(self, doc: Mapping, participant_id: int | None = None) -> int:
        """Record a whole Trials JSON document (``handover trials --out``) as one ended
        session, one transaction per trial; returns the session id."""
        if not isinstance(doc, Mapping) or not isinstance(doc.get("trials"), list):
            raise StudyDataError("import_trials_document: expected a Trials JSON document with a 'trials' list")
        for k in ("policy", "version"):
            if k not in doc:
                raise StudyDataError(f"import_trials_document: missing field {k!r}")
        sid = self.start_session(doc["policy"], doc["version"], checkpoint=doc.get("checkpoint"),
                                 seed=doc.get("seed"), mode=doc.get("mode"), config=doc.get("config"),
                                 participant_id=participant_id)
        for i, t in enumerate(doc["trials"]):
            try:
                self.record_trial(sid, t)
            except StudyDataError as e:
                raise StudyDataError(f"trials[{i}]: {e}") from None
        self.end_session(sid)
        return sid

    def add_answers(self, participant_id: int, answers: Mapping[str, int] | Iterable[tuple[str, int]], *,
                    scale: int, session_id: int | None = None) -> list[int]:
        """Questionnaire answers of one participant (statement id -> value on a ``scale``-point
        scale, 1..scale; e.g. 7 for a 7-point Likert item), all or none; returns their ids."""
        rows = validate_answers(answers, scale)
        ts = now_iso()
        with self._write() as c:
            self._require(c, "participants", participant_id, "answers: participant_id")
            if session_id is not None:
                self._require(c, "sessions", session_id, "answers: session_id")
            return [c.execute("INSERT INTO questionnaire_answers (participant_id, session_id, statement_id, value, "
                              "scale, answered_at) VALUES (?, ?, ?, ?, ?, ?)",
                              (participant_id, session_id, s, v, int(scale), ts)).lastrowid for s, v in rows]

    # -- readers --------------------------------------------------------------------------
    def participants(self) -> list[dict]:
        return [_decode(r) for r in self.conn.execute("SELECT * FROM participants ORDER BY id")]

    def participant(self, participant_id: int) -> dict:
        return _decode(self._require(self.conn, "participants", participant_id, "participant"))

    def sessions(self) -> list[dict]:
        return [_decode(r) for r in self.conn.execute("SELECT * FROM sessions ORDER BY id")]

    def session(self, session_id: int) -> dict:
        return _decode(self._require(self.conn, "sessions", session_id, "session"))

    def trials(self, session_id: int | None = None, participant_id: int | None = None,
               status: str | None = "complete") -> list[dict]:
        """Trials in id order (optionally of one session / participant), with ``policy``:
        the complete ones, or those of another ``status`` (None: all)."""
        where, args = [], []
        if status is not None:
            if status not in TRIAL_STATUSES:
                raise StudyDataError(f"trials: status must be one of {list(TRIAL_STATUSES)} or None, got {status!r}")
            where.append("t.status = ?")
            args.append(status)
        if session_id is not None:
            where.append("t.session_id = ?")
            args.append(session_id)
        if participant_id is not None:
            where.append("t.participant_id = ?")
            args.append(participant_id)
        sql = "SELECT t.*, s.policy AS policy FROM trials t JOIN sessions s ON s.id = t.session_id"
        if where:
            sql += " WHERE " + " AND ".join(where)
        return [_decode(r) for r in self.conn.execute(sql + " ORDER BY t.id", args)]

    def trial(self, trial_id: int) -> dict:
        row = self.conn.execute("SELECT t.*, s.policy AS policy FROM trials t JOIN sessions s ON s.id = t.session_id "
                                "WHERE t.id = ?", (trial_id,)).fetchone()
        if row is None:
            raise KeyError(f"trial: no trials row with id {trial_id}")
        return _decode(row)

    def trial_by_uid(self, trial_uid: str) -> dict | None:
        """The trial a stream named ``trial_uid`` (any status), or None."""
        row = self.conn.execute("SELECT id FROM trials WHERE trial_uid = ?", (trial_uid,)).fetchone()
        return None if row is None else self.trial(row["id"])

    def session_by_uid(self, session_uid: str) -> dict | None:
        row = self.conn.execute("SELECT * FROM sessions WHERE session_uid = ?", (session_uid,)).fetchone()
        return None if row is None else _decode(row)

    def events(self, trial_id: int | None = None) -> list[dict]:
        """Events of one trial (or all) ordered by time, then insertion."""
        if trial_id is None:
            cur = self.conn.execute("SELECT * FROM events ORDER BY trial_id, t_s, id")
        else:
            cur = self.conn.execute("SELECT * FROM events WHERE trial_id = ? ORDER BY t_s, id", (trial_id,))
        return [_decode(r) for r in cur]

    def answers(self, participant_id: int | None = None, session_id: int | None = None) -> list[dict]:
        where, args = [], []
        if participant_id is not None:
            where.append("participant_id = ?")
            args.append(participant_id)
        if session_id is not None:
            where.append("session_id = ?")
            args.append(session_id)
        sql = "SELECT * FROM questionnaire_answers" + (" WHERE " + " AND ".join(where) if where else "")
        return list(self.conn.execute(sql + " ORDER BY id", args))

    def integrity_check(self) -> str:
        return self.conn.execute("PRAGMA integrity_check").fetchone()["integrity_check"]

    def _open_session_participant(self, c, what: str, session_id, participant_id):
        """The participant a new trial of an open session belongs to (default: the session's)."""
        session = self._require(c, "sessions", session_id, f"{what}: session_id")
        if session["ended_at"] is not None:
            raise StudyDataError(f"{what}: session {session_id} ended at {session['ended_at']}")
        if participant_id is None:
            return session["participant_id"]
        self._require(c, "participants", participant_id, f"{what}: participant_id")
        return participant_id

    def _in_flight(self, c, what: str, trial_id) -> dict:
        row = self._require(c, "trials", trial_id, f"{what}: trial_id")
        if row["status"] != "in_flight":
            raise StudyDataError(f"{what}: trial {trial_id} is {row['status']}, not in flight")
        return row

    @staticmethod
    def _insert_events(c, trial_id: int, events: list[Mapping]) -> None:
        for i, ev in enumerate(events):
            t, kind, detail = validate_event(i, ev)
            c.execute("INSERT INTO events (trial_id, t_s, kind, detail) VALUES (?, ?, ?, ?)", (trial_id, t, kind, detail))

    @staticmethod
    def _require(conn, table: str, row_id, what: str) -> dict:
        if isinstance(row_id, bool) or not isinstance(row_id, numbers.Integral):
            raise StudyDataError(f"{what}: expected an integer id, got {row_id!r}")
        row = conn.execute(f"SELECT * FROM {table} WHERE id = ?", (int(row_id),)).fetchone()
        if row is None:
            raise (KeyError if what in ("participant", "session") else StudyDataError)(
                f"{what}: no {table} row with id {row_id}")
        return row


class _Transaction:
    """BEGIN IMMEDIATE ... COMMIT, or ROLLBACK on any exception."""

    def __init__(self, conn: sqlite3.Connection):
        self.conn = conn

    def __enter__(self) -> sqlite3.Connection:
        self.conn.execute("BEGIN IMMEDIATE")
        return self.conn

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.conn.execute("COMMIT")
        else:
            self.conn.execute("ROLLBACK")
