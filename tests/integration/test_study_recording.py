"""``handover trials --db``: every trial lands in the study store, matching the Trials JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from study.store import StudyStore

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_trials_cli_records_into_the_study_store(tmp_path):
    db, out = tmp_path / "study.db", tmp_path / "trials.json"
    cmd = [sys.executable, "-m", "app.cli.main", "trials", "--policy", "expert", "--objects", "pen,remote",
           "--settings", "middle,left_to_right", "--db", str(db), "--participant", "P07", "--out", str(out),
           "--no-progress"]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    doc = json.loads(out.read_text())
    with StudyStore(db) as store:
        (session,) = store.sessions()
        assert session["policy"] == "expert" and session["seed"] == 0 and session["ended_at"] is not None
        assert session["software_version"] == doc["version"]
        trials = store.trials()
        assert len(trials) == len(doc["trials"]) == 4
        by_key = {(t["object"], t["setting"], t["repeat"]): t for t in trials}
        for expected in doc["trials"]:
            stored = by_key[(expected["object"], expected["setting"], expected["repeat"])]
            for field in ("seed", "outcome", "failures", "time_to_handover_s", "grasp_attempts", "protective_stops"):
                assert stored[field] == expected[field], field
            events = store.events(stored["id"])
            kinds = [e["kind"] for e in events]
            assert kinds[0] == "trial_start" and kinds[-1] == "trial_end"
            assert ("success" in kinds) == (expected["outcome"] == "success")
            assert kinds.count("grasp_close") == expected["grasp_attempts"]
            assert ("human_motion_start" in kinds) == (expected["setting"] == "left_to_right")
            if expected["outcome"] == "success":  # touched before released, released before success
                t = {e["kind"]: e["t_s"] for e in events}
                assert t["first_contact"] <= t["release"] <= t["success"]
        assert store.participants()[0]["code"] == "P07"
        assert {t["participant_id"] for t in trials} == {store.participants()[0]["id"]}


def _count_in_another_process(db: Path) -> int:
    code = "import sys; from study.store import StudyStore; print(len(StudyStore(sys.argv[1]).trials()))"
    done = subprocess.run([sys.executable, "-c", code, str(db)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return int(done.stdout.strip())


def test_a_reader_sees_committed_trials_while_the_recorder_writes(tmp_path):
    """WAL: another process reads the committed trials while the recorder keeps the database open."""
    db = tmp_path / "study.db"
    trial = {"object": "pen", "setting": "middle", "repeat": 0, "seed": 1, "outcome": "success", "failures": [],
             "time_to_handover_s": 2.0, "grasp_attempts": 1, "min_hand_distance_m": 0.1,
             "max_ee_speed_mps": 0.4, "protective_stops": 0}
    with StudyStore(db) as writer:
        session = writer.start_session("expert", "test")
        writer.record_trial(session, trial)
        assert _count_in_another_process(db) == 1
        writer.record_trial(session, {**trial, "repeat": 1})
        assert _count_in_another_process(db) == 2
