"""The named suites: fixed sizes and seeds, held-out names only where they report, and the
faults suite's camera."""

from __future__ import annotations

import dataclasses

import pytest

from core.camera import CameraConfig
from core.suite import HOUSEHOLD_OBJECTS, SETTINGS
from sim_handover.motion_families import MOTION_FAMILIES, motion_split, parse_motion_name
from sim_handover.procedural import seed_split
from sim_handover.suites import SUITES, suite


def test_the_paper_suite_is_the_papers_objects_and_settings_three_times():
    paper = suite("paper")
    assert (paper.objects, paper.settings, paper.repeats, paper.seed, paper.camera) == (
        HOUSEHOLD_OBJECTS, SETTINGS, 3, 0, ())
    assert paper.size == 150


def test_generalization_is_held_out_objects_by_every_motion_family():
    g = suite("generalization")
    assert g.size >= 200
    assert {seed_split(o) for o in g.objects} == {"test"} and {motion_split(s) for s in g.settings} == {"test"}
    assert sorted(parse_motion_name(s)[0] for s in g.settings) == sorted(MOTION_FAMILIES)


def test_validation_never_shares_a_name_with_a_reported_suite():
    v = suite("validation")
    assert {seed_split(o) for o in v.objects} == {"validation"} and {motion_split(s) for s in v.settings} == {"validation"}
    reported = [s for s in SUITES.values() if s.name != "validation"]
    assert not set(v.objects) & {o for s in reported for o in s.objects}
    assert not set(v.settings) & {m for s in reported for m in s.settings}
    assert v.seed not in {s.seed for s in reported}


def test_the_faults_suite_is_the_paper_suite_with_a_faulty_camera():
    faults, paper = suite("faults"), suite("paper")
    assert (faults.objects, faults.settings, faults.repeats, faults.seed) == (
        paper.objects, paper.settings, paper.repeats, paper.seed)
    camera = dataclasses.replace(CameraConfig(), **dict(faults.camera))
    assert (camera.drop_fraction, camera.latency_s, camera.faulty) == (0.2, 0.1, True)
    from sim_handover.trial.runner import TrialConfig

    trial = TrialConfig()
    faulty = faults.under_camera(trial)
    assert faulty.camera == dataclasses.replace(trial.camera, drop_fraction=0.2, latency_s=0.1)
    assert faulty == dataclasses.replace(trial, camera=faulty.camera)  # nothing else changed
    assert paper.under_camera(trial) == trial


def test_more_repeats_of_a_suite_begin_with_the_suites_own_trials():
    from sim_handover.trial.batch import expand_trials

    g, doubled = suite("generalization"), suite("generalization", repeats=2)
    assert doubled.size == 2 * g.size >= 400  # enough paired trials for the shipping rule
    own = expand_trials(list(g.objects), list(g.settings), g.repeats, g.seed)
    more = expand_trials(list(doubled.objects), list(doubled.settings), doubled.repeats, doubled.seed)
    assert set(own) < set(more) and {k.repeat for k in set(more) - set(own)} == {1}
    with pytest.raises(ValueError, match="repeats must be >= 1"):
        suite("paper", repeats=0)


def test_an_unknown_suite_names_the_suites():
    with pytest.raises(KeyError, match="paper, generalization, faults, validation"):
        suite("nope")


@pytest.mark.parametrize("fields", [dict(drop_fraction=1.0), dict(drop_fraction=-0.1), dict(latency_s=-1.0),
                                    dict(latency_jitter_s=-0.01)])
def test_impossible_camera_faults_are_refused(fields):
    with pytest.raises(ValueError):
        CameraConfig(**fields)
