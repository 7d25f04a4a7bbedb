"""Golden tests of study.metrics on hand-made fixtures (expected numbers worked out by hand)."""

from __future__ import annotations

import math
import random

import pytest

from study import metrics as M


def _t(obj, setting, outcome, failures, t, attempts, policy, participant):
    return {"object": obj, "setting": setting, "repeat": 0, "seed": 0, "outcome": outcome, "failures": failures,
            "time_to_handover_s": t, "grasp_attempts": attempts, "min_hand_distance_m": 0.2,
            "max_ee_speed_mps": 0.5, "protective_stops": 0, "policy": policy, "participant_id": participant}


TRIALS = [
    _t("mug", "s0", "success", [], 2.0, 1, "ga-ddpg", 1),
    _t("mug", "s0", "success", [], 4.0, 2, "ga-ddpg", 1),
    _t("mug", "s1", "drop", ["drop", "timeout"], None, 3, "ga-ddpg", 2),
    _t("bowl", "s0", "success", [], 3.0, 1, "ga-ddpg", 2),
    _t("bowl", "s1", "hand_contact", ["hand_contact", "drop"], None, 2, "expert", 1),
    _t("bowl", "s1", "timeout", ["timeout"], None, 1, "expert", 2),
    _t("bowl", "s0", "error", [], None, 0, "expert", 2),
]


def test_success_rate_overall_and_grouped():
    assert M.success_rate(TRIALS) == {"n": 7, "successes": 3, "success_rate": 3 / 7}
    by_obj = M.success_rate(TRIALS, by="object")
    assert list(by_obj) == ["mug", "bowl"]
    assert by_obj["mug"] == {"n": 3, "successes": 2, "success_rate": 2 / 3}
    assert by_obj["bowl"] == {"n": 4, "successes": 1, "success_rate": 0.25}
    by_setting = M.success_rate(TRIALS, by="setting")
    assert by_setting["s0"]["success_rate"] == 0.75 and by_setting["s1"]["success_rate"] == 0.0
    by_policy = M.success_rate(TRIALS, by="policy")
    assert by_policy["ga-ddpg"]["success_rate"] == 0.75 and by_policy["expert"]["successes"] == 0
    by_part = M.success_rate(TRIALS, by="participant_id")
    assert by_part[1] == {"n": 3, "successes": 2, "success_rate": 2 / 3}
    assert by_part[2] == {"n": 4, "successes": 1, "success_rate": 0.25}
    cells = M.success_rate(TRIALS, by=("object", "setting"))
    assert cells[("mug", "s0")]["success_rate"] == 1.0 and cells[("bowl", "s1")]["n"] == 2
    assert M.success_rate([]) == {"n": 0, "successes": 0, "success_rate": None}
    with pytest.raises(KeyError, match="'operator'"):
        M.success_rate(TRIALS, by="operator")


def test_time_to_handover_over_successes():
    r = M.time_to_handover(TRIALS)
    # successes 2.0, 4.0, 3.0: mean 3, sample sd sqrt((1 + 1 + 0) / 2) = 1, median 3
    assert r == {"n": 3, "mean": 3.0, "std": 1.0, "median": 3.0, "min": 2.0, "max": 4.0}
    mug = M.time_to_handover(TRIALS, by="object")["mug"]
    assert mug["mean"] == 3.0 and mug["std"] == pytest.approx(math.sqrt(2.0)) and mug["median"] == 3.0
    bowl = M.time_to_handover(TRIALS, by="object")["bowl"]
    assert bowl["n"] == 1 and bowl["mean"] == 3.0 and bowl["std"] is None
    assert M.time_to_handover(TRIALS[4:])["mean"] is None


def test_grasp_attempts():
    assert M.grasp_attempts(TRIALS) == {"n": 7, "mean": 10 / 7, "total": 10}
    assert M.grasp_attempts(TRIALS, successes_only=True) == {"n": 3, "mean": 4 / 3, "total": 4}


def test_failure_rates_with_overlap():
    r = M.failure_rates(TRIALS)
    assert r["n"] == 7
    assert r["counts"] == {"hand_contact": 1, "drop": 2, "timeout": 2}
    assert r["rates"] == {"hand_contact": 1 / 7, "drop": 2 / 7, "timeout": 2 / 7}
    # overlapping flags: 5 flags on 3 failed trials; the per-kind rates sum to more than any_rate
    assert r["any"] == 3 and r["any_rate"] == 3 / 7
    assert sum(r["rates"].values()) == pytest.approx(5 / 7)
    assert r["outcomes"] == {"success": 3, "drop": 1, "hand_contact": 1, "timeout": 1, "error": 1}
    assert sum(r["outcomes"].values()) == 7
    s1 = M.failure_rates(TRIALS, by="setting")["s1"]
    assert s1["rates"] == {"hand_contact": 1 / 3, "drop": 2 / 3, "timeout": 2 / 3}


def test_summary_groups():
    s = M.summary(TRIALS, by="policy")
    assert s["expert"]["success"]["success_rate"] == 0.0
    assert s["ga-ddpg"]["time_to_handover_s"]["mean"] == 3.0


def _ev(t, kind):
    return {"t_s": t, "kind": kind}


# Hand-built timeline, trial window 0..10 s:
#   human  [0, 3]   offers the object
#   robot           starts at 4: functional delay 3 -> 4 = 1.0 s (human stop -> robot start)
#   robot  [4, 7]   human moves again [5, 6]: concurrent activity 1.0 s
#   robot  pause 7 -> 7.5 (both idle, but robot stop -> robot start: a pause, not F-DEL)
#   robot  [7.5, 8]
#   human  starts at 9: functional delay 8 -> 9 = 1.0 s (robot stop -> human start)
#   human  [9, 10]  still moving at success (10): closed at the window end
TIMELINE = [
    _ev(0.0, "trial_start"),
    _ev(0.0, "human_motion_start"), _ev(3.0, "human_motion_stop"),
    _ev(4.0, "robot_motion_start"),
    _ev(5.0, "human_motion_start"), _ev(6.0, "human_motion_stop"),
    _ev(6.5, "grasp_close"),
    _ev(7.0, "robot_motion_stop"), _ev(7.5, "robot_motion_start"), _ev(8.0, "robot_motion_stop"),
    _ev(9.0, "human_motion_start"),
    _ev(10.0, "success"),
]


def test_fluency_golden():
    f = M.fluency(TIMELINE)
    assert f["duration_s"] == 10.0
    assert f["robot_active_s"] == 3.5          # [4, 7] + [7.5, 8]
    assert f["human_active_s"] == 5.0          # [0, 3] + [5, 6] + [9, 10]
    assert f["concurrent_s"] == 1.0            # [5, 6]
    assert f["both_idle_s"] == 2.5             # [3, 4] + [7, 7.5] + [8, 9]
    assert f["robot_idle"] == pytest.approx(0.65)
    assert f["human_idle"] == pytest.approx(0.5)
    assert f["concurrent_activity"] == pytest.approx(0.1)
    assert f["functional_delays_s"] == [1.0, 1.0]
    assert f["functional_delay_s"] == 2.0
    assert f["functional_delay"] == pytest.approx(0.2)


def test_fluency_order_independent_and_window():
    shuffled = TIMELINE[:]
    random.Random(3).shuffle(shuffled)
    assert M.fluency(shuffled) == M.fluency(TIMELINE)
    # a narrower explicit window clips the intervals: [2, 8] -> R 3.5, H 1 + 1, C 1, T 6
    f = M.fluency(TIMELINE, t_start=2.0, t_end=8.0)
    assert (f["duration_s"], f["robot_active_s"], f["human_active_s"], f["concurrent_s"]) == (6.0, 3.5, 2.0, 1.0)
    assert f["functional_delays_s"] == [1.0]   # 3 -> 4; the 8 -> 9 gap is outside the window


def test_functional_delay_excludes_lead_in_and_handover_at_same_instant():
    # robot alone, starting late: the lead-in idle time is robot idle time, not functional delay
    f = M.fluency([_ev(2.0, "robot_motion_start"), _ev(4.0, "robot_motion_stop"), _ev(5.0, "trial_end")])
    assert f["robot_idle"] == pytest.approx(0.6) and f["human_idle"] == 1.0 and f["functional_delay_s"] == 0.0
    # the robot starts exactly when the human stops: zero delay, no concurrency
    f = M.fluency([_ev(0.0, "human_motion_start"), _ev(2.0, "human_motion_stop"),
                   _ev(2.0, "robot_motion_start"), _ev(4.0, "robot_motion_stop")])
    assert f["functional_delays_s"] == [] and f["concurrent_s"] == 0.0 and f["both_idle_s"] == 0.0
    # overlap instead of delay: robot starts before the human stops
    f = M.fluency([_ev(0.0, "human_motion_start"), _ev(2.0, "human_motion_stop"),
                   _ev(1.5, "robot_motion_start"), _ev(4.0, "robot_motion_stop")])
    assert f["functional_delay_s"] == 0.0 and f["concurrent_s"] == 0.5


def test_fluency_malformed_timelines():
    with pytest.raises(ValueError, match="already active"):
        M.fluency([_ev(0.0, "robot_motion_start"), _ev(1.0, "robot_motion_start"), _ev(2.0, "trial_end")])
    with pytest.raises(ValueError, match="was not active"):
        M.fluency([_ev(1.0, "human_motion_stop"), _ev(2.0, "trial_end")])
    with pytest.raises(ValueError, match="empty"):
        M.fluency([])


def test_fluency_summary_mean_and_pooled():
    a = M.fluency(TIMELINE)  # T 10, robot idle 6.5 s, F-DEL 2 s
    b = M.fluency([_ev(0.0, "robot_motion_start"), _ev(5.0, "trial_end")])  # T 5, robot idle 0, human idle 5
    s = M.fluency_summary([a, b])
    assert s["n"] == 2
    assert s["robot_idle"]["mean"] == pytest.approx((0.65 + 0.0) / 2)
    assert s["robot_idle"]["pooled"] == pytest.approx(6.5 / 15)
    assert s["human_idle"]["pooled"] == pytest.approx((5 + 5) / 15)
    assert s["functional_delay"]["pooled"] == pytest.approx(2 / 15)
    assert s["concurrent_activity"]["mean"] == pytest.approx(0.05)


def test_likert_summary_with_reverse_coding():
    answers = [{"statement_id": "fluent", "value": v, "scale": 7} for v in (5, 6, 7)] + \
              [{"statement_id": "unsafe", "value": v, "scale": 7} for v in (1, 2)]
    s = M.likert_summary(answers, reverse=["unsafe"])
    assert s["fluent"]["mean"] == 6.0 and s["fluent"]["median"] == 6 and s["fluent"]["std"] == 1.0
    assert s["unsafe"]["mean"] == 6.5   # reverse-coded 7, 6
    assert s["fluent"]["counts"] == {1: 0, 2: 0, 3: 0, 4: 0, 5: 1, 6: 1, 7: 1}
