import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safety.validation import ActionBounds, ValidationCounters, action_or_hold, validate_action, validate_joint_target


def good(**over):
    a = {"delta_pose": [0.01, -0.02, 0.06, 0.1, -0.5, 0.0], "close": False}
    a.update(over)
    return a


def test_accepts_a_good_action_and_bound_edges():
    assert validate_action(good()) == (True, None)
    edge = [0.06, -0.06, 0.06, math.radians(30), -math.radians(30), 0.0]
    assert validate_action(good(delta_pose=edge)) == (True, None)
    assert validate_action(good(T_ee_goal=np.eye(4), header=None)) == (True, None)


@pytest.mark.parametrize("raw,reason", [
    ({"close": False}, "missing_field"),
    ({"delta_pose": [0] * 6}, "missing_field"),
    (good(extra=1), "unknown_field"),
    (good(delta=[0] * 6), "unknown_field"),
    (good(delta_pose=[0] * 5), "wrong_length"),
    (good(delta_pose=[0] * 7), "wrong_length"),
    (good(delta_pose="abcdef"), "wrong_type"),
    (good(delta_pose=[0, 0, 0, 0, 0, "x"]), "wrong_type"),
    (good(close=1), "wrong_type"),
    (good(delta_pose=[0.0601, 0, 0, 0, 0, 0]), "out_of_bounds"),
    (good(delta_pose=[0, 0, 0, 0, 0, math.radians(31)]), "out_of_bounds"),
    (good(T_ee_goal=np.eye(3)), "bad_goal"),
    (good(T_ee_goal=np.full((4, 4), np.nan)), "bad_goal"),
    (42, "not_an_action"),
])
def test_rejections(raw, reason):
    assert validate_action(raw) == (False, reason)


@dataclass
class SimAction:  # shape of core.interface.Action
    delta: np.ndarray
    close: bool = False
    T_ee_goal: np.ndarray | None = None


def test_objects_and_dataclasses():
    assert validate_action(SimAction(np.zeros(6))) == (True, None)
    assert validate_action(SimAction(np.full(6, 0.1))) == (False, "out_of_bounds")


nonfinite = st.sampled_from([math.nan, math.inf, -math.inf])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-0.05, 0.05), min_size=6, max_size=6), st.integers(0, 5), nonfinite)
def test_rejects_every_non_finite_input(values, i, bad):
    values[i] = bad
    ok, reason = validate_action(good(delta_pose=values))
    assert not ok and reason == "non_finite"
    ok, reason = validate_action(good(delta_pose=np.array(values, dtype=np.float32)))
    assert not ok and reason == "non_finite"
    q = [0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0]
    q[i] = bad
    assert validate_joint_target(q) == (False, "non_finite")


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=6, max_size=6))
def test_accepts_exactly_the_in_bound_actions(values):
    b = ActionBounds()
    inside = all(abs(v) <= b.max_translation_m for v in values[:3]) and all(
        abs(v) <= b.max_rotation_rad for v in values[3:])
    assert validate_action(good(delta_pose=values))[0] == inside


def test_hold_and_counters():
    c = ValidationCounters()
    delta, close, reason = action_or_hold(good(close=True), c)
    assert reason is None and close and delta[2] == 0.06
    delta, close, reason = action_or_hold(good(delta_pose=[math.nan] * 6), c, last_close=True)
    assert reason == "non_finite" and close and np.all(delta == 0)
    action_or_hold({"bogus": 1}, c)
    assert c.accepted == 1 and c.rejected["non_finite"] == 1 and c.total_rejected == 2
    assert c.as_dict()["accepted"] == 1


def test_joint_target():
    q = [0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0]
    assert validate_joint_target(q) == (True, None)
    assert validate_joint_target(q[:6]) == (False, "wrong_length")
    q[3] = 0.0  # above joint 4's q_max (-0.0698)
    assert validate_joint_target(q) == (False, "out_of_bounds")


def test_wire_policy_action_message():
    messages = pytest.importorskip("app.runtime.messages")
    header = messages.Header(source="policy", seq=1, capture_time_s=0.0)
    goal = np.eye(4)
    arr = messages.Array(dtype="float64", shape=(4, 4), data=goal.astype("<f8").tobytes())
    msg = messages.PolicyAction(header=header, delta_pose=(0.01, 0, 0, 0, 0, 0.2), close=True,
                                T_ee_goal=arr)
    assert validate_action(msg) == (True, None)
    # every field the message has is one the validator knows (a new one must be added there,
    # or the safety node holds the robot on every action)
    scored = messages.PolicyAction(header=header, delta_pose=(0.01, 0, 0, 0, 0, 0), close=False, T_ee_goal=arr,
                                   phase="approach", state_seq=3, trial_uid="t-0", grasp_score=0.6, grasp_threshold=0.8)
    assert validate_action(scored) == (True, None)
    bad = messages.PolicyAction(header=header, delta_pose=(0.1, 0, 0, 0, 0, 0), close=False)
    assert validate_action(bad) == (False, "out_of_bounds")
