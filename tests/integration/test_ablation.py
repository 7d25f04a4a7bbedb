"""The ablation table's pure parts: rows, per-row figures, Markdown."""

from pathlib import Path

import pytest

from app.eval.ablation import DEFAULT_ROWS, ablation_table, parse_rows, row_summary
from app.policies import POLICY_NAMES
from core.outcomes import summarize


def _trial(setting: str, outcome: str, tth=None, attempts=1) -> dict:
    failures = [outcome] if outcome in ("hand_contact", "drop", "timeout") else []
    return {"object": "mug", "setting": setting, "outcome": outcome, "failures": failures,
            "time_to_handover_s": tth, "grasp_attempts": attempts}


def test_rows_parse_labels_and_bare_policies():
    assert parse_rows(("BC=runs/a=b/policy_bc.pt", "servo")) == [("BC=runs/a", "b/policy_bc.pt"), ("servo", "servo")]
    with pytest.raises(ValueError, match="label=policy"):
        parse_rows(("BC=",))
    with pytest.raises(ValueError, match="differ"):
        parse_rows(("servo", "servo=servo"))


def test_row_summary_splits_static_each_moving_setting_and_each_motion_family():
    trials = [_trial("left", "success", 4.0), _trial("middle", "hand_contact"), _trial("left_to_right", "success", 6.0),
              _trial("left_to_right", "drop", attempts=2), _trial("right_to_left", "timeout", attempts=0),
              _trial("gen-sweep-2000001", "success", 5.0), _trial("gen-sweep-2000007", "drop"),
              _trial("gen-wrist-2000002", "success", 5.0)]
    s = row_summary({"trials": trials, "summary": summarize(trials)})
    assert s["n"] == 8 and s["success"] == pytest.approx(0.5)
    assert s["by_motion"] == pytest.approx({"static": 0.5, "left_to_right": 0.5, "right_to_left": 0.0,
                                            "sweep": 0.5, "wrist": 1.0})
    table = ablation_table([("servo", "servo", s)])
    assert table[0].split(" | ")[5:10] == ["static", "left to right", "right to left", "sweep", "wrist"]
    assert table[2].split(" | ")[5:10] == ["50.0%", "50.0%", "0.0%", "50.0%", "100.0%"]
    trials = trials[:5]
    s = row_summary({"trials": trials, "summary": summarize(trials)})
    assert s["hand_contact"] == pytest.approx(0.2) and s["drop"] == pytest.approx(0.2)
    assert s["hand_contact"] == pytest.approx(0.2) and s["drop"] == pytest.approx(0.2)
    assert s["time_to_handover_s"] == pytest.approx(5.0) and s["grasp_attempts"] == pytest.approx(1.0)


def test_table_has_one_line_per_row():
    trials = [_trial("left", "success", 4.0)]
    s = row_summary({"trials": trials, "summary": summarize(trials)})
    table = ablation_table([("servo", "servo", s), ("BC", "x/policy_bc.pt", s)])
    assert len(table) == 4 and "`x/policy_bc.pt`" in table[3] and "100.0%" in table[2]


def test_ablation_command_runs_every_row_on_the_same_trials(tmp_path, monkeypatch, capsys):
    from app.cli.trials import ablation

    monkeypatch.setattr("sys.argv", ["handover", "ablation", "--objects", "mug"])
    out = tmp_path / "ablation.json"
    ablation(rows=("servo", "privileged=expert"), objects="mug", settings="middle", repeats=1, workers=1, out=out,
             json_dir=tmp_path / "rows", progress=False)
    import json

    document = json.loads(out.read_text())
    assert document["command"] == "handover ablation --objects mug" and document["seed"] == 0
    assert [(r["label"], r["policy"]) for r in document["rows"]] == [("servo", "servo"), ("privileged", "expert")]
    printed = capsys.readouterr().out
    assert [line.split(" | ")[0] for line in printed.splitlines() if line.startswith("| ") and "`" in line] == \
        ["| servo", "| privileged"]
    docs = sorted((tmp_path / "rows").glob("*.json"))
    assert [d.name for d in docs] == ["00_servo.json", "01_expert.json"]
    keys = [[(t["object"], t["setting"], t["repeat"], t["seed"]) for t in json.loads(d.read_text())["trials"]]
            for d in docs]
    assert keys[0] == keys[1] and len(keys[0]) == 1


def test_every_default_row_names_a_committed_checkpoint_or_a_builtin_policy():
    root = Path(__file__).resolve().parents[2]
    for label, policy in parse_rows(DEFAULT_ROWS):
        assert policy in POLICY_NAMES or (root / policy).is_file(), f"ablation row {label!r}: no {policy}"


def test_an_ablation_on_a_suite_runs_its_trials_under_its_camera(tmp_path, monkeypatch):
    import json

    from app.cli.trials import ablation
    from sim_handover.suites import FAULTY_CAMERA, SUITES, Suite

    monkeypatch.setitem(SUITES, "tiny", Suite("tiny", ("mug",), ("middle",), repeats=1, seed=3, camera=FAULTY_CAMERA))
    out = tmp_path / "ablation.json"
    ablation(rows=("servo",), suite="tiny", repeats=2, workers=1, out=out, progress=False)
    document = json.loads(out.read_text())
    assert (document["suite"], document["seed"], document["repeats"], document["refused"]) == ("tiny", 3, 2, {})
    assert (document["config"]["camera"]["drop_fraction"], document["config"]["camera"]["latency_s"]) == (0.2, 0.1)
    assert document["rows"][0]["summary"]["n"] == 2
