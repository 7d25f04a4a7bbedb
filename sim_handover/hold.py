"""The person's hold on the object before release: a compliant grasp of limited strength.

A hand holding an object out is a spring and a damper about where the person means to hold
it, not a clamp. A rigid hold (a fixed constraint capped at the hold's force) answered every
finger that touched the object with up to the full hold force within one physics step, and
stuck or slipped from one step to the next; those jolts passed through the fingers into the
12 N m wrist, whose measured acceleration then went past its rated limit (1.1-2.2x on joint 6).
A compliant hold gives way by the push over its stiffness, so the force on the fingers builds
over many steps.

Each physics step the hold's wrench is the one a backward (implicit) Euler step of the spring
and damper gives: stable for every object's mass and inertia. An explicit spring with these
gains diverges on a 20 g pen, whose damping alone (D dt / m above 2) overshoots in one step.
Held against a steady push F, the object settles at F / K times 1 + (D + K dt) dt / m (1.17 for
a 0.3 kg mug at the defaults), as a backward-Euler spring does. The person carries the object's
weight and its planned acceleration (feedforward), so the spring answers only what pushes the
object off the person's path. The force and the torque are each
clipped to the hold's strength: a stronger push makes the object slip in the hand.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from core.transforms import rotvec_from_rotation


@dataclasses.dataclass(frozen=True)
class HoldGains:
    stiffness_n_per_m: float
    damping_ns_per_m: float
    rotational_stiffness_nm_per_rad: float
    rotational_damping_nms_per_rad: float
    max_force_n: float
    max_torque_nm: float

    def scaled(self, factor: float) -> HoldGains:
        """The hold loosened to ``factor`` of itself (the person opening the hand)."""
        return HoldGains(*(factor * v for v in dataclasses.astuple(self)))


@dataclasses.dataclass(frozen=True)
class BodyState:
    """The held body's centre of mass: position, velocity, orientation, angular velocity (world)."""

    position: np.ndarray
    velocity: np.ndarray
    rotation: np.ndarray
    angular_velocity: np.ndarray


@dataclasses.dataclass(frozen=True)
class HoldTarget:
    """Where the person holds the object at the end of the step, the path's velocity and
    acceleration there, and the orientation they hold it at (on a turning path the rotational
    spring alone follows the turn: a person's turn is slow beside its stiffness over inertia)."""

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    rotation: np.ndarray


def _clipped(v: np.ndarray, limit: float) -> np.ndarray:
    norm = float(np.linalg.norm(v))
    return v * (limit / norm) if norm > limit else v


def hold_wrench(body: BodyState, target: HoldTarget, gains: HoldGains, mass_kg: float, inertia_world: np.ndarray,
                gravity: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The hand's force (N) and torque (N m) on the body's centre of mass over the next step.

    Solves m (v' - v) / dt = m a_ref - K (x + v' dt - x_ref) - D (v' - v_ref) for the velocity
    v' at the end of the step (and its rotational twin with the inertia matrix), and returns the
    wrench that gives it, gravity carried, clipped to the hold's strength."""
    m, k, d = mass_kg, gains.stiffness_n_per_m, gains.damping_ns_per_m
    v_next = (m * body.velocity / dt + m * target.acceleration - k * (body.position - target.position)
              + d * target.velocity) / (m / dt + d + k * dt)
    force = m * (v_next - body.velocity) / dt - m * np.asarray(gravity, dtype=float)

    inertia = np.asarray(inertia_world, dtype=float)
    k_r, d_r = gains.rotational_stiffness_nm_per_rad, gains.rotational_damping_nms_per_rad
    error = rotvec_from_rotation(body.rotation @ np.asarray(target.rotation).T)  # world frame, body from target
    w_next = np.linalg.solve(inertia / dt + (d_r + k_r * dt) * np.eye(3),
                             inertia @ body.angular_velocity / dt - k_r * error)
    torque = inertia @ (w_next - body.angular_velocity) / dt
    return _clipped(force, gains.max_force_n), _clipped(torque, gains.max_torque_nm)
