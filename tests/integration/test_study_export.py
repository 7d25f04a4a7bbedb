"""Study export: a small scripted study through the real CLI, exported and checked against
the Trials JSON of the same runs; legacy (version 0) database export; questionnaire errors."""

from __future__ import annotations

import base64
import csv
import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from study import schema
from study.export import export_study
from study.questionnaire import QuestionnaireError, load_questionnaire
from study.store import StudyStore

ROOT = Path(__file__).resolve().parents[2]


def _run_trials(db: Path, participant: str, out: Path, seed: int) -> dict:
    cmd = [sys.executable, "-m", "app.cli.main", "trials", "--policy", "expert", "--objects", "pen,remote",
           "--settings", "middle,left_to_right", "--db", str(db), "--participant", participant,
           "--out", str(out), "--seed", str(seed), "--no-progress"]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True, timeout=120)
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("study")
    db = tmp / "study.db"
    docs = [_run_trials(db, "P01", tmp / "t1.json", 0), _run_trials(db, "P02", tmp / "t2.json", 1)]
    q = load_questionnaire()
    with StudyStore(db) as s:
        ids = {p["code"]: p["id"] for p in s.participants()}
        s.add_answers(ids["P01"], {st.id: 1 + i % 7 for i, st in enumerate(q.statements)}, scale=q.points)
        s.add_answers(ids["P02"], {st.id: 7 - i % 7 for i, st in enumerate(q.statements)}, scale=q.points)
    out = tmp / "export"
    proc = subprocess.run([sys.executable, "-m", "app.cli.main", "export", "--db", str(db), "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "report.html" in proc.stdout
    return db, out, docs


@pytest.mark.slow
def test_files_written_and_readable(study):
    pq = pytest.importorskip("pyarrow.parquet")
    _, out, _ = study
    for name in ("trials", "events", "answers", "sessions", "likert", "summary_by_object", "summary_by_setting",
                 "summary_by_participant", "summary_by_policy", "summary_by_object_setting"):
        assert (out / f"{name}.csv").is_file()
        with (out / f"{name}.csv").open() as f:
            n_csv = sum(1 for _ in csv.DictReader(f))
        assert pq.read_table(out / f"{name}.parquet").num_rows == n_csv, name
    with (out / "trials.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8
    assert {r["participant"] for r in rows} == {"P01", "P02"} and {r["policy"] for r in rows} == {"expert"}
    t = pq.read_table(out / "trials.parquet").to_pylist()
    assert all(isinstance(r["failure_drop"], bool) and isinstance(r["success"], bool) for r in t)
    assert all(r["fluency_robot_idle"] is not None for r in t)       # every trial has an event timeline
    assert pq.read_table(out / "answers.parquet").num_rows == 2 * len(load_questionnaire().statements)
    assert pq.read_table(out / "summary_by_participant.parquet").num_rows == 2
    assert pq.read_table(out / "summary_by_object_setting.parquet").num_rows == 4
    pngs = ["success_by_object_setting.png", "time_to_handover.png", "grasp_attempts.png", "likert.png"]
    html = (out / "report.html").read_text()
    for png in pngs:
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        assert "data:image/png;base64," + base64.b64encode(data).decode() in html
    assert "expert" in html and "0.1.0" in html        # session metadata: policy, software version


@pytest.mark.slow
def test_numbers_match_the_trials_json(study):
    from sim_handover.trial.batch import summarize

    db, out, docs = study
    trials = docs[0]["trials"] + docs[1]["trials"]
    expected = summarize(trials)
    got = json.loads((out / "summary.json").read_text())
    for k in ("n", "success_rate", "by_setting", "by_object", "failure_rates", "error_rate", "mean_grasp_attempts"):
        assert got[k] == expected[k], k
    assert got["mean_time_to_handover_s"] == pytest.approx(expected["mean_time_to_handover_s"], rel=1e-12)
    # per-trial rows carry the recorded values
    with (out / "trials.csv").open() as f:
        rows = list(csv.DictReader(f))
    for r, t in zip(rows, trials):
        assert (r["object"], r["setting"], int(r["seed"]), r["outcome"]) == (t["object"], t["setting"], t["seed"],
                                                                             t["outcome"])
        if t["time_to_handover_s"] is not None:
            assert float(r["time_to_handover_s"]) == pytest.approx(t["time_to_handover_s"])
        assert int(r["grasp_attempts"]) == t["grasp_attempts"]
        assert r["failure_drop"] == str("drop" in t["failures"])
    by_setting = {g["setting"]: g for g in got["groups"]["setting"]}
    for s, v in expected["by_setting"].items():
        assert by_setting[s]["n"] == v["n"] and by_setting[s]["success_rate"] == v["success_rate"]
        assert by_setting[s]["successes"] == sum(t["outcome"] == "success" for t in trials if t["setting"] == s)
    # each participant's row matches the Trials JSON of that participant's run
    by_participant = {g["participant"]: g for g in got["groups"]["participant"]}
    for code, doc in zip(("P01", "P02"), docs):
        row, own = by_participant[code], summarize(doc["trials"])
        assert (row["n"], row["success_rate"], row["attempts_mean"]) == \
            (own["n"], own["success_rate"], own["mean_grasp_attempts"])
        assert {k: row[f"{k}_rate"] for k in own["failure_rates"]} == own["failure_rates"]
        if own["mean_time_to_handover_s"] is not None:
            assert row["time_mean_s"] == pytest.approx(own["mean_time_to_handover_s"], rel=1e-12)
    assert got["incomplete"]["n"] == 0


def _write_v0(path: Path) -> None:
    conn = sqlite3.connect(path)
    conn.executescript(schema.LEGACY_V0_SCHEMA + """
INSERT INTO participants VALUES (1, 'P07', 31, 'left', NULL, '{}', '2025-05-01T09:00:00+00:00');
INSERT INTO sessions VALUES (1, 1, 'ga-ddpg', 'old.pt', '0.0.9', 5, '{}', '2025-05-01T09:01:00+00:00',
    '2025-05-01T09:30:00+00:00');
INSERT INTO trials VALUES (1, 1, 1, 'mug', 'middle', 0, 11, 'success', 2.5, 1, 0.1, 0.5, 0, 3.0, '2025-05-01T09:02:00+00:00');
INSERT INTO trials VALUES (2, 1, 1, 'mug', 'left', 0, 12, 'drop', NULL, 2, 0.1, 0.6, 1, 6.0, '2025-05-01T09:03:00+00:00');
INSERT INTO trials VALUES (3, 1, NULL, 'pen', 'middle', 0, 13, 'aborted', NULL, 0, NULL, NULL, 0, NULL, '2025-05-01T09:04:00+00:00');
INSERT INTO events VALUES (1, 1, 0.5, 'robot_motion_start', '{}');
INSERT INTO events VALUES (2, 1, 2.5, 'success', '{}');
INSERT INTO events VALUES (3, 2, 1.0, 'failure', '{"kind": "drop"}');
""")
    conn.commit()
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 0
    conn.close()


def test_legacy_database_is_migrated_then_exported(tmp_path):
    db = tmp_path / "legacy.db"
    _write_v0(db)
    result = export_study(db, tmp_path / "out")
    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == schema.SCHEMA_VERSION
    conn.close()
    s = result["summary"]
    assert s["n"] == 3 and s["success_rate"] == pytest.approx(1 / 3)
    assert s["failure_rates"]["drop"] == pytest.approx(1 / 3)        # back-filled from the outcome
    assert s["mean_time_to_handover_s"] == 2.5
    assert (tmp_path / "out" / "report.html").is_file() and (tmp_path / "out" / "trials.parquet").is_file()
    with (tmp_path / "out" / "trials.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["failure_drop"] for r in rows] == ["False", "True", "False"]
    assert rows[2]["fluency_robot_idle"] == ""        # no events: fluency undefined, not an error
    assert "likert" not in result["figures"]          # no answers, no Likert figure


def test_incomplete_trials_are_counted_apart(tmp_path):
    db = tmp_path / "study.db"
    trial = {"object": "pen", "setting": "middle", "repeat": 0, "seed": 1, "outcome": "success", "failures": [],
             "time_to_handover_s": 2.0, "grasp_attempts": 1, "min_hand_distance_m": 0.1,
             "max_ee_speed_mps": 0.4, "protective_stops": 0}
    key = {k: trial[k] for k in ("object", "setting", "repeat", "seed")}
    with StudyStore(db) as store:
        session = store.start_session("expert", "test")
        store.record_trial(session, trial)
        store.record_trial(session, {**trial, "repeat": 1, "outcome": "drop", "failures": ["drop"],
                                     "time_to_handover_s": None})
        killed = store.begin_trial(session, {**key, "repeat": 2}, [{"t_s": 0.0, "kind": "trial_start"}], trial_uid="a")
        store.recover()                                          # as the next recorder's start does
        store.begin_trial(session, {**key, "repeat": 3}, trial_uid="b")   # still being written
    result = export_study(db, tmp_path / "out")
    s = result["summary"]
    assert (s["n"], s["success_rate"], s["failure_rates"]["drop"]) == (2, 0.5, 0.5)   # as if they were not there
    assert (s["incomplete"]["n"], s["incomplete"]["in_flight"]) == (2, 1)
    assert s["sessions"][0]["n_trials"] == 2 and s["sessions"][0]["n_incomplete"] == 2
    with (tmp_path / "out" / "incomplete.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(int(r["trial_id"]), r["status"], int(r["repeat"]), int(r["n_events"])) for r in rows] == \
        [(killed, "incomplete", 2, 1), (killed + 1, "in_flight", 3, 0)]
    with (tmp_path / "out" / "trials.csv").open() as f:
        assert [int(r["repeat"]) for r in csv.DictReader(f)] == [0, 1]
    assert "Incomplete trials" in (tmp_path / "out" / "report.html").read_text()


def test_missing_database_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such study database"):
        export_study(tmp_path / "nope.db", tmp_path / "out")
    assert not (tmp_path / "nope.db").exists()


def test_default_questionnaire():
    q = load_questionnaire()
    assert q.points == 7 and len(q.labels) == 7
    assert {s.construct for s in q.statements} == {"fluency", "safety", "awareness", "trust"}
    assert len({s.id for s in q.statements}) == len(q.statements) >= 6


@pytest.mark.parametrize("text, words", [
    ('[scale]\npoints = 1\n[[statements]]\nid="a"\ntext="t"\nconstruct="trust"\n', "field 'scale.points': expected"),
    ('[scale]\npoints = 5\n[[statements]]\nid="a"\ntext="t"\nconstruct="joy"\n',
     "field 'statements[0].construct': expected one of"),
    ('[scale]\npoints = 5\n[[statements]]\nid="a"\ntext=""\nconstruct="trust"\n', "field 'statements[0].text'"),
    ('[scale]\npoints = 5\nlabels=["a"]\n[[statements]]\nid="a"\ntext="t"\nconstruct="trust"\n',
     "field 'scale.labels': expected a list of 5"),
    ('[scale]\npoints = 5\n[[statements]]\nid="a"\ntext="t"\nconstruct="trust"\nreverse="yes"\n',
     "field 'statements[0].reverse'"),
    ('[scale]\npoints = 5\n', "field 'statements'"),
    ('[scale]\npoints = 5\n[[statements]]\nid="a"\ntext="t"\nconstruct="trust"\n'
     '[[statements]]\nid="a"\ntext="u"\nconstruct="trust"\n', "field 'statements[1].id': expected a unique"),
    ("[scale\n", "not valid TOML"),
])
def test_questionnaire_errors_name_file_and_field(tmp_path, text, words):
    f = tmp_path / "q.toml"
    f.write_text(text)
    with pytest.raises(QuestionnaireError, match=None) as e:
        load_questionnaire(f)
    assert str(e.value).startswith(str(f)) and words in str(e.value)
    assert isinstance(e.value, ValueError)


@pytest.mark.slow
def test_cli_bad_questionnaire_and_missing_db(tmp_path):
    bad = tmp_path / "q.toml"
    bad.write_text("[scale]\npoints = 0\n")
    db = tmp_path / "legacy.db"
    _write_v0(db)
    p = subprocess.run([sys.executable, "-m", "app.cli.main", "export", "--db", str(db), "--out", str(tmp_path / "o"),
                        "--questionnaire", str(bad)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and "scale.points" in p.stderr
    p = subprocess.run([sys.executable, "-m", "app.cli.main", "export", "--db", str(tmp_path / "none.db"),
                        "--out", str(tmp_path / "o")], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and "no such study database" in p.stderr


def test_drop_free_text_leaves_notes_out_of_the_export(tmp_path):
    db = tmp_path / "notes.db"
    trial = {"object": "pen", "setting": "middle", "repeat": 0, "seed": 1, "outcome": "success", "failures": [],
             "time_to_handover_s": 2.0, "grasp_attempts": 1, "min_hand_distance_m": 0.1,
             "max_ee_speed_mps": 0.4, "protective_stops": 0}
    secret = "participant Alice said her wrist hurts"
    with StudyStore(db) as store:
        session = store.start_session("expert", "test")
        store.record_trial(session, trial, [{"t_s": 0.0, "kind": "trial_start"},
                                            {"t_s": 1.0, "kind": "note", "detail": {"text": secret, "attempt": 1}},
                                            {"t_s": 2.0, "kind": "trial_end"}])
    kept = export_study(db, tmp_path / "kept", figures=False, report=False)
    assert secret in (Path(kept["out_dir"]) / "events.csv").read_text()
    dropped = export_study(db, tmp_path / "dropped", drop_free_text=True)
    for f in dropped["files"]:
        if f.suffix in (".csv", ".json", ".html"):
            assert secret not in f.read_text(encoding="utf-8"), f
    with open(Path(dropped["out_dir"]) / "events.csv", newline="") as f:
        note = [r for r in csv.DictReader(f) if r["kind"] == "note"][0]
    assert json.loads(note["detail"]) == {"attempt": 1}  # numbers stay
