"""The person's compliant hold (sim_handover/hold.py): a pure wrench, stepped here as PyBullet
steps a free body (semi-implicit Euler: the velocity first, then the position with it)."""

import numpy as np
import pybullet as pb
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.transforms import rotation_about_axis, rotation_angle
from sim_handover.hold import BodyState, HoldGains, HoldTarget, hold_wrench
from sim_handover.trial.runner import TrialConfig, TrialKey, build_world
from sim_handover.world import GRAVITY, WorldConfig, hold_gains

DT = 1 / 240
G = np.array(GRAVITY)
DEFAULTS = WorldConfig()
GAINS = hold_gains(DEFAULTS)
PEN_MASS = 0.02
PEN_INERTIA = np.diag([1e-7, 2e-5, 2e-5])  # a thin rod along x


def _at_rest(position=(0.0, 0.0, 0.0), rotation=None) -> BodyState:
    return BodyState(np.asarray(position, float), np.zeros(3), np.eye(3) if rotation is None else rotation, np.zeros(3))


STILL = HoldTarget(np.zeros(3), np.zeros(3), np.zeros(3), np.eye(3))


def _simulate(body: BodyState, gains: HoldGains, mass: float, inertia: np.ndarray, steps: int,
              push=np.zeros(3)) -> list[BodyState]:
    """The held body under the hold, gravity and a steady push; rotations integrated exactly."""
    states = [body]
    for _ in range(steps):
        force, torque = hold_wrench(body, STILL, gains, mass, inertia, G, DT)
        velocity = body.velocity + (force + push + mass * G) / mass * DT
        angular = body.angular_velocity + np.linalg.solve(inertia, torque) * DT
        angle = np.linalg.norm(angular) * DT
        turn = rotation_about_axis(angular / np.linalg.norm(angular), angle) if angle > 0 else np.eye(3)
        body = BodyState(body.position + velocity * DT, velocity, turn @ body.rotation, angular)
        states.append(body)
    return states


def test_the_hold_carries_the_weight_of_a_body_held_where_the_person_holds_it():
    force, torque = hold_wrench(_at_rest(), STILL, GAINS, 0.3, np.eye(3) * 1e-3, G, DT)
    np.testing.assert_allclose(force, [0.0, 0.0, 0.3 * 9.81], atol=1e-9)
    np.testing.assert_allclose(torque, 0.0, atol=1e-12)


def test_a_steady_push_moves_the_held_body_by_the_push_over_the_stiffness_as_a_backward_euler_spring_does():
    push = np.array([3.0, 0.0, 0.0])  # a finger leaning on the object
    mass, k, d = 0.3, GAINS.stiffness_n_per_m, GAINS.damping_ns_per_m
    last = _simulate(_at_rest(), GAINS, mass, np.eye(3) * 1e-3, 2400, push)[-1]
    np.testing.assert_allclose(last.position, push / k * (1 + (d + k * DT) * DT / mass), atol=1e-6)
    np.testing.assert_allclose(last.position[0], push[0] / k, rtol=0.2)


def test_a_light_pen_pushed_off_returns_without_diverging_where_an_explicit_spring_would():
    off = rotation_about_axis([1.0, 0.0, 0.0], 0.3) @ rotation_about_axis([0.0, 0.0, 1.0], 0.2)
    states = _simulate(_at_rest((0.01, -0.005, 0.0), off), GAINS, PEN_MASS, PEN_INERTIA, 480)
    offsets = [np.linalg.norm(s.position) for s in states]
    angles = [rotation_angle(s.rotation) for s in states]
    assert max(offsets) <= offsets[0] + 1e-12 and offsets[-1] < 1e-4
    assert max(angles) <= angles[0] + 1e-9 and angles[-1] < 1e-3
    # the same spring and damper applied explicitly: the damper alone reverses and grows the
    # velocity every step (D dt / m > 2)
    assert GAINS.damping_ns_per_m * DT / PEN_MASS > 2
    x, v = 0.01, 0.0
    for _ in range(50):
        v += (-GAINS.stiffness_n_per_m * x - GAINS.damping_ns_per_m * v) / PEN_MASS * DT
        x += v * DT
    assert abs(x) > 1.0


def test_the_hold_follows_the_persons_path_with_its_acceleration_fed_forward():
    """A body on the path at the path's velocity gets just what keeps it there: its weight and
    the path's acceleration."""
    target = HoldTarget(np.zeros(3), np.array([0.1, 0.0, 0.0]), np.array([0.5, -0.2, 0.0]), np.eye(3))
    # where and how fast the body is when one step of the path's acceleration brings it onto the target
    body = BodyState(-target.velocity * DT, target.velocity - target.acceleration * DT, np.eye(3), np.zeros(3))
    force, _ = hold_wrench(body, target, GAINS, 0.3, np.eye(3) * 1e-3, G, DT)
    np.testing.assert_allclose(force, 0.3 * (target.acceleration - G), atol=1e-9)


def test_a_loosened_hold_is_the_hold_scaled():
    half = GAINS.scaled(0.5)
    assert half.max_force_n == GAINS.max_force_n / 2 and half.stiffness_n_per_m == GAINS.stiffness_n_per_m / 2
    assert GAINS.scaled(0.0).max_torque_nm == 0.0


@settings(max_examples=200, deadline=None)
@given(position=st.tuples(*[st.floats(-0.5, 0.5)] * 3), velocity=st.tuples(*[st.floats(-3, 3)] * 3),
       angular=st.tuples(*[st.floats(-30, 30)] * 3), angle=st.floats(0, 3.1), mass=st.floats(0.01, 2.0),
       strength=st.floats(0.0, 1.0))
def test_the_hold_never_puts_up_more_than_its_strength(position, velocity, angular, angle, mass, strength):
    gains = GAINS.scaled(strength)
    body = BodyState(np.array(position), np.array(velocity), rotation_about_axis([0.3, -0.5, 0.8], angle),
                     np.array(angular))
    force, torque = hold_wrench(body, STILL, gains, mass, PEN_INERTIA * mass / PEN_MASS, G, DT)
    assert np.linalg.norm(force) <= gains.max_force_n * (1 + 1e-9) + 1e-12
    assert np.linalg.norm(torque) <= gains.max_torque_nm * (1 + 1e-9) + 1e-12


@pytest.mark.parametrize("field", ["hold_stiffness_n_per_m", "hold_damping_ns_per_m", "hold_torque_nm"])
def test_negative_hold_settings_are_refused(field):
    with pytest.raises(ValueError, match=field):
        WorldConfig(**{field: -1.0})


def _held_object_off_the_path(push_n: float, seconds: float = 3.0) -> list[float]:
    """A moving person's hold on the mug, the arm at home and out of reach: each step's distance
    (m) of the object from where the person means it, with a steady sideways push on it."""
    world, _ = build_world(TrialKey("mug", "left_to_right", 0, 0), TrialConfig())
    try:
        off = []
        for _ in range(int(seconds / world.dt)):
            com = world.p.getBasePositionAndOrientation(world.object)[0]
            world.p.applyExternalForce(world.object, -1, [0.0, push_n, 0.0], com, pb.WORLD_FRAME)
            world.step()
            off.append(float(np.linalg.norm(world.T_world_obj()[:3, 3] - world.motion.position(world.time))))
        return off
    finally:
        world.close()


def test_the_hold_keeps_the_object_on_the_persons_path_and_gives_way_to_a_push():
    assert max(_held_object_off_the_path(0.0)) < 0.001
    pushed = _held_object_off_the_path(3.0)
    assert 0.5 * 3.0 / DEFAULTS.hold_stiffness_n_per_m < pushed[-1] < 2 * 3.0 / DEFAULTS.hold_stiffness_n_per_m
