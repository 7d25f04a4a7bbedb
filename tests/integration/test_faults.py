"""Fault injection (app/bench/faults.py): each case asserts the safe state the robot reaches,
how soon, and that the trial's record is complete. Lock-step cases run in simulated time; the
live cases run one servo pipeline of node processes (policy node killed and restarted, safety
node killed, e-stop). The watchdog steps of the nodes are tested on a virtual clock."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from app.bench.faults import FAULT_AT_S, live_case, live_servo_pipeline, lockstep_case, record_complete
from app.nodes.safety_node import feed_watchdog, keepalive, node_watchdog
from app.nodes.sim_node import CommandWatch
from app.runtime.messages import Array, Header, PerceptionTrack, SafetyCommand
from sim_handover.trial.runner import TrialKey, TrialResult


def test_a_record_without_a_close_may_lack_the_close_distance_but_not_one_with_a_close():
    def result(attempts, error):
        fields = dict(trial_seed=1, outcome="timeout", failures=["timeout"], time_to_handover_s=None,
                      grasp_attempts=attempts, min_hand_distance_m=0.2, max_ee_speed_mps=0.3, protective_stops=1,
                      sim_time_s=4.0, grip="axis0+", max_joint_velocity_ratio=0.5, max_joint_acceleration_ratio=0.5,
                      max_joint_jerk_ratio=0.5, max_commanded_joint_velocity_ratio=0.5,
                      max_commanded_joint_acceleration_ratio=0.5, max_commanded_joint_jerk_ratio=0.5,
                      max_free_joint_velocity_ratio=0.5, max_free_joint_acceleration_ratio=0.5,
                      max_free_joint_jerk_ratio=0.5, close_reasons=["cage"] * attempts, final_close_grasp_error_m=error,
                      events=[{"t_s": 4.0, "kind": "trial_end"}])
        return TrialResult(key=TrialKey("mug", "middle", 0, 0), **fields)

    assert record_complete(result(0, None)) and record_complete(result(1, 0.02))
    assert not record_complete(result(1, None))
    assert not record_complete(dataclasses.replace(result(0, None), max_joint_jerk_ratio=None))


@pytest.mark.parametrize("fault, expected", [
    ("dropped_frames", "perception_stale"),
    ("delayed_frames", "perception_stale"),
    ("nan_points", "no_distance"),
])
def test_a_perception_fault_stops_the_robot_for_good(fault, expected):
    report, safety = lockstep_case(fault)
    after = [d for t, d in safety.decisions if t > FAULT_AT_S + 0.25]
    assert after and all(d.protective_stop and d.q_target is not None and d.halt for d in after)
    assert expected in report["reasons"] and report["safe_state"] == "protective_stop"
    print(f"{fault}: at rest {report['time_to_safe_state_s']:.2f} s after the fault")
    assert report["time_to_safe_state_s"] < 1.0
    # the record is complete: judged, no contact, the stop counted
    assert report["outcome"] == "timeout" and not report["hand_contact"]
    assert report["protective_stops"] >= 1 and report["record_complete"]


def test_a_nan_action_halts_smoothly_and_is_counted():
    report, safety = lockstep_case("nan_action")
    after = [d for t, d in safety.decisions if t > FAULT_AT_S]
    assert after and all(d.halt and not d.protective_stop and d.reason == "non_finite" for d in after)
    assert safety.stage.counters.rejected["non_finite"] == len(after)
    print(f"nan_action: at rest {report['time_to_safe_state_s']:.2f} s after the fault")
    assert report["time_to_safe_state_s"] < 1.0 and report["safe_state"] == "halt"
    assert report["outcome"] == "timeout" and report["protective_stops"] == 0 and report["record_complete"]
    assert report["max_joint_acceleration_ratio"] < 1.0


def _track(uid: str, t: float) -> PerceptionTrack:
    return PerceptionTrack(header=Header(source="perception", seq=0, capture_time_s=t),
                           object_points_m=Array.from_numpy(np.zeros((0, 3), np.float32)),
                           hand_points_m=Array.from_numpy(np.zeros((0, 3), np.float32)), position_m=(0.0, 0.0, 0.0),
                           velocity_mps=(0.0, 0.0, 0.0), covariance=Array.from_numpy(np.eye(6)), status="tracking",
                           trial_uid=uid)


def test_safety_node_watchdogs_wait_stop_and_resume_on_a_virtual_clock():
    w = node_watchdog()
    first = feed_watchdog(w, "t-0", None, "alive", 100.0)
    assert first.state == "halt" and first.reasons == ("perception_missing",)  # waiting: no stop
    assert feed_watchdog(w, "t-0", _track("t-1", 100.0), None, 100.0).state == "halt"  # another trial's
    assert feed_watchdog(w, "t-0", _track("t-0", 100.0), "alive", 100.02).ok
    stale = feed_watchdog(w, "t-0", _track("t-0", 100.0), "alive", 100.2)  # the newest frame is 200 ms old
    assert stale.state == "protective_stop" and stale.reasons == ("perception_stale",)
    assert feed_watchdog(w, "t-0", _track("t-0", 100.19), "alive", 100.2).ok  # fresh again: resume
    gone = feed_watchdog(w, "t-0", _track("t-0", 100.2), "gone", 100.21)
    assert gone.state == "halt" and gone.reasons == ("policy_lost",)
    assert feed_watchdog(w, "t-0", _track("t-0", 100.22), "stale", 100.23).state == "halt"
    assert feed_watchdog(w, "t-0", _track("t-0", 100.3), "alive", 100.31).ok  # restarted and beating


def _command(protective_stop: bool = False) -> SafetyCommand:
    return SafetyCommand(header=Header(source="safety", seq=3, capture_time_s=5.0), joint_targets_rad=(0.0,) * 7,
                         gripper_closed=True, protective_stop=protective_stop, acceleration_scale=0.3, jerk_scale=0.05)


def test_keepalive_repeats_flags_without_a_new_target():
    k = keepalive(_command(), seq=9)
    assert k.keepalive and not k.move and k.header.seq == 9 and k.header.capture_time_s == 5.0
    assert k.gripper_closed and not k.protective_stop


def test_robot_command_watchdog_halts_once_per_break_and_rearms():
    watch = CommandWatch(0.1)
    assert watch.expired(10.0, False) is None  # not armed before the first command
    watch.arrived(10.0, _command())
    assert watch.expired(10.1, True) is None
    halt = watch.expired(10.11, True)
    assert halt is not None and halt.halt and halt.q_target is None and not halt.protective_stop
    assert halt.gripper_closed and halt.acceleration_scale == 0.3 and halt.jerk_scale == 0.05
    assert watch.expired(10.5, True) is None  # once per break
    watch.arrived(10.6, _command(protective_stop=True))
    assert watch.expired(10.8, True).protective_stop  # a stop stays one


@pytest.fixture(scope="module")
def servo_pipeline():
    with live_servo_pipeline() as pipeline:
        yield pipeline


@pytest.mark.slow
@pytest.mark.parametrize("case", ["estop", "safety_killed", "policy_killed", "estop_safety_killed"])
def test_live_fault_reaches_the_safe_state_and_the_record_is_complete(servo_pipeline, case):
    report = live_case(case, *servo_pipeline)
    print(case, report)
    assert report["record_complete"] and not report["hand_contact"]
    assert report["time_to_safe_state_s"] < 1.0
    if case == "estop":
        assert report["safe_state"] == "protective_stop" and report["protective_stops"] >= 1
        assert report["outcome"] == "timeout"
    else:
        assert report["node_back_after_s"] is not None  # the supervisor restarted it
    if case == "safety_killed":
        assert report["robot_watchdog_halts"] >= 1
    if case == "estop_safety_killed":  # the restarted node kept the latch: the arm never moved again
        assert report["node_back_after_s"] is not None and report["resumed_at_s"] is None
