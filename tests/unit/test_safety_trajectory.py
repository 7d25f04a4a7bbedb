import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safety.limits import DEFAULT_MARGINS, PANDA_LIMITS, JointMargins
from safety.trajectory import (
    HRISpeedProfile,
    TrajectoryError,
    plan_joint_trajectory,
    plan_stop,
    plan_with_cartesian_cap,
    scale_for_jacobian_norm,
)

L, P = PANDA_LIMITS, HRISpeedProfile()
LO, HI = DEFAULT_MARGINS.lower(L), DEFAULT_MARGINS.upper(L)
READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
REST = np.zeros(7)


def unit7():
    return st.lists(st.floats(0, 1), min_size=7, max_size=7).map(np.array)


def inside(u):
    """Joints at fractions ``u`` of the range inside the margins, also after rounding at the
    bounds (u = 1 lands a hair past HI)."""
    return np.clip(LO + u * (HI - LO), LO, HI)


def check_dense(traj, n=400, tol=1e-6):
    ts = np.linspace(0, traj.duration, n)
    q, dq, ddq = traj.sample_many(ts)
    assert np.all(np.abs(dq) <= traj.max_velocity * (1 + tol) + 1e-9)
    assert np.all(np.abs(ddq) <= traj.max_acceleration * (1 + tol) + 1e-9)
    dt = ts[1] - ts[0]
    if traj.duration > 0:
        jerk = np.diff(ddq, axis=0) / dt  # finite-difference jerk is a lower bound of sup |j|
        assert np.all(np.abs(jerk) <= traj.max_jerk * (1 + 1e-3) + 1e-6)
    assert np.all(q >= L.q_min) and np.all(q <= L.q_max)
    return q, dq, ddq


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(unit7(), unit7(), st.floats(0.05, 1.0))
def test_rest_to_rest_within_scaled_limits(a, b, scale):
    q0, qt = inside(a), inside(b)
    traj = plan_joint_trajectory(q0, REST, REST, qt, L, P, scale)
    np.testing.assert_allclose(traj.max_velocity, L.velocity * P.velocity_fraction * scale)
    q, dq, ddq = check_dense(traj)
    np.testing.assert_allclose(q[0], q0, atol=1e-9)
    np.testing.assert_allclose(q[-1], qt, atol=1e-9)
    np.testing.assert_allclose(dq[[0, -1]], 0, atol=1e-9)
    np.testing.assert_allclose(ddq[[0, -1]], 0, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(unit7(), st.lists(st.floats(-1, 1), min_size=7, max_size=7).map(np.array))
def test_moving_start_ends_at_rest_at_target(b, v):
    dq0 = v * L.velocity * P.velocity_fraction * 0.5  # inside the limits
    qt = LO + 0.2 + b * (HI - LO - 0.4)
    q0 = np.clip(READY, LO + 0.3, HI - 0.3)
    traj = plan_joint_trajectory(q0, dq0, REST, qt)
    q, dq, ddq = check_dense(traj)
    np.testing.assert_allclose(q[-1], qt, atol=1e-8)  # ruckig reaches a target to about 1e-8 rad
    np.testing.assert_allclose(dq[-1], 0, atol=1e-9)
    np.testing.assert_allclose(dq[0], dq0, atol=1e-9)


def test_rejects_targets_outside_margins_and_bad_input():
    qt = READY.copy(); qt[3] = L.q_max[3] - 0.01
    with pytest.raises(TrajectoryError):
        plan_joint_trajectory(READY, REST, REST, qt)
    with pytest.raises(TrajectoryError):
        plan_joint_trajectory(READY, REST, REST, READY + np.nan)
    with pytest.raises(TrajectoryError):
        plan_joint_trajectory(READY, REST, REST, READY, scale=0.0)
    # a looser margin accepts it
    plan_joint_trajectory(READY, REST, REST, qt, margins=JointMargins(0.005))


def test_lower_scale_is_slower():
    qt = READY + 0.4
    fast = plan_joint_trajectory(READY, REST, REST, qt, scale=1.0)
    slow = plan_joint_trajectory(READY, REST, REST, qt, scale=0.25)
    assert slow.duration > fast.duration
    assert fast.sample(-1)[0] == pytest.approx(READY)
    assert fast.sample(fast.duration + 5)[0] == pytest.approx(qt)


def test_stops_come_to_rest():
    dq0 = np.full(7, 0.8)
    halt = plan_stop(READY, dq0, REST)
    pstop = plan_stop(READY, dq0, REST, protective=True)
    assert pstop.duration < halt.duration
    for t in (halt, pstop):
        np.testing.assert_allclose(t.sample(t.duration)[1], 0, atol=1e-9)
        check_dense(t)


def test_cartesian_cap():
    jn = 0.8  # m/rad, a bound of the translational Jacobian's norm

    def ee_speed(q, dq):
        return jn * float(np.linalg.norm(dq))

    traj = plan_with_cartesian_cap(READY, REST, REST, READY + 0.5,
                                   lambda qs, dqs: np.array([ee_speed(q, dq) for q, dq in zip(qs, dqs)]))
    ts = np.linspace(0, traj.duration, 500)
    assert max(ee_speed(*traj.sample(t)[:2]) for t in ts) <= P.cartesian_speed_cap_mps * 1.01
    s = scale_for_jacobian_norm(jn)
    bound = jn * np.linalg.norm(L.velocity * P.velocity_fraction * s)
    assert bound == pytest.approx(P.cartesian_speed_cap_mps)
    assert scale_for_jacobian_norm(0.0) == 1.0


@settings(max_examples=30, deadline=None)
@given(unit7(), unit7(), st.lists(st.floats(-1, 1), min_size=7, max_size=7).map(np.array))
def test_exact_position_extrema_bound_dense_samples(a, b, v):
    # ruckig 0.19.4's own position_extrema misses interior extrema; ours must not
    q0, qt = inside(a), inside(b)
    dq0 = v * L.velocity * P.velocity_fraction * 0.9
    try:
        traj = plan_joint_trajectory(q0, dq0, REST, qt)
    except TrajectoryError:
        return  # would overshoot the hard limits: refused
    lo, hi = traj.position_extrema()
    q = traj.sample_many(np.linspace(0, traj.duration, 1000))[0]
    assert np.all(q <= hi + 1e-12) and np.all(q >= lo - 1e-12)
    assert np.all(lo >= L.q_min) and np.all(hi <= L.q_max)


def test_overshooting_moving_start_is_refused():
    q0 = READY.copy(); q0[0] = HI[0] - 0.01
    dq0 = REST.copy(); dq0[0] = 1.0  # toward q_max[0], cannot stop within 0.06 rad at 30 % accel
    with pytest.raises(TrajectoryError):
        plan_joint_trajectory(q0, dq0, REST, READY)


def test_speed_scale_drop_brakes_within_acceleration_and_jerk():
    dq0 = np.full(7, 1.0)  # above the 0.1-scaled velocity limit
    traj = plan_joint_trajectory(READY, dq0, REST, READY + 0.3, scale=0.1)
    ts = np.linspace(0, traj.duration, 2000)
    q, dq, ddq = traj.sample_many(ts)
    assert np.all(np.abs(dq) <= np.abs(dq0) + 1e-9)
    assert np.all(np.abs(ddq) <= traj.max_acceleration * (1 + 1e-6))
    np.testing.assert_allclose(q[-1], READY + 0.3, atol=1e-9)
    late = ts > traj.duration / 2
    assert np.all(np.abs(dq[late]) <= traj.max_velocity * (1 + 1e-6))
