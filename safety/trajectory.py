"""Jerk-limited joint trajectories with ruckig, scaled by an HRI speed profile.

Only single-target planning is used: current state -> target state at rest
(``Ruckig(dofs)`` offline ``calculate``); ruckig's intermediate waypoints are never set
(that feature calls a cloud service). Limits are the Panda's (``safety.limits``)
times the profile's fractions; the speed ``scale`` (separation monitoring, Cartesian cap)
multiplies the velocity limits only, so the robot keeps its full profile deceleration.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig, Trajectory

from safety.limits import DEFAULT_MARGINS, N_JOINTS, PANDA_LIMITS, JointMargins, PandaLimits


class TrajectoryError(ValueError):
    """A target or state that cannot or must not be planned."""


@dataclass(frozen=True)
class HRISpeedProfile:
    """Fractions of the Panda limits for motion near people, and the Cartesian speed cap.

    Defaults: 0.5 m/s TCP cap (the issue's default; it, not the joint speed, bounds the hand
    near a person), 80 % of the joint velocity limits (the wrist must turn the gripper to a
    grasp as fast as the expert asks: at 50 % handovers took ~1 s longer; the rest leaves room
    for the joint controller's tracking overshoot), 45 % of the acceleration limits (each
    policy step's target is reached at rest, so acceleration sets the speed over a 3-6 cm
    step; at 30 % handovers took ~0.7 s longer) and 5 % of the jerk limits: Panda jerk limits
    (>= 3750 rad/s^3) are far above what reads as smooth to a person next to the robot.
    """

    cartesian_speed_cap_mps: float = 0.5
    velocity_fraction: float = 0.8
    acceleration_fraction: float = 0.45
    jerk_fraction: float = 0.05

    def __post_init__(self):
        for name in ("velocity_fraction", "acceleration_fraction", "jerk_fraction"):
            v = getattr(self, name)
            if not (0 < v <= 1):
                raise ValueError(f"{name} must lie in (0, 1]")
        if not (self.cartesian_speed_cap_mps > 0 and np.isfinite(self.cartesian_speed_cap_mps)):
            raise ValueError("cartesian_speed_cap_mps must be positive and finite")

    def joint_limits(self, limits: PandaLimits = PANDA_LIMITS, scale: float = 1.0):
        """(max velocity, max acceleration, max jerk) arrays used for planning."""
        return (limits.velocity * self.velocity_fraction * scale,
                limits.acceleration * self.acceleration_fraction,
                limits.jerk * self.jerk_fraction)


DEFAULT_PROFILE = HRISpeedProfile()


class JointTrajectory:
    """A planned ruckig trajectory; ``sample(t)`` clamps ``t`` to ``[0, duration]``."""

    def __init__(self, trajectory: Trajectory, max_velocity, max_acceleration, max_jerk,
                 q_target, scale: float):
        self._trajectory = trajectory
        self.max_velocity = np.asarray(max_velocity, float)
        self.max_acceleration = np.asarray(max_acceleration, float)
        self.max_jerk = np.asarray(max_jerk, float)
        self.q_target = np.asarray(q_target, float)
        self.scale = scale

    @property
    def duration(self) -> float:
        return float(self._trajectory.duration)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = min(max(float(t), 0.0), self.duration)
        q, dq, ddq = self._trajectory.at_time(t)
        return np.asarray(q), np.asarray(dq), np.asarray(ddq)

    def sample_many(self, ts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        out = [self.sample(t) for t in ts]
        return tuple(np.array([o[i] for o in out]) for i in range(3))

    def position_extrema(self) -> tuple[np.ndarray, np.ndarray]:
        """Exact per-joint (min, max) position over the whole trajectory.

        Computed from the ruckig profiles' jerk-constant segments (brake pre-phase
        included), because ruckig 0.19.4's ``Trajectory.position_extrema`` misses extrema
        inside constant-acceleration phases (it reports only phase boundaries there).
        """
        lo, hi = np.full(N_JOINTS, np.inf), np.full(N_JOINTS, -np.inf)
        for section in self._trajectory.profiles:
            for i, prof in enumerate(section):
                for p in _segment_positions(prof):
                    lo[i], hi[i] = min(lo[i], p), max(hi[i], p)
        return lo, hi


def _segment_extrema(p0, v0, a0, j, T):
    """Positions at the ends of one constant-jerk segment and where its velocity is 0."""
    taus = [0.0, T]
    if j != 0.0:
        disc = a0 * a0 - 2.0 * j * v0
        if disc >= 0.0:
            r = np.sqrt(disc)
            taus += [(-a0 + r) / j, (-a0 - r) / j]
    elif a0 != 0.0:
        taus.append(-v0 / a0)
    return [p0 + v0 * t + a0 * t * t / 2 + j * t ** 3 / 6 for t in taus if 0.0 <= t <= T]


def _segment_positions(prof):
    out = [prof.p[0], prof.pf]
    brake = prof.brake
    if brake.duration > 0:
        for k in range(len(brake.t)):
            out += _segment_extrema(brake.p[k], brake.v[k], brake.a[k], brake.j[k], brake.t[k])
    for k in range(len(prof.t)):
        out += _segment_extrema(prof.p[k], prof.v[k], prof.a[k], prof.j[k], prof.t[k])
    return out


def _vec(name: str, x) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (N_JOINTS,) or not np.all(np.isfinite(a)):
        raise TrajectoryError(f"{name} must be 7 finite numbers")
    return a


def _calculate(inp: InputParameter, vmax, amax, jmax, q_target, scale,
               limits: PandaLimits) -> JointTrajectory:
    otg = Ruckig(N_JOINTS)
    traj = Trajectory(N_JOINTS)
    try:
        result = otg.calculate(inp, traj)
    except RuntimeError as e:  # ruckig raises on invalid input in some builds
        raise TrajectoryError(f"ruckig failed: {e}") from e
    if result not in (Result.Working, Result.Finished):
        raise TrajectoryError(f"ruckig failed: {result}")
    out = JointTrajectory(traj, vmax, amax, jmax, q_target, scale)
    lo, hi = out.position_extrema()
    if np.any(lo < limits.q_min) or np.any(hi > limits.q_max):
        raise TrajectoryError("trajectory would leave the joint limits")
    return out


def plan_joint_trajectory(q0, dq0, ddq0, q_target, limits: PandaLimits = PANDA_LIMITS,
                          profile: HRISpeedProfile = DEFAULT_PROFILE, scale: float = 1.0,
                          margins: JointMargins = DEFAULT_MARGINS,
                          minimum_duration_s: float | None = None) -> JointTrajectory:
    """Time-synchronised jerk-limited trajectory from (q0, dq0, ddq0) to ``q_target`` at rest,
    taking at least ``minimum_duration_s`` if given (the robot's follower plans the same way).

    ``q_target`` must lie inside the joint margins (clamp it first with
    ``safety.limits.clamp_to_limits``); ``scale`` in (0, 1] multiplies the velocity limits.
    A scale of 0 is a stop: use :func:`plan_stop`. If ``dq0`` is above the (newly scaled)
    velocity limit, ruckig first brakes within the acceleration and jerk limits. A moving
    start whose exact position extrema would leave the hard joint limits is refused
    (plan a protective stop instead). Raises :class:`TrajectoryError`.
    """
    q0, dq0, ddq0 = _vec("q0", q0), _vec("dq0", dq0), _vec("ddq0", ddq0)
    qt = _vec("q_target", q_target)
    if not (np.isfinite(scale) and 0 < scale <= 1):
        raise TrajectoryError("scale must lie in (0, 1]; plan a stop for 0")
    if np.any(qt < margins.lower(limits)) or np.any(qt > margins.upper(limits)):
        raise TrajectoryError("q_target outside the joint-limit margins")
    vmax, amax, jmax = profile.joint_limits(limits, scale)
    inp = InputParameter(N_JOINTS)
    inp.current_position, inp.current_velocity, inp.current_acceleration = q0, dq0, ddq0
    inp.target_position = qt
    inp.target_velocity = np.zeros(N_JOINTS)
    inp.target_acceleration = np.zeros(N_JOINTS)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = vmax, amax, jmax
    if minimum_duration_s is not None:
        inp.minimum_duration = float(minimum_duration_s)
    return _calculate(inp, vmax, amax, jmax, qt, scale, limits)


def plan_stop(q0, dq0, ddq0, limits: PandaLimits = PANDA_LIMITS,
              profile: HRISpeedProfile = DEFAULT_PROFILE,
              protective: bool = False) -> JointTrajectory:
    """Jerk-limited stop to rest wherever the robot comes to rest (velocity interface).

    A smooth halt uses the profile's acceleration and jerk; ``protective=True`` uses the
    full Panda limits, stopping as fast as the robot allows.
    """
    q0, dq0, ddq0 = _vec("q0", q0), _vec("dq0", dq0), _vec("ddq0", ddq0)
    if protective:
        vmax, amax, jmax = limits.velocity, limits.acceleration, limits.jerk
    else:
        vmax, amax, jmax = profile.joint_limits(limits)
    inp = InputParameter(N_JOINTS)
    inp.control_interface = ControlInterface.Velocity
    inp.current_position, inp.current_velocity, inp.current_acceleration = q0, dq0, ddq0
    inp.target_velocity = np.zeros(N_JOINTS)
    inp.target_acceleration = np.zeros(N_JOINTS)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = vmax, amax, jmax
    otg, traj = Ruckig(N_JOINTS), Trajectory(N_JOINTS)
    result = otg.calculate(inp, traj)
    if result not in (Result.Working, Result.Finished):
        raise TrajectoryError(f"ruckig failed: {result}")
    q_end, _, _ = traj.at_time(traj.duration)
    return JointTrajectory(traj, vmax, amax, jmax, q_end, 1.0)


def scale_for_jacobian_norm(max_jacobian_norm: float, limits: PandaLimits = PANDA_LIMITS,
                            profile: HRISpeedProfile = DEFAULT_PROFILE) -> float:
    """Velocity scale that keeps the TCP speed under the cap for any joint motion inside
    the scaled limits: ``|v_tcp| <= ||J_v||_2 ||dq||_2 <= ||J_v|| s ||v_max||``, so
    ``s = min(1, cap / (||J_v|| ||v_max||))``. ``max_jacobian_norm`` is an upper bound of the
    spectral norm of the translational Jacobian over the motion (m/rad). Conservative."""
    if not (np.isfinite(max_jacobian_norm) and max_jacobian_norm >= 0):
        raise ValueError("max_jacobian_norm must be finite and >= 0")
    vmax, _, _ = profile.joint_limits(limits)
    bound = max_jacobian_norm * float(np.linalg.norm(vmax))
    return 1.0 if bound <= profile.cartesian_speed_cap_mps else profile.cartesian_speed_cap_mps / bound


def plan_with_cartesian_cap(q0, dq0, ddq0, q_target,
                            ee_speeds: Callable[[np.ndarray, np.ndarray], np.ndarray],
                            limits: PandaLimits = PANDA_LIMITS,
                            profile: HRISpeedProfile = DEFAULT_PROFILE, scale: float = 1.0,
                            margins: JointMargins = DEFAULT_MARGINS,
                            samples: int = 100, iterations: int = 6,
                            minimum_duration_s: float | None = None) -> JointTrajectory:
    """Plan, measure the peak TCP speed ``ee_speeds(qs, dqs)`` (N samples -> N speeds) at
    ``samples`` points, and lower
    the velocity scale until the peak is under the profile's cap (5 % safety factor per
    retry). Sampling is a check, not a proof; combine with :func:`scale_for_jacobian_norm`
    where a guaranteed bound is needed. Raises :class:`TrajectoryError` if it cannot."""
    cap = profile.cartesian_speed_cap_mps
    s = scale
    for _ in range(iterations):
        traj = plan_joint_trajectory(q0, dq0, ddq0, q_target, limits, profile, s, margins, minimum_duration_s)
        ts = np.linspace(0.0, traj.duration, samples)
        qs, dqs, _ = traj.sample_many(ts)
        peak = float(max(ee_speeds(qs, dqs)))
        if peak <= cap:
            return traj
        s = min(s, s * cap / peak * 0.95)
    raise TrajectoryError("could not keep the TCP speed under the cap")
