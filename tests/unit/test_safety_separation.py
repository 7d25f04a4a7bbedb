import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safety.separation import (
    SeparationConfig,
    approach_speed,
    min_distance,
    protective_distance,
    separation_decision,
    speed_scale,
)

CFG = SeparationConfig()  # T_r 0.10, T_s 0.15, B = v_r T_s / 2, C 0.03, Z_d 0.02, Z_r 0.01


def test_golden_protective_distance_defaults():
    # v_r = 0.5: with v_h 2.0: 2.0*0.25 + 0.5*0.10 + 0.5*0.15/2 + 0.06 = 0.6475 > 0.5,
    # so v_h 1.6: 1.6*0.25 + 0.05 + 0.0375 + 0.06 = 0.5475
    assert protective_distance(0.5, CFG) == pytest.approx(0.5475)
    # v_r = 0: 2.0*0.25 + 0.06 = 0.56 > 0.5 -> 1.6*0.25 + 0.06 = 0.46 -> at least 0.5
    assert protective_distance(0.0, CFG) == pytest.approx(0.5)
    # moving away counts as 0
    assert protective_distance(-1.0, CFG) == pytest.approx(0.5)
    # measured human speed 1.0: 1.0*0.25 + 0.05 + 0.0375 + 0.06 = 0.3975
    assert protective_distance(0.5, CFG, human_speed_mps=1.0) == pytest.approx(0.3975)


def test_golden_near_branch_and_fixed_terms():
    c = SeparationConfig(reaction_time_s=0.05, stopping_time_s=0.05, braking_distance_m=0.0,
                         intrusion_distance_m=0.0, sensor_uncertainty_m=0.0, robot_uncertainty_m=0.0)
    # 2.0*0.10 + 0.2*0.05 = 0.21 <= 0.5, the 2.0 m/s value stands
    assert protective_distance(0.2, c) == pytest.approx(0.21)
    c2 = SeparationConfig(reaction_time_s=0.2, stopping_time_s=0.3, braking_distance_m=0.04,
                          intrusion_distance_m=0.01, sensor_uncertainty_m=0.02, robot_uncertainty_m=0.03)
    # 2.0*0.5 + 0.4*0.2 + 0.04 + 0.06 = 1.18 > 0.5 -> 1.6*0.5 + 0.08 + 0.04 + 0.06 = 0.98
    assert protective_distance(0.4, c2) == pytest.approx(0.98)


def test_golden_speed_scale():
    s_p = 0.5475
    # ramp 0.15 m from min_scale 0.5 at S_p up to 1
    assert speed_scale(s_p + 0.15, 0.5, CFG) == 1.0
    assert speed_scale(5.0, 0.5, CFG) == 1.0
    assert speed_scale(s_p + 0.075, 0.5, CFG) == pytest.approx(0.5 + 0.5 * 0.5)
    assert speed_scale(s_p, 0.5, CFG) == pytest.approx(0.5)
    # below S_p: slowed to the speed whose S_p is d, (0.5375 - 0.5) / (0.1 + 0.15 / 2) = 0.214 m/s
    slowed = separation_decision(s_p - 0.01, 0.5, CFG)
    assert slowed.scale == pytest.approx(0.0375 / 0.175 / 0.5) and slowed.reason == "slow_to_separation"
    assert not slowed.protective_stop
    assert speed_scale(s_p - 0.001, 0.5, CFG) == 0.5  # never faster than at S_p
    # ... and stopped where even standing still is too near (S_p at rest: 0.5 m)
    d = separation_decision(0.499, 0.5, CFG)
    assert d.scale == 0.0 and d.protective_stop and d.reason == "protective_stop"
    # final approach: slowed, not stopped, until contact distance
    f = separation_decision(0.1, 0.5, CFG, final_approach=True)
    assert f.scale == 0.5 and not f.protective_stop
    c = separation_decision(0.01, 0.5, CFG, final_approach=True)
    assert c.scale == 0.0 and c.protective_stop and c.reason == "contact"
    assert speed_scale(math.nan, 0.5, CFG) == 0.0
    assert speed_scale(math.inf, 0.5, CFG) == 1.0


@settings(max_examples=200, deadline=None)
@given(st.floats(0, 3), st.floats(0, 3), st.floats(0, 1.7), st.booleans())
def test_scale_in_unit_interval_and_monotone_in_distance(d1, d2, v, fa):
    lo, hi = sorted((d1, d2))
    a, b = speed_scale(lo, v, CFG, fa), speed_scale(hi, v, CFG, fa)
    assert 0.0 <= a <= b <= 1.0


def test_min_distance_matches_brute_force():
    rng = np.random.default_rng(0)
    r, h = rng.normal(size=(50, 3)), rng.normal(size=(200, 3)) + 1.0
    brute = np.min(np.linalg.norm(r[:, None] - h[None], axis=-1))
    assert min_distance(r, h) == pytest.approx(brute)
    assert min_distance(h, r) == pytest.approx(brute)
    assert min_distance(r, np.zeros((0, 3))) == math.inf
    h[3, 1] = np.nan
    assert math.isnan(min_distance(r, h))


def test_approach_speed():
    assert approach_speed([0, 0, 0], [0.5, 0.5, 0], [1, 0, 0]) == pytest.approx(0.5)
    assert approach_speed([0, 0, 0], [-0.5, 0, 0], [1, 0, 0]) == 0.0


@settings(max_examples=300, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.one_of(st.none(), st.floats(0.0, 2.0)))
def test_a_slowed_robot_keeps_the_separation_of_its_slowed_speed(d, v, v_h):
    decision = separation_decision(d, v, CFG, human_speed_mps=v_h)
    if decision.reason == "slow_to_separation":
        assert protective_distance(decision.scale * v, CFG, v_h) <= d + 1e-9
    if decision.protective_stop:
        assert d <= protective_distance(0.0, CFG, v_h) or d < CFG.contact_distance_m
