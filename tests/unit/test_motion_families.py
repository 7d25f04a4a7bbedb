"""Generated human motions: every family inside the handover volume and a person's limits,
named, seeded and split like the objects."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.suite import SETTINGS
from sim_handover.motion_families import (
    HELD_OUT_MOTIONS,
    MOTION_FAMILIES,
    SPLIT_FIRST_SEED,
    VOLUME_MAX,
    VOLUME_MIN,
    generated_motion,
    generated_motion_names,
    motion_split,
    parse_motion_name,
    resolve_motion,
)
from sim_handover.motions import (
    HUMAN_MAX_ACCELERATION_MPS2,
    HUMAN_MAX_ANGULAR_SPEED_RADPS,
    HUMAN_MAX_SPEED_MPS,
    MotionConfig,
    SampledMotion,
    motion_peaks,
    setting_motion,
)

CFG = MotionConfig()
SEEDS = (0, 1, 2, 3, 1_000_007, 2_000_011)
TIMEOUT_S = 15.0


def samples(m, t_end=16.0, hz=60.0):
    ts = np.arange(0.0, t_end, 1.0 / hz)
    return ts, np.array([m.position(t) for t in ts])


def turn_deg(m, t):
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(m.rotation(t)).as_rotvec())))


@pytest.mark.parametrize("family", MOTION_FAMILIES)
def test_every_family_stays_inside_the_volume_and_a_persons_limits(family):
    for seed in SEEDS:
        name = f"gen-{family}-{seed}"
        m = generated_motion(name, CFG, np.random.default_rng(seed))
        assert m.moving, name
        assert 0.2 <= m.times[0] <= 1.0, (name, m.times)
        moving_s = m.times[-1] - m.times[0]
        assert moving_s >= 1.5, (name, moving_s)
        if family != "wander":
            assert moving_s <= 14.0, (name, moving_s)
        _, p = samples(m)
        assert np.all(p >= VOLUME_MIN) and np.all(p <= VOLUME_MAX), name
        speed, accel, omega = motion_peaks(m)
        assert speed <= HUMAN_MAX_SPEED_MPS and accel <= HUMAN_MAX_ACCELERATION_MPS2, (name, speed, accel)
        assert omega <= HUMAN_MAX_ANGULAR_SPEED_RADPS, (name, omega)
        np.testing.assert_allclose(m.rotation(0.0), np.eye(3), atol=1e-12)
        # still before it starts (the tremor aside)
        still = np.array([m.position(t) for t in np.linspace(0.0, m.times[0], 5)])
        assert np.ptp(still, axis=0).max() <= 2 * CFG.tremor_m + 1e-9, name


def test_the_families_do_what_they_say():
    cfg = dataclasses.replace(CFG, tremor_m=0.0)
    for seed in SEEDS[:4]:
        # approach: toward the robot (smaller x) by 5-20 cm, and back to where it was
        m = generated_motion(f"gen-approach-{seed}", cfg, np.random.default_rng(0))
        _, p = samples(m)
        assert 0.05 - 1e-9 <= p[0, 0] - p[:, 0].min() <= 0.2 + 1e-9
        np.testing.assert_allclose(m.position(m.times[-1]), p[0], atol=1e-12)
        # sweep: mostly lateral, across the volume
        _, p = samples(generated_motion(f"gen-sweep-{seed}", cfg, np.random.default_rng(0)))
        assert np.ptp(p[:, 1]) >= 0.3
        # jump: some 3-8 cm moves within 0.15-0.3 s (or as fast as the limits let)
        m = generated_motion(f"gen-jump-{seed}", cfg, np.random.default_rng(0))
        ts, p = samples(m, hz=240.0)
        window = int(0.35 * 240)
        assert np.linalg.norm(p[window:] - p[:-window], axis=1).max() >= 0.03
        # wrist: turns by 15-45 degrees and comes back, the object's centre nearly still
        m = generated_motion(f"gen-wrist-{seed}", cfg, np.random.default_rng(0))
        ts, p = samples(m, hz=20.0)
        assert 15.0 - 1e-6 <= max(turn_deg(m, t) for t in ts) <= 45.0 + 1e-6
        assert turn_deg(m, m.times[-1] + 1.0) < 1e-6
        assert np.ptp(p, axis=0).max() <= 0.05
        # pause: stops for at least half a second mid-way
        m = generated_motion(f"gen-pause-{seed}", cfg, np.random.default_rng(0))
        assert max(b - a for a, b, p0, p1 in zip(m.times, m.times[1:], m.positions, m.positions[1:]) if p0 == p1) >= 0.5


def test_wander_never_stops_until_its_end():
    cfg = dataclasses.replace(CFG, tremor_m=0.0)
    for seed in SEEDS[:4]:
        m = generated_motion(f"gen-wander-{seed}", cfg, np.random.default_rng(0))
        assert isinstance(m, SampledMotion)
        ts = np.arange(m.times[0] + 0.3, m.times[-1] - 0.3, 0.01)
        p = np.array([m.position(t) for t in ts])
        assert (np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.01).min() > 0.003


def test_some_wander_runs_to_the_timeout():
    ends = [generated_motion(f"gen-wander-{s}", CFG, np.random.default_rng(0)).times[-1] for s in range(12)]
    assert max(ends) >= TIMEOUT_S - 2.0


def test_mild_wrist_turns_are_mixed_into_some_of_the_others():
    turned = 0
    for family in ("approach", "sweep", "pause", "wander"):
        for seed in range(6):
            m = generated_motion(f"gen-{family}-{seed}", CFG, np.random.default_rng(0))
            ts = np.linspace(0.0, m.times[-1], 40)
            largest = max(turn_deg(m, t) for t in ts)
            assert largest <= 20.0 + 1e-6
            turned += largest > 1.0
    assert 0 < turned < 24


def test_deterministic_by_name_and_differs_across_seeds():
    for family in MOTION_FAMILIES:
        a = generated_motion(f"gen-{family}-5", CFG, np.random.default_rng(1))
        b = generated_motion(f"gen-{family}-5", CFG, np.random.default_rng(1))
        other = generated_motion(f"gen-{family}-6", CFG, np.random.default_rng(1))
        assert a.times == b.times and a.times != other.times
        for t in (0.0, 1.3, 4.0, 9.0):
            np.testing.assert_array_equal(a.position(t), b.position(t))
            np.testing.assert_array_equal(a.rotation(t), b.rotation(t))
        # the trial's rng sets only the tremor's phase: the path stays the same
        no_tremor = dataclasses.replace(CFG, tremor_m=0.0)
        np.testing.assert_array_equal(generated_motion(f"gen-{family}-5", no_tremor, np.random.default_rng(1)).position(3.0),
                                      generated_motion(f"gen-{family}-5", no_tremor, np.random.default_rng(2)).position(3.0))
        assert not np.allclose(a.position(3.0), generated_motion(f"gen-{family}-5", CFG, np.random.default_rng(2)).position(3.0))


def test_rng_draws_are_those_of_a_setting():
    rng_a, rng_b = np.random.default_rng(4), np.random.default_rng(4)
    generated_motion("gen-sweep-3", CFG, rng_a)
    setting_motion("middle", CFG, rng_b)
    assert rng_a.random() == rng_b.random()


def test_names_and_splits():
    train = generated_motion_names(12)
    assert train[:7] == [f"gen-{f}-{i}" for i, f in enumerate(MOTION_FAMILIES)] + ["gen-approach-6"]
    validation = generated_motion_names(12, "validation")
    test = generated_motion_names(12, "test")
    assert validation[0] == "gen-approach-1000000" and test[0] == "gen-approach-2000000"
    assert not set(train) & set(validation) and not set(train) & set(test) and not set(validation) & set(test)
    assert {motion_split(n) for n in train} == {"train"}
    assert {motion_split(n) for n in validation} == {"validation"}
    assert {motion_split(n) for n in test} == {"test"}
    assert generated_motion_names(3, families=("wrist", "jump")) == ["gen-wrist-0", "gen-jump-1", "gen-wrist-2"]
    assert len(HELD_OUT_MOTIONS) == 10 and {parse_motion_name(n)[0] for n in HELD_OUT_MOTIONS} == set(MOTION_FAMILIES)
    assert all(motion_split(n) == "test" for n in HELD_OUT_MOTIONS)
    assert SPLIT_FIRST_SEED == {"train": 0, "validation": 1_000_000, "test": 2_000_000}
    with pytest.raises(ValueError):
        generated_motion_names(2, "dev")
    with pytest.raises(ValueError):
        generated_motion_names(2, families=("moonwalk",))


def test_resolve_motion():
    for setting in SETTINGS:
        a = resolve_motion(setting, CFG, np.random.default_rng(3))
        b = setting_motion(setting, CFG, np.random.default_rng(3))
        assert a == b
    m = resolve_motion("gen-wander-4", CFG, np.random.default_rng(3))
    np.testing.assert_array_equal(m.position(2.0), generated_motion("gen-wander-4", CFG, np.random.default_rng(3)).position(2.0))
    for bad in ("upside_down", "gen-moonwalk-3", "gen-sweep-", "gen-sweep-07", "gen-sweep--1"):
        with pytest.raises(KeyError) as info:
            resolve_motion(bad, CFG, np.random.default_rng(0))
        assert "left_to_right" in str(info.value) and "gen-<family>-<seed>" in str(info.value)
