"""``handover compare``: two Trials JSON documents matched trial by trial."""

from __future__ import annotations

import json

import pytest

from app.compare import compare_trials, format_comparison, load_trials_document


def doc(*outcomes_by_key):
    return {"schema": "handover.trials/1", "trials": [
        {"object": o, "setting": s, "repeat": 0, "seed": seed, "outcome": outcome} for o, s, seed, outcome in outcomes_by_key]}


def test_matches_by_key_and_lists_disagreements():
    a = doc(("mug", "left", 1, "success"), ("pen", "left", 2, "drop"), ("plate", "left", 3, "success"))
    b = doc(("pen", "left", 2, "success"), ("mug", "left", 1, "success"), ("towel", "left", 4, "success"))
    c = compare_trials(a, b)
    assert (c.matched, c.agree, c.only_a, c.only_b) == (2, 1, 1, 1)
    assert c.disagreements == [{"object": "pen", "setting": "left", "repeat": 0, "seed": 2, "a": "drop", "b": "success"}]
    assert c.agreement == 0.5
    text = format_comparison(c, "a.json", "b.json")
    assert "agree in 1 (50.0%)" in text and "pen/left/r0 (seed 2): drop vs success" in text


def test_a_file_that_is_not_a_trials_document_is_refused(tmp_path):
    bad = tmp_path / "bench.json"
    bad.write_text(json.dumps({"schema": "handover.bench/1", "results": {}}))
    with pytest.raises(SystemExit, match="bench.json: field 'schema'"):
        load_trials_document(bad)
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(SystemExit, match="broken.json: cannot read"):
        load_trials_document(tmp_path / "broken.json")
