"""The joint controller (sim_handover/follower.py): jerk-limited moves to rest within the
limits, halts that brake to rest, and a brake that still stops when ruckig refuses to plan it."""

from __future__ import annotations

import numpy as np

from core.interface import JointLimits
from sim_handover.follower import N_JOINTS, JointFollower

DT = 1.0 / 240.0
LIMITS = JointLimits(velocity=np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]),
                     acceleration=np.array([6.75, 3.375, 4.5, 5.625, 6.75, 9.0, 9.0]),
                     jerk=np.array([375.0, 187.5, 250.0, 312.5, 375.0, 500.0, 500.0]))


def run(follower: JointFollower, max_steps: int = 2000) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    states = []
    while follower.moving and len(states) < max_steps:
        states.append(tuple(np.copy(x) for x in follower.step()))
    return states


def test_a_move_ends_at_the_target_at_rest_within_the_limits():
    follower = JointFollower(np.zeros(N_JOINTS), DT)
    target = np.array([0.3, -0.2, 0.1, -0.4, 0.2, 0.5, -0.3])
    follower.move_to(target, duration_s=0.15, limits=LIMITS)
    states = run(follower)
    assert not follower.moving and follower.failures == 0
    np.testing.assert_allclose(states[-1][0], target, atol=1e-9)
    dq = np.array([s[1] for s in states])
    ddq = np.array([s[2] for s in states])
    assert np.all(np.abs(dq) <= LIMITS.velocity + 1e-9) and np.all(np.abs(ddq) <= LIMITS.acceleration + 1e-9)


def test_a_halt_brakes_to_rest_short_of_the_target():
    follower = JointFollower(np.zeros(N_JOINTS), DT)
    target = np.full(N_JOINTS, 1.0)
    follower.move_to(target, duration_s=0.15, limits=LIMITS)
    for _ in range(60):
        follower.step()
    assert np.abs(follower.dq).max() > 0.1
    follower.halt(LIMITS)
    states = run(follower)
    assert not follower.moving and np.all(states[-1][1] == 0.0)
    assert np.all(states[-1][0] < target)


def test_a_brake_ruckig_refuses_still_stops_the_arm():
    """A state a live session reached (a halt right after a collision reflex): ruckig raised
    'error in step 2' planning the brake, and the simulator node died with it."""
    follower = JointFollower(np.zeros(N_JOINTS), DT)
    follower.move_to(np.full(N_JOINTS, 0.5), duration_s=0.15, limits=LIMITS)
    follower.q = np.array([-0.0379765039416708, -0.07881342383359022, 0.3836362422470211, -2.284864821891538,
                           0.2943975270496595, 2.73359409059114, 0.6980779585628037])
    follower.dq = np.array([0.05226760971886691, 0.02613380485943342, -0.03229993497518014, 0.04355634143238915,
                            0.05226760971886666, -0.06925940482027204, -0.06969014629182224])
    follower.ddq = np.array([-6.261046820552487, -3.130523410276233, 2.578682295523799, -5.217539017127073,
                             -6.261046820552487, 7.419901372897525, 8.348062427403317])
    follower.halt(LIMITS)
    start = follower.q.copy()
    states = run(follower)
    assert follower.failures == 1 and not follower.moving
    assert np.all(states[-1][1] == 0.0)
    assert np.abs(states[-1][0] - start).max() < 0.01  # braked from 0.07 rad/s: within millimetres
