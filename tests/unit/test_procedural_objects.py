"""Procedural objects: valid over many seeds, deterministic, graspable and holdable by the
Panda, and their seed splits kept apart."""

from __future__ import annotations

import numpy as np
import pytest

from sim_handover.grasps import GraspConfig
from sim_handover.hand import candidate_grips
from sim_handover.objects import MAX_PARTS, resolve_object
from sim_handover.procedural import (
    HELD_OUT_OBJECTS,
    PROCEDURAL_FAMILIES,
    procedural_names,
    procedural_object,
    seed_split,
)
from sim_handover.trial.runner import grasp_set, object_grasps

# one object of each family from the held-out set, the objects evaluation runs on
FIRST_HELD_OUT = HELD_OUT_OBJECTS[: len(PROCEDURAL_FAMILIES)]


def _fresh(name: str):
    """Built again, past procedural_object's cache."""
    return procedural_object.__wrapped__(name)


def _geometry(model) -> list:
    return [(p.kind, p.size, p.pose.tolist(), None if p.vertices is None else p.vertices.tolist()) for p in model.parts]


@pytest.mark.parametrize("family", PROCEDURAL_FAMILIES)
def test_every_family_builds_valid_objects(family):
    for seed in range(30):
        name = f"proc-{family}-{seed}"
        model = procedural_object(name)
        lo, hi = model.mesh.bounds()
        assert 0.02 <= model.extents.max() <= 0.40, name
        assert model.extents.min() >= 0.003, name
        assert 0.01 <= model.mass_kg <= 1.0, name
        assert 0.3 <= model.friction <= 1.2, name
        assert 1 <= len(model.parts) <= MAX_PARTS, name
        assert len(model.parts) == 1 or all(p.kind in ("box", "cylinder", "sphere") for p in model.parts), name
        np.testing.assert_allclose(lo + hi, 0, atol=1e-9)  # centred on its bounding box
        assert (model.name, model.source) == (name, "procedural")


def test_generator_spans_the_ranges():
    models = [procedural_object(f"proc-{f}-{s}") for f in PROCEDURAL_FAMILIES for s in range(40)]
    largest = [m.extents.max() for m in models]
    assert min(largest) < 0.04 and max(largest) > 0.35
    assert min(m.extents.min() for m in models) < 0.005  # thin cards
    assert min(m.mass_kg for m in models) < 0.03 and max(m.mass_kg for m in models) > 0.8
    assert min(m.friction for m in models) < 0.4 and max(m.friction for m in models) > 1.1
    assert any(p.kind == "hull" for m in models for p in m.parts)


@pytest.mark.parametrize("family", PROCEDURAL_FAMILIES)
def test_same_name_same_object_and_seeds_differ(family):
    a, b = _fresh(f"proc-{family}-7"), _fresh(f"proc-{family}-7")
    assert _geometry(a) == _geometry(b)
    assert (a.mass_kg, a.friction) == (b.mass_kg, b.friction)
    others = [_fresh(f"proc-{family}-{seed}") for seed in (8, 2_000_007)]
    assert all(_geometry(o) != _geometry(a) for o in others)


def _has_grasp_thickness(part) -> bool:
    """Some axis of the part is as thick as the Panda closes on with a margin (5-70 mm)."""
    if part.kind == "box":
        across = part.size
    elif part.kind == "cylinder":
        across = (2 * part.size[0], part.size[1])
    else:
        across = np.ptp(part.vertices, axis=0)
    return any(0.005 <= a <= 0.070 for a in across)


@pytest.mark.parametrize("family", PROCEDURAL_FAMILIES)
def test_graspable_by_construction(family):
    for seed in range(30):
        model = procedural_object(f"proc-{family}-{seed}")
        assert any(_has_grasp_thickness(p) for p in model.parts), model.name


@pytest.mark.parametrize("name", FIRST_HELD_OUT)
def test_the_grasp_sampler_finds_grasps(name):
    """The trials' grasps: sample_grasps with the default settings, seeded by the geometry (cached on disk)."""
    grasps = object_grasps(procedural_object(name), GraspConfig())
    assert len(grasps) >= 20, f"{name}: {len(grasps)} grasps"


@pytest.mark.parametrize("name", FIRST_HELD_OUT)
def test_a_person_can_hold_it_out_with_grasps_left(name):
    """The trial runner's grips and grasp sets (cached on disk): some grip leaves the robot grasps."""
    model = procedural_object(name)
    free = {grip.label: len(grasp_set(model, grip, GraspConfig())) for grip in candidate_grips(model.extents)}
    assert max(free.values()) > 0, f"{name}: {free}"


def test_splits_never_share_seeds():
    n = 3 * len(PROCEDURAL_FAMILIES)
    names = {split: procedural_names(n, split) for split in ("train", "validation", "test")}
    seeds = {split: {int(name.rsplit("-", 1)[1]) for name in v} for split, v in names.items()}
    assert not (seeds["train"] & seeds["validation"] or seeds["train"] & seeds["test"]
                or seeds["validation"] & seeds["test"])
    assert all(seed_split(name) == split for split, v in names.items() for name in v)
    assert names["train"][: len(PROCEDURAL_FAMILIES) + 1] == [f"proc-{f}-0" for f in PROCEDURAL_FAMILIES] + ["proc-box-1"]
    assert procedural_names(n, "validation") == names["validation"]  # deterministic
    assert (seed_split("proc-box-999999"), seed_split("proc-box-1000000"), seed_split("proc-box-2000000")) == (
        "train", "validation", "test")


def test_held_out_objects_are_the_test_split():
    assert len(HELD_OUT_OBJECTS) == 4 * len(PROCEDURAL_FAMILIES) == len(set(HELD_OUT_OBJECTS))
    assert all(seed_split(name) == "test" for name in HELD_OUT_OBJECTS)
    assert {name.split("-")[1] for name in HELD_OUT_OBJECTS} == set(PROCEDURAL_FAMILIES)


def test_bad_split_raises_with_the_choices():
    with pytest.raises(ValueError, match="train, validation, test"):
        procedural_names(3, "dev")
    with pytest.raises(ValueError):
        procedural_names(-1)
    with pytest.raises(ValueError, match="validation split holds"):
        procedural_names(1_000_000 * len(PROCEDURAL_FAMILIES) + 1, "validation")  # would run into the test seeds


def test_resolve_object_builds_procedural_names():
    model = resolve_object("proc-cup-3")
    assert (model.name, model.source) == ("proc-cup-3", "procedural")
    assert _geometry(model) == _geometry(_fresh("proc-cup-3"))


@pytest.mark.parametrize("name", ["proc-nope-3", "proc-cup-03", "proc-cup-x", "proc-cup", "proc--3"])
def test_bad_names_raise_listing_the_families(name):
    with pytest.raises((KeyError, ValueError), match="families: box, cylinder, cup"):
        resolve_object(name)
    with pytest.raises((KeyError, ValueError), match="l_shape"):
        seed_split(name)


def test_unknown_object_message_mentions_procedural_names():
    with pytest.raises(KeyError, match="proc-<family>-<seed>"):
        resolve_object("no_such_object")
