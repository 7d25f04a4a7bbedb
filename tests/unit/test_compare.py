"""``handover compare``: two Trials JSON documents matched trial by trial."""

from __future__ import annotations

import json

import pytest

from app.eval.compare import (
    compare_trials,
    format_comparison,
    load_trials_document,
    machine_note,
    mcnemar_exact_p,
    wilson_interval,
    plot_joint_peaks,
)
from core.errors import InputError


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
    assert (c.success_a, c.success_b, c.success_only_a, c.success_only_b) == (1, 2, 0, 1)
    assert "success a.json 50.0%, b.json 100.0%; success only in a.json: 0, only in b.json: 1" in text


def test_two_failures_of_different_kinds_are_no_success_for_either():
    c = compare_trials(doc(("mug", "left", 1, "drop")), doc(("mug", "left", 1, "timeout")))
    assert (c.agree, c.success_only_a, c.success_only_b, c.mcnemar_p) == (0, 0, 0, 1.0)


def test_exact_mcnemar_p_values():
    assert mcnemar_exact_p(0, 0) == 1.0
    assert mcnemar_exact_p(3, 3) == 1.0
    assert mcnemar_exact_p(0, 6) == pytest.approx(2 / 64)  # six discordant trials, all one way
    assert mcnemar_exact_p(9, 1) == pytest.approx(2 * 11 / 1024)
    assert mcnemar_exact_p(20, 23) == mcnemar_exact_p(23, 20) > 0.7
    # the p-value falls as the same number of discordant trials splits more unevenly
    assert [mcnemar_exact_p(k, 40 - k) for k in range(20, -1, -5)] == sorted(
        mcnemar_exact_p(k, 40 - k) for k in range(20, -1, -5))[::-1]


def test_wilson_intervals_match_published_values_and_stay_in_the_unit_interval():
    # Newcombe (1998), Table I: 81 of 263 gives 0.2553 to 0.3662; 15 of 148 gives 0.0624 to 0.1605
    assert wilson_interval(81, 263) == pytest.approx((0.2553, 0.3662), abs=5e-5)
    assert wilson_interval(15, 148) == pytest.approx((0.0624, 0.1605), abs=5e-5)
    low, high = wilson_interval(0, 20)
    assert low == 0.0 and high == pytest.approx(0.1611, abs=5e-5)
    assert wilson_interval(20, 20)[1] == 1.0
    # more trials, a narrower interval around the same rate
    assert wilson_interval(180, 200)[1] - wilson_interval(180, 200)[0] < wilson_interval(45, 50)[1] - wilson_interval(45, 50)[0]
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(5, 4)
    with pytest.raises(ValueError, match="n must be positive"):
        wilson_interval(0, 0)


def test_a_file_that_is_not_a_trials_document_is_refused(tmp_path):
    bad = tmp_path / "bench.json"
    bad.write_text(json.dumps({"schema": "handover.bench/1", "results": {}}))
    with pytest.raises(InputError, match="bench.json: field 'schema'"):
        load_trials_document(bad)
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(InputError, match="broken.json: cannot read"):
        load_trials_document(tmp_path / "broken.json")


def test_documents_from_different_machines_get_a_note():
    one, other = {**doc(), "machine": "CPU A, 2 cores"}, {**doc(), "machine": "CPU B, 2 cores"}
    assert "a.json ran on CPU A, 2 cores, b.json on CPU B, 2 cores" in machine_note(one, other, "a.json", "b.json")
    assert machine_note(one, dict(one), "a", "b") is None
    assert machine_note(one, doc(), "a", "b") is None  # a document without a machine field


def _with_joint_peaks(document: dict, *peaks) -> dict:
    """The document's trials given measured joint figures, each trial's peak on one quantity."""
    for trial, (quantity, peak) in zip(document["trials"], peaks):
        trial.update({f"max_joint_{q}_ratio": 0.1 for q in ("velocity", "acceleration", "jerk")})
        trial[f"max_joint_{quantity}_ratio"] = peak
    return document


def test_trials_over_a_rated_joint_limit_are_counted_and_plotted(tmp_path):
    keys = (("mug", "left", 1, "success"), ("pen", "left", 2, "drop"), ("plate", "left", 3, "success"))
    a = _with_joint_peaks(doc(*keys), ("acceleration", 1.5), ("jerk", 2.0), ("velocity", 0.9))
    b = _with_joint_peaks(doc(*keys), ("acceleration", 0.8), ("jerk", 0.7), ("velocity", 1.0))  # at the limit: not over
    c = compare_trials(a, b)
    assert [row[-2:] for row in c.joint_peaks] == [(1.5, 0.8), (2.0, 0.7), (0.9, 1.0)]
    text = format_comparison(c, "a.json", "b.json")
    assert "over a rated limit, of 3 trials with them: a.json 2 (largest 2.00), b.json 0 (largest 1.00)" in text
    png = plot_joint_peaks(c, "a.json", "b.json", tmp_path / "figures" / "peaks.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_trials_without_joint_figures_are_left_out_and_cannot_be_plotted(tmp_path):
    keys = (("mug", "left", 1, "success"),)
    c = compare_trials(_with_joint_peaks(doc(*keys), ("jerk", 3.0)), doc(*keys))  # b: no safety layer
    assert c.joint_peaks == [] and "joint figures" not in format_comparison(c, "a", "b")
    with pytest.raises(InputError, match="no trial in both documents has its joint figures"):
        plot_joint_peaks(c, "a", "b", tmp_path / "peaks.png")
