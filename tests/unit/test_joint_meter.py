"""The joint meter's peaks, overall and over free motion, and the Trials summary's joint-limit counts."""

import numpy as np
import pytest

from core.interface import JointLimits
from core.outcomes import summarize
from sim_handover.joint_meter import JointMeter

DT = 0.01
LIMITS = JointLimits(velocity=np.ones(2), acceleration=np.ones(2) * 10.0, jerk=np.ones(2) * 1000.0)


def test_a_steady_ramp_reads_the_same_with_and_without_free_motion():
    meter = JointMeter(DT, n_joints=2)
    for k in range(10):
        meter.update(np.array([0.05 * k, -0.02 * k]))
    assert meter.peak_acceleration == pytest.approx([5.0, 2.0])
    assert meter.peak_jerk == pytest.approx([0.0, 0.0], abs=1e-9)
    assert meter.free_ratios(LIMITS, "free") == pytest.approx(
        {"free_velocity_ratio": 0.45, "free_acceleration_ratio": 0.5, "free_jerk_ratio": 0.0}, abs=1e-9)
    assert meter.ratios(LIMITS)["max_joint_acceleration_ratio"] == pytest.approx(0.5)


def test_a_jolt_in_a_contact_step_counts_only_overall():
    meter = JointMeter(DT, n_joints=2)
    velocities = [0.0, 0.01, 0.02, 0.5, 0.51, 0.52, 0.53]  # a jump of 0.48 rad/s in step 3
    for k, v in enumerate(velocities):
        meter.update(np.array([v, 0.0]), contact=(k == 3))
    assert meter.peak_acceleration[0] == pytest.approx(48.0)  # (0.5 - 0.02) / 0.01
    assert meter.free_peak_acceleration[0] == pytest.approx(1.0)
    # the jolt's jerk shows in steps 3 and 4: both span the contact step
    assert meter.peak_jerk[0] == pytest.approx(4700.0)
    assert meter.free_peak_jerk[0] == pytest.approx(0.0, abs=1e-6)
    assert meter.free_peak_velocity[0] == pytest.approx(0.53)  # free steps after it still count


def test_a_jolt_in_free_motion_counts_in_both():
    meter = JointMeter(DT, n_joints=2)
    for k, v in enumerate([0.0, 0.01, 0.5, 0.51]):
        meter.update(np.array([v, 0.0]), contact=(k == 0))
    assert meter.free_peak_acceleration[0] == pytest.approx(49.0)
    assert meter.free_ratios(LIMITS)["max_free_joint_acceleration_ratio"] == pytest.approx(4.9)


def _trial(commanded: float, measured: float, free: float | None) -> dict:
    row = {"object": "mug", "setting": "left", "outcome": "success", "failures": [], "time_to_handover_s": 5.0,
           "grasp_attempts": 1}
    for prefix, peak in (("max_commanded_joint", commanded), ("max_joint", measured), ("max_free_joint", free)):
        for q in ("velocity", "acceleration", "jerk"):
            row[f"{prefix}_{q}_ratio"] = peak if q == "acceleration" else (None if peak is None else 0.1)
    return row


def test_the_summary_counts_trials_over_a_limit_by_kind():
    trials = [_trial(1.0 + 5e-15, 4.0, 0.9), _trial(0.8, 1.2, 1.1), _trial(0.5, 0.7, None),
              {"object": "mug", "setting": "left", "outcome": "error", "failures": [], "time_to_handover_s": None,
               "grasp_attempts": 0}]
    limits = summarize(trials)["joint_limits"]
    assert limits["commanded"] == {"n": 3, "over_limit": 0, "max_ratio": pytest.approx(1.0)}  # rounding is not over
    assert limits["measured"] == {"n": 3, "over_limit": 2, "max_ratio": 4.0}
    assert limits["free_motion"] == {"n": 2, "over_limit": 1, "max_ratio": 1.1}  # a record without the field is left out
