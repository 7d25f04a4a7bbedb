import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from safety.limits import PANDA_LIMITS, JointMargins, PandaLimits, clamp_to_limits, within_limits
from safety.workspace import WorkspaceBox, clip_to_workspace, distance_outside, in_workspace


def test_table_matches_reference_section_3():
    L = PANDA_LIMITS
    np.testing.assert_array_equal(L.q_max, [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
    np.testing.assert_array_equal(L.q_min, [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
    np.testing.assert_array_equal(L.velocity, [2.175] * 4 + [2.61] * 3)
    np.testing.assert_array_equal(L.acceleration, [15, 7.5, 10, 12.5, 15, 20, 20])
    np.testing.assert_array_equal(L.jerk, [7500, 3750, 5000, 6250, 7500, 10000, 10000])
    c = L.cartesian
    assert (c.translation_velocity_mps, c.translation_acceleration_mps2, c.translation_jerk_mps3) == (1.7, 13, 6500)
    assert (c.rotation_velocity_radps, c.rotation_acceleration_radps2, c.rotation_jerk_radps3) == (2.5, 25, 12500)
    assert c.gripper_max_opening_m == 0.08


def test_tables_are_read_only():
    with pytest.raises(ValueError):
        PANDA_LIMITS.q_max[0] = 10.0
    with pytest.raises(ValueError):
        PandaLimits(q_min=np.zeros(6))


finite_q = arrays(np.float64, 7, elements=st.floats(-10, 10, allow_nan=False))


@settings(max_examples=200, deadline=None)
@given(finite_q, st.floats(0.0, 0.2))
def test_clamp_never_leaves_the_margins(q, margin):
    m = JointMargins(margin)
    c = clamp_to_limits(q, m)
    assert within_limits(c, m)
    assert np.all(c >= PANDA_LIMITS.q_min + margin) and np.all(c <= PANDA_LIMITS.q_max - margin)
    inside = within_limits(q, m)
    if inside:
        np.testing.assert_array_equal(c, q)


def test_clamp_rejects_nan_and_within_limits_is_false():
    q = np.zeros(7); q[3] = -1.0; q[5] = 1.0
    assert within_limits(q)
    q[2] = np.nan
    assert not within_limits(q)
    with pytest.raises(ValueError):
        clamp_to_limits(q)
    assert not within_limits(np.zeros(6))


def test_workspace_box():
    box = WorkspaceBox()
    assert in_workspace([0.5, 0.0, 0.3], box)
    assert not in_workspace([0.1, 0.0, 0.3], box)
    assert not in_workspace([0.5, 0.0, np.nan], box)
    np.testing.assert_allclose(clip_to_workspace([1.2, -0.7, 0.0], box), [0.95, -0.6, 0.05])
    assert distance_outside([0.5, 0.0, 0.3], box) == 0.0
    assert distance_outside([0.5, 0.0, 1.0], box) == pytest.approx(0.1)
    pts = np.array([[0.5, 0, 0.3], [0, 0, 0]])
    np.testing.assert_array_equal(in_workspace(pts, box), [True, False])
    with pytest.raises(ValueError):
        clip_to_workspace([np.inf, 0, 0])
