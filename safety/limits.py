"""Franka Emika Panda limit tables and joint-limit margins.

Every number is copied from Franka's "Robot and interface specifications"
(frankaemika.github.io/docs/control_parameters.html, Panda, not FR3);
nothing else in ``safety/`` restates them. Arrays are float64, shape (7,), and read-only,
so a shared :data:`PANDA_LIMITS` cannot be altered by accident.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

N_JOINTS = 7


def _frozen(values) -> np.ndarray:
    a = np.array(values, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class CartesianLimits:
    """Cartesian end-effector limits: translation (m/s, m/s^2, m/s^3), rotation (rad/...)."""

    translation_velocity_mps: float = 1.7
    translation_acceleration_mps2: float = 13.0
    translation_jerk_mps3: float = 6500.0
    rotation_velocity_radps: float = 2.5
    rotation_acceleration_radps2: float = 25.0
    rotation_jerk_radps3: float = 12500.0
    gripper_max_opening_m: float = 0.08


@dataclass(frozen=True, eq=False)
class PandaLimits:
    """Per-joint position, velocity, acceleration and jerk limits of the Panda (rad, s)."""

    q_min: np.ndarray = field(default_factory=lambda: _frozen(
        [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]))
    q_max: np.ndarray = field(default_factory=lambda: _frozen(
        [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]))
    velocity: np.ndarray = field(default_factory=lambda: _frozen(
        [2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100]))
    acceleration: np.ndarray = field(default_factory=lambda: _frozen(
        [15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]))
    jerk: np.ndarray = field(default_factory=lambda: _frozen(
        [7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0]))
    cartesian: CartesianLimits = field(default_factory=CartesianLimits)

    def __post_init__(self):
        for name in ("q_min", "q_max", "velocity", "acceleration", "jerk"):
            a = _frozen(getattr(self, name))
            if a.shape != (N_JOINTS,) or not np.all(np.isfinite(a)):
                raise ValueError(f"{name} must be 7 finite numbers, got {a!r}")
            object.__setattr__(self, name, a)
        if np.any(self.q_min >= self.q_max):
            raise ValueError("q_min must be below q_max for every joint")
        if np.any(self.velocity <= 0) or np.any(self.acceleration <= 0) or np.any(self.jerk <= 0):
            raise ValueError("velocity, acceleration and jerk limits must be positive")


#: The shared, read-only Panda limit table.
PANDA_LIMITS = PandaLimits()


@dataclass(frozen=True)
class JointMargins:
    """Distance kept from the hard joint limits (rad), one number for every joint.

    0.02 rad (~1.1 deg) leaves four times the joint controller's tracking error (< 0.005 rad
    while moving) for the controller's own limit check, which stops the real robot on a
    violation. A wider margin costs reach: many grasps need joint 6 near its upper limit,
    and 0.05 rad there left the hand ~2 deg off the grasp, adding seconds of crawling.
    """

    margin_rad: float = 0.02

    def __post_init__(self):
        if not np.isfinite(self.margin_rad) or self.margin_rad < 0:
            raise ValueError("margin_rad must be finite and >= 0")

    def lower(self, limits: PandaLimits = PANDA_LIMITS) -> np.ndarray:
        return limits.q_min + self.margin_rad

    def upper(self, limits: PandaLimits = PANDA_LIMITS) -> np.ndarray:
        return limits.q_max - self.margin_rad


DEFAULT_MARGINS = JointMargins()


def _as_q(q) -> np.ndarray:
    a = np.asarray(q, dtype=np.float64)
    if a.shape != (N_JOINTS,):
        raise ValueError(f"expected 7 joint values, got shape {a.shape}")
    return a


def clamp_to_limits(q, margins: JointMargins = DEFAULT_MARGINS,
                    limits: PandaLimits = PANDA_LIMITS) -> np.ndarray:
    """Clamp joint positions into [q_min + margin, q_max - margin]. Raises ``ValueError`` on
    a wrong shape or a non-finite value (a NaN must never be turned into a target)."""
    a = _as_q(q)
    if not np.all(np.isfinite(a)):
        raise ValueError("non-finite joint position")
    return np.clip(a, margins.lower(limits), margins.upper(limits))


def within_limits(q, margins: JointMargins | None = None,
                  limits: PandaLimits = PANDA_LIMITS) -> bool:
    """True when ``q`` is 7 finite values inside the limits (shrunk by ``margins`` if given)."""
    try:
        a = _as_q(q)
    except (ValueError, TypeError):
        return False
    if not np.all(np.isfinite(a)):
        return False
    m = margins or JointMargins(0.0)
    return bool(np.all(a >= m.lower(limits)) and np.all(a <= m.upper(limits)))
