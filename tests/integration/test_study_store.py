"""The study store: round trips, input errors, atomic trials, migration, and a real SIGKILL."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from study import schema
from study.store import StudyDataError, StudyStore, to_trial_json

ROOT = Path(__file__).resolve().parents[2]


def trial_record(**over) -> dict:
    """A record shaped like sim_handover.trial.runner.TrialResult.to_json()."""
    t = {"object": "mug", "setting": "s0", "repeat": 2, "seed": 1234, "outcome": "success", "failures": [],
         "time_to_handover_s": 3.25, "grasp_attempts": 1, "min_hand_distance_m": 0.084,
         "max_ee_speed_mps": 0.61, "protective_stops": 0, "sim_time_s": 4.5, "grip": "side"}
    t.update(over)
    return t


EVENTS = [{"t_s": 0.0, "kind": "trial_start"},
          {"t_s": 0.0, "kind": "human_motion_start"},
          {"t_s": 1.0, "kind": "robot_motion_start", "detail": {"phase": "approach"}},
          {"t_s": 1.5, "kind": "human_motion_stop"},
          {"t_s": 3.0, "kind": "grasp_close", "detail": {"width_m": 0.031}},
          {"t_s": 3.5, "kind": "release"},
          {"t_s": 4.25, "kind": "success"}]


@pytest.fixture
def store(tmp_path):
    with StudyStore(tmp_path / "study.db") as s:
        yield s


def test_pragmas_and_version(store):
    assert store.conn.execute("PRAGMA journal_mode").fetchone()["journal_mode"] == "wal"
    assert store.conn.execute("PRAGMA synchronous").fetchone()["synchronous"] == 2  # FULL
    assert store.conn.execute("PRAGMA foreign_keys").fetchone()["foreign_keys"] == 1
    assert schema.user_version(store.conn) == schema.SCHEMA_VERSION == 2


def test_round_trip(tmp_path):
    db = tmp_path / "study.db"
    with StudyStore(db) as s:
        pid = s.add_participant("P01", age=29, handedness="right", extra={"group": "A"})
        sid = s.start_session("ga-ddpg", "0.1.0", checkpoint="ckpt/best.pt", seed=7, mode="realtime",
                              config={"policy_dt_s": 0.1, "objects": ["mug"]}, participant_id=pid)
        tid = s.record_trial(sid, trial_record(), events=EVENTS)
        tid2 = s.record_trial(sid, trial_record(repeat=3, outcome="drop", failures=["drop", "timeout"],
                                                time_to_handover_s=None, grasp_attempts=np.int64(2),
                                                min_hand_distance_m=np.float64(0.05)))
        ids = s.add_answers(pid, {"fluent": 6, "safe": 7, "trust": 5}, scale=7, session_id=sid)
        s.end_session(sid, ended_at="2026-01-01T10:00:00+00:00")
    with StudyStore(db) as s:   # reopen: everything came from disk
        assert s.participant(pid)["code"] == "P01" and s.participant(pid)["extra"] == {"group": "A"}
        sess = s.session(sid)
        assert (sess["policy"], sess["checkpoint"], sess["software_version"], sess["seed"], sess["mode"]) == \
            ("ga-ddpg", "ckpt/best.pt", "0.1.0", 7, "realtime")
        assert sess["config"] == {"policy_dt_s": 0.1, "objects": ["mug"]}
        assert sess["ended_at"] == "2026-01-01T10:00:00+00:00" and sess["started_at"]
        rows = s.trials(session_id=sid)
        assert [r["id"] for r in rows] == [tid, tid2]
        r = rows[0]
        assert r["participant_id"] == pid and r["policy"] == "ga-ddpg"   # defaulted from the session
        assert r["extra"] == {"grip": "side"} and r["recorded_at"]
        assert to_trial_json(r) == trial_record()
        assert rows[1]["failures"] == ["drop", "timeout"] and rows[1]["time_to_handover_s"] is None
        assert rows[1]["grasp_attempts"] == 2 and type(rows[1]["grasp_attempts"]) is int
        evs = s.events(tid)
        assert [(e["t_s"], e["kind"], e["detail"]) for e in evs] == \
            [(e["t_s"], e["kind"], e.get("detail", {})) for e in EVENTS]
        assert s.events(tid2) == []
        ans = s.answers(participant_id=pid)
        assert [a["id"] for a in ans] == ids
        assert {a["statement_id"]: a["value"] for a in ans} == {"fluent": 6, "safe": 7, "trust": 5}
        assert all(a["scale"] == 7 and a["session_id"] == sid for a in ans)
        assert s.trial(tid)["outcome"] == "success"
        assert s.trials(participant_id=pid + 1) == []


def test_error_record_and_document_import(store):
    doc = {"schema": "handover.trials/1", "policy": "expert", "checkpoint": None, "version": "0.1.0", "seed": 3,
           "mode": "lockstep", "config": {"repeats": 1},
           "trials": [trial_record(),
                      # the shape of sim_handover.trial.batch.error_trial: no sim_time_s, nulls, an 'error'
                      {"object": "bowl", "setting": "s1", "repeat": 0, "seed": 9, "outcome": "error", "failures": [],
                       "time_to_handover_s": None, "grasp_attempts": 0, "min_hand_distance_m": None,
                       "max_ee_speed_mps": None, "protective_stops": 0, "error": "boom"}],
           "summary": {}}
    sid = store.import_trials_document(doc)
    sess = store.session(sid)
    assert sess["policy"] == "expert" and sess["mode"] == "lockstep" and sess["ended_at"] is not None
    rows = store.trials(session_id=sid)
    assert rows[1]["outcome"] == "error" and rows[1]["sim_time_s"] is None and rows[1]["extra"] == {"error": "boom"}
    assert to_trial_json(rows[1])["error"] == "boom"


@pytest.mark.parametrize("change, words", [
    ({"outcome": "won"}, ["'outcome'", "'success'", "'won'"]),
    ({"failures": ["slip"]}, ["'failures'", "hand_contact"]),
    ({"failures": "drop"}, ["'failures'"]),
    ({"grasp_attempts": -1}, ["'grasp_attempts'", "non-negative integer"]),
    ({"grasp_attempts": True}, ["'grasp_attempts'"]),
    ({"repeat": 1.5}, ["'repeat'", "integer"]),
    ({"time_to_handover_s": float("nan")}, ["'time_to_handover_s'", "finite number or null"]),
    ({"object": ""}, ["'object'", "non-empty string"]),
    ({"grip": object()}, ["not JSON-serialisable"]),
])
def test_bad_trials_rejected_with_clear_message(store, change, words):
    sid = store.start_session("expert", "0.1.0")
    with pytest.raises(StudyDataError) as e:
        store.record_trial(sid, trial_record(**change))
    for w in words:
        assert w in str(e.value)
    assert store.trials() == []


def test_missing_field_is_named(store):
    sid = store.start_session("expert", "0.1.0")
    t = trial_record()
    del t["protective_stops"]
    with pytest.raises(StudyDataError, match=r"missing field 'protective_stops' \(expected a non-negative integer\)"):
        store.record_trial(sid, t)


def test_other_bad_input(store):
    with pytest.raises(StudyDataError, match="no sessions row with id 99"):
        store.record_trial(99, trial_record())
    pid = store.add_participant("P01")
    with pytest.raises(StudyDataError, match="already exists"):
        store.add_participant("P01")
    with pytest.raises(StudyDataError, match=r"'fluent': value must be an integer in 1\.\.7, got 8"):
        store.add_answers(pid, {"safe": 5, "fluent": 8}, scale=7)
    assert store.answers() == []            # all or none
    with pytest.raises(StudyDataError, match="no participants row"):
        store.add_answers(pid + 5, {"safe": 5}, scale=7)
    sid = store.start_session("expert", "0.1.0")
    store.end_session(sid)
    with pytest.raises(StudyDataError, match="already ended"):
        store.end_session(sid)
    with pytest.raises(StudyDataError, match="ended at"):
        store.record_trial(sid, trial_record())
    with pytest.raises(KeyError):
        store.session(12345)


@pytest.mark.parametrize("bad", [
    {"t_s": 2.0, "kind": "teleport"},
    {"t_s": -1.0, "kind": "release"},
    {"kind": "release"},
    {"t_s": 2.0, "kind": "release", "detail": {"x": object()}},
])
def test_trial_with_bad_event_is_not_half_written(store, bad):
    sid = store.start_session("expert", "0.1.0")
    good = store.record_trial(sid, trial_record(), events=EVENTS)
    events = EVENTS[:3] + [bad] + EVENTS[3:]   # the trial and 3 events are inserted before it fails
    with pytest.raises(StudyDataError, match="event 3"):
        store.record_trial(sid, trial_record(repeat=9), events=events)
    assert [t["id"] for t in store.trials()] == [good]
    assert len(store.events()) == len(EVENTS)
    assert not store.conn.in_transaction
    # the store is still usable afterwards
    store.record_trial(sid, trial_record(repeat=10), events=EVENTS)
    assert len(store.events()) == 2 * len(EVENTS)


def test_outcomes_are_the_simulators():
    from core import outcomes

    assert schema.OUTCOMES is outcomes.OUTCOMES and schema.FAILURES is outcomes.FAILURES


# --- migration --------------------------------------------------------------------------

V0_LAYOUT = """
CREATE TABLE participants (id INTEGER PRIMARY KEY, code TEXT NOT NULL UNIQUE, age INTEGER, handedness TEXT,
    notes TEXT, extra TEXT NOT NULL DEFAULT '{}', created_at TEXT NOT NULL);
CREATE TABLE sessions (id INTEGER PRIMARY KEY, participant_id INTEGER REFERENCES participants(id),
    policy TEXT NOT NULL, checkpoint TEXT, software_version TEXT NOT NULL, seed INTEGER,
    config TEXT NOT NULL DEFAULT '{}', started_at TEXT NOT NULL, ended_at TEXT);
CREATE TABLE trials (id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL REFERENCES sessions(id),
    participant_id INTEGER REFERENCES participants(id), object TEXT NOT NULL, setting TEXT NOT NULL,
    repeat INTEGER NOT NULL, seed INTEGER NOT NULL, outcome TEXT NOT NULL, time_to_handover_s REAL,
    grasp_attempts INTEGER NOT NULL, min_hand_distance_m REAL, max_ee_speed_mps REAL,
    protective_stops INTEGER NOT NULL, sim_time_s REAL, recorded_at TEXT NOT NULL);
CREATE TABLE events (id INTEGER PRIMARY KEY, trial_id INTEGER NOT NULL REFERENCES trials(id) ON DELETE CASCADE,
    t_s REAL NOT NULL, kind TEXT NOT NULL, detail TEXT NOT NULL DEFAULT '{}');
INSERT INTO participants VALUES (1, 'P07', 31, 'left', NULL, '{}', '2025-05-01T09:00:00+00:00');
INSERT INTO sessions VALUES (1, 1, 'ga-ddpg', 'old.pt', '0.0.9', 5, '{"a": 1}', '2025-05-01T09:01:00+00:00',
    '2025-05-01T09:30:00+00:00');
INSERT INTO trials VALUES (1, 1, 1, 'mug', 's0', 0, 11, 'success', 2.5, 1, 0.1, 0.5, 0, 3.0, '2025-05-01T09:02:00+00:00');
INSERT INTO trials VALUES (2, 1, 1, 'mug', 's1', 0, 12, 'drop', NULL, 2, 0.1, 0.6, 1, 6.0, '2025-05-01T09:03:00+00:00');
INSERT INTO trials VALUES (3, 1, NULL, 'bowl', 's0', 0, 13, 'aborted', NULL, 0, NULL, NULL, 0, NULL, '2025-05-01T09:04:00+00:00');
INSERT INTO events VALUES (1, 1, 0.5, 'robot_motion_start', '{}');
INSERT INTO events VALUES (2, 1, 2.5, 'success', '{}');
INSERT INTO events VALUES (3, 2, 1.0, 'failure', '{"kind": "drop"}');
"""


def _write_v0(path, extra_sql=""):
    conn = sqlite3.connect(path)
    conn.executescript(V0_LAYOUT + extra_sql)
    conn.commit()
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 0
    conn.close()


def _layout(conn):
    """Tables -> sorted (name, type, notnull, default, pk) columns (order of columns aside: an
    added column comes last, and readers go by name)."""
    tables = [r["name"] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table' ORDER BY name")]
    cols = {t: sorted((c["name"], c["type"], c["notnull"], c["dflt_value"], c["pk"])
                      for c in conn.execute(f"PRAGMA table_info({t})")) for t in tables}
    indexes = sorted(r["name"] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='index' "
                                                     "AND name NOT LIKE 'sqlite_%'"))
    return cols, indexes


def test_migration_from_version_0(tmp_path):
    db = tmp_path / "legacy.db"
    _write_v0(db)
    with StudyStore(db) as s:
        assert schema.user_version(s.conn) == schema.SCHEMA_VERSION
        rows = s.trials()
        assert [(r["id"], r["outcome"], r["failures"], r["extra"], r["status"]) for r in rows] == \
            [(1, "success", [], {}, "complete"), (2, "drop", ["drop"], {}, "complete"),
             (3, "aborted", [], {}, "complete")]
        assert rows[0]["time_to_handover_s"] == 2.5 and rows[2]["participant_id"] is None
        assert s.session(1)["mode"] is None and s.session(1)["config"] == {"a": 1}
        assert [e["kind"] for e in s.events(1)] == ["robot_motion_start", "success"]
        assert s.events(2)[0]["detail"] == {"kind": "drop"}
        # the migrated file is fully usable: new trials, answers, the outcome check
        sid = s.start_session("ga-ddpg", "0.1.0")
        tid = s.record_trial(sid, trial_record(), events=EVENTS, participant_id=1)
        assert tid == 4 and len(s.events(tid)) == len(EVENTS)
        s.add_answers(1, {"fluent": 4}, scale=5)
        with pytest.raises(sqlite3.IntegrityError):
            s.conn.execute("UPDATE trials SET outcome = 'won' WHERE id = 1")
        assert s.integrity_check() == "ok"
        migrated = _layout(s.conn)
    with StudyStore(tmp_path / "fresh.db") as fresh:
        assert _layout(fresh.conn) == migrated     # same tables and columns as a new database
    with StudyStore(db) as s:                      # reopening does not migrate again
        assert len(s.trials()) == 4


def _write_v1(path):
    """A version-1 file (the layout of schema.SCHEMA_V1) holding one session, trial and event."""
    conn = sqlite3.connect(path)
    conn.executescript(schema.SCHEMA_V1 + """
        INSERT INTO sessions (id, policy, software_version, seed, mode, config, started_at)
            VALUES (1, 'expert', '0.1.0', 3, 'lockstep', '{}', '2026-01-01T00:00:00+00:00');
        INSERT INTO trials (id, session_id, object, setting, repeat, seed, outcome, failures, time_to_handover_s,
                            grasp_attempts, min_hand_distance_m, max_ee_speed_mps, protective_stops, sim_time_s,
                            extra, recorded_at)
            VALUES (1, 1, 'pen', 'left', 0, 77, 'drop', '["drop", "timeout"]', NULL, 2, 0.2, 0.7, 0, 13.0,
                    '{"grip": "axis0+"}', '2026-01-01T00:01:00+00:00');
        INSERT INTO events VALUES (1, 1, 0.0, 'trial_start', '{}');
        PRAGMA user_version = 1;""")
    conn.commit()
    conn.close()


def test_migration_from_version_1(tmp_path):
    db = tmp_path / "v1.db"
    _write_v1(db)
    with StudyStore(db) as s:
        assert schema.user_version(s.conn) == 2 and s.integrity_check() == "ok"
        (t,) = s.trials()
        assert (t["status"], t["trial_uid"], t["failures"], t["extra"], t["grasp_attempts"]) == \
            ("complete", None, ["drop", "timeout"], {"grip": "axis0+"}, 2)
        assert [e["kind"] for e in s.events(1)] == ["trial_start"]
        assert s.session(1)["session_uid"] is None
        # trials can now be recorded as they happen, in the old session too
        tid = s.begin_trial(1, {"object": "mug", "setting": "middle", "repeat": 1, "seed": 5}, trial_uid="u1")
        assert s.trial(tid)["status"] == "in_flight" and s.trials() == [t]
        with pytest.raises(sqlite3.IntegrityError):   # a complete trial needs its outcome
            s.conn.execute("UPDATE trials SET status = 'complete' WHERE id = ?", (tid,))
        migrated = _layout(s.conn)
    with StudyStore(tmp_path / "fresh.db") as fresh:
        assert _layout(fresh.conn) == migrated


KEY = {"object": "mug", "setting": "s0", "repeat": 2, "seed": 1234}


def test_trial_recorded_as_it_happens_equals_one_shot_record(store):
    sid = store.start_session("expert", "0.1.0", session_uid="S1")
    one_shot = store.record_trial(sid, trial_record(), events=EVENTS)
    tid = store.begin_trial(sid, KEY, trial_uid="T1")
    assert store.trial_by_uid("T1")["status"] == "in_flight" and store.trial(tid)["outcome"] is None
    assert [t["id"] for t in store.trials()] == [one_shot]   # readers see complete trials by default
    for e in EVENTS[:-1]:
        store.append_event(tid, e)
    store.finish_trial(tid, trial_record(), events=EVENTS[-1:])
    a, b = store.trial(one_shot), store.trial(tid)
    differ = {k for k in a if a[k] != b[k]}
    assert differ <= {"id", "trial_uid", "recorded_at"} and b["status"] == "complete"
    assert [(e["t_s"], e["kind"], e["detail"]) for e in store.events(tid)] == \
        [(e["t_s"], e["kind"], e["detail"]) for e in store.events(one_shot)]
    assert store.session_by_uid("S1")["id"] == sid and store.session_by_uid("nope") is None


def test_in_flight_trial_errors(store):
    sid = store.start_session("expert", "0.1.0")
    store.start_session("expert", "0.1.0", session_uid="S")
    with pytest.raises(StudyDataError, match="session_uid 'S' already exists"):
        store.start_session("servo", "0.1.0", session_uid="S")
    tid = store.begin_trial(sid, KEY, trial_uid="T1")
    with pytest.raises(StudyDataError, match="trial_uid 'T1' already exists"):
        store.begin_trial(sid, KEY, trial_uid="T1")
    with pytest.raises(StudyDataError, match="missing field 'seed'"):
        store.begin_trial(sid, {k: v for k, v in KEY.items() if k != "seed"}, trial_uid="T2")
    with pytest.raises(StudyDataError, match=r"began as \{'repeat': 2\}, the result says \{'repeat': 3\}"):
        store.finish_trial(tid, trial_record(repeat=3))
    with pytest.raises(StudyDataError, match="unknown kind 'teleport'"):
        store.append_event(tid, {"t_s": 1.0, "kind": "teleport"})
    with pytest.raises(StudyDataError, match="'outcome'"):       # a bad result leaves it in flight
        store.finish_trial(tid, trial_record(outcome="won"))
    assert store.trial(tid)["status"] == "in_flight" and store.events(tid) == []
    store.finish_trial(tid, trial_record())
    with pytest.raises(StudyDataError, match=f"trial {tid} is complete, not in flight"):
        store.append_event(tid, {"t_s": 1.0, "kind": "release"})


def test_recover_marks_trials_left_in_flight_incomplete(tmp_path):
    db = tmp_path / "study.db"
    with StudyStore(db) as s:
        a, b = s.start_session("expert", "0.1.0"), s.start_session("expert", "0.1.0")
        done = s.record_trial(a, trial_record(repeat=0))
        left_a = s.begin_trial(a, KEY, trial_uid="A")
        s.append_event(left_a, EVENTS[0])
        left_b = s.begin_trial(b, KEY, trial_uid="B")
        assert s.mark_incomplete(session_id=b) == [left_b]
    with StudyStore(db) as s:                 # opening alone (a reader) changes nothing
        assert s.trial(left_a)["status"] == "in_flight"
        assert s.recover() == [left_a] and s.recover() == []
        assert [t["id"] for t in s.trials()] == [done]
        assert [t["id"] for t in s.trials(status="incomplete")] == [left_a, left_b]
        assert len(s.trials(status=None)) == 3 and len(s.events(left_a)) == 1
        with pytest.raises(StudyDataError, match="not in flight"):
            s.finish_trial(left_a, trial_record())
        with pytest.raises(StudyDataError, match="status must be one of"):
            s.trials(status="done")


def test_failed_migration_leaves_version_0(tmp_path):
    db = tmp_path / "legacy.db"
    _write_v0(db, "INSERT INTO trials VALUES (4, 1, 1, 'mug', 's0', 1, 14, 'won', NULL, 0, NULL, NULL, 0, NULL, 'x');")
    with pytest.raises(schema.MigrationError, match=r"unknown outcomes \['won'\]"):
        StudyStore(db)
    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 0
    assert "failures" not in [c[1] for c in conn.execute("PRAGMA table_info(trials)")]
    assert conn.execute("SELECT count(*) FROM trials").fetchone()[0] == 4
    assert "mode" not in [c[1] for c in conn.execute("PRAGMA table_info(sessions)")]
    conn.close()


def test_newer_or_foreign_database_refused(tmp_path):
    newer = tmp_path / "newer.db"
    conn = sqlite3.connect(newer)
    conn.execute("PRAGMA user_version = 7")
    conn.close()
    with pytest.raises(schema.MigrationError, match="newer than this software"):
        StudyStore(newer)
    other = tmp_path / "other.db"
    conn = sqlite3.connect(other)
    conn.execute("CREATE TABLE stuff (x)")
    conn.commit()
    conn.close()
    with pytest.raises(schema.MigrationError, match="not a study database"):
        StudyStore(other)


# --- a recorder killed mid-run ----------------------------------------------------------

RECORDER = textwrap.dedent("""
    import sys
    from study.store import StudyStore
    KINDS = ["trial_start", "robot_motion_start", "grasp_close", "release", "robot_motion_stop", "success"]
    with StudyStore(sys.argv[1]) as s:
        sid = s.start_session("expert", "0.1.0", seed=1, config={"run": sys.argv[2]})
        i = 0
        while True:
            trial = {"object": "mug", "setting": "s0", "repeat": i, "seed": 1000 + i, "outcome": "success",
                     "failures": [], "time_to_handover_s": 1.0 + i, "grasp_attempts": 1,
                     "min_hand_distance_m": 0.1, "max_ee_speed_mps": 0.5, "protective_stops": 0,
                     "sim_time_s": 2.0, "grip": "side", "payload": "x" * 2000}
            events = [{"t_s": 0.1 * k, "kind": kind, "detail": {"repeat": i, "k": k}} for k, kind in enumerate(KINDS)]
            tid = s.record_trial(sid, trial, events=events)
            print(tid, flush=True)
            i += 1
""")


def test_killed_recorder_loses_no_committed_trial(tmp_path):
    db = tmp_path / "killed.db"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    printed = []
    # eight recorders in turn, each SIGKILLed mid-run, appending to one file. (A deliberately
    # non-atomic recorder, trial and events in two commits, left a half-written trial in about
    # one kill in four when this was written, so eight kills catch it ~90% of the time.)
    runs = 8
    for run in range(runs):
        proc = subprocess.Popen([sys.executable, "-c", RECORDER, str(db), str(run)], cwd=ROOT, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            got = []
            while len(got) < 10 + 5 * run:
                line = proc.stdout.readline()
                assert line, f"recorder exited early: {proc.stderr.read()}"
                got.append(int(line))
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
            assert proc.returncode == -signal.SIGKILL
            got += [int(x) for x in proc.stdout.read().split()]   # printed before the kill, not yet read
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            proc.stdout.close()
            proc.stderr.close()
        printed += got
    with StudyStore(db) as s:
        assert s.integrity_check() == "ok"
        rows = {t["id"]: t for t in s.trials()}
        events = {}
        for e in s.events():
            events.setdefault(e["trial_id"], []).append(e)
    assert len(s_ids := set(printed)) == len(printed)
    assert s_ids <= set(rows), f"committed trials missing: {sorted(s_ids - set(rows))}"
    assert len(rows) - len(printed) <= runs   # at most one committed-but-unprinted trial per kill
    for tid, t in rows.items():            # every stored trial is complete, printed or not
        assert t["time_to_handover_s"] == 1.0 + t["repeat"] and len(t["extra"]["payload"]) == 2000
        evs = events.get(tid, [])
        assert [e["detail"] for e in evs] == [{"repeat": t["repeat"], "k": k} for k in range(6)], tid
    assert len({t["session_id"] for t in rows.values()}) == runs


def test_a_schema_another_process_created_while_this_one_waited_is_kept(tmp_path, monkeypatch):
    path = tmp_path / "study.db"
    StudyStore(path).close()  # the other process (a recorder node) won the race
    # this one saw an empty database (version 0, no tables) before it asked for the write lock
    for name, empty in (("_has_tables", False), ("user_version", 0)):
        real, calls = getattr(schema, name), []
        monkeypatch.setattr(schema, name, lambda conn, real=real, calls=calls, empty=empty:
                            calls.append(conn) or (empty if len(calls) == 1 else real(conn)))
    conn = sqlite3.connect(path, isolation_level=None)
    try:
        assert schema.migrate(conn) == schema.SCHEMA_VERSION  # no "table participants already exists"
    finally:
        conn.close()
