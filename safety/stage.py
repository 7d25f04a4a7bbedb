"""The safety stage: a policy action and the robot state it answers in, a joint command out.

Every action is validated first (safety/validation.py); a rejected one halts the robot
where it is, with the gripper as it was, and is counted. A valid target is clipped into the
workspace box, turned into joint targets by the injected IK (the Panda's kinematic model;
the stage itself stays pure) and kept inside the joint-limit margins. With a robot model
(:class:`RobotModel`) the stage also

- monitors separation (safety/separation.py, ISO/TS 15066) against the person's hand points:
  the speed is scaled with the distance, a predicted contact or an intrusion below the
  protective distance is a protective stop, except in the final approach to the object (or
  while withdrawing from the hand), which goes on slowed;
- plans the jerk-limited trajectory the robot's joint controller will follow (the same
  ruckig calculation, from the same state, at least the command's duration) and lowers the
  velocity scale until the TCP stays under the HRI profile's Cartesian cap.

The decision carries the fractions of the rated Panda limits the robot's controller may use
(velocity, acceleration, jerk): the controller, not the stage, runs the trajectory online.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Callable, Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from safety.limits import DEFAULT_MARGINS, PANDA_LIMITS, JointMargins, clamp_to_limits
from safety.separation import (
    DEFAULT_SEPARATION,
    SeparationConfig,
    SeparationDecision,
    approach_speed,
    min_distance,
    separation_decision,
)
from safety.trajectory import DEFAULT_PROFILE, HRISpeedProfile, TrajectoryError, plan_with_cartesian_cap
from safety.validation import (
    DEFAULT_BOUNDS,
    ActionBounds,
    ValidationCounters,
    _goal_matrix,
    action_or_hold,
    validate_joint_target,
)
from safety.watchdog import HALT, PROTECTIVE_STOP, WatchdogStatus
from safety.workspace import DEFAULT_WORKSPACE, WorkspaceBox, clip_to_workspace

#: IK: (target hand pose T_world_ee, current joints) -> (joints, position error m, rotation error rad)
IKSolver = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, float, float]]


class RobotModel(Protocol):
    """The arm's geometry as the safety stage needs it (safety/robot_model.py: the Panda's)."""

    def surface_points(self, q: np.ndarray) -> np.ndarray:
        """(N, 3) world points on the arm and gripper at joints q, for separation distances;
        the first is the TCP."""

    def tcp_velocity(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """(3,) linear velocity of the hand (TCP) at joints q moving with dq."""

    def tcp_velocities(self, qs: np.ndarray, dqs: np.ndarray) -> np.ndarray:
        """(N, 3): :meth:`tcp_velocity` at each of N joint positions and velocities."""


@dataclasses.dataclass(frozen=True)
class PersonView:
    """The person's hand as the safety layer sees it: points (world frame) and, if measured,
    its velocity (else ISO 13855's default speeds apply)."""

    hand_points: np.ndarray
    hand_velocity_mps: np.ndarray | None = None


def centroid_velocity(previous: np.ndarray, previous_t: float, points: np.ndarray, t: float) -> np.ndarray | None:
    """The hand's velocity from two sightings (centroids of their points); None when one of
    them has no points or no time passed. The ISO defaults apply where it is None."""
    if len(previous) == 0 or len(points) == 0 or t <= previous_t:
        return None
    return (points.mean(axis=0) - previous.mean(axis=0)) / (t - previous_t)


@dataclasses.dataclass(frozen=True)
class SafetyStageConfig:
    bounds: ActionBounds = DEFAULT_BOUNDS
    max_duration_s: float = 1.0  # a command for longer than this is refused
    hold_duration_s: float = 0.15  # how long a hold takes to settle
    profile: HRISpeedProfile = DEFAULT_PROFILE
    separation: SeparationConfig = DEFAULT_SEPARATION
    margins: JointMargins = DEFAULT_MARGINS
    workspace: WorkspaceBox = DEFAULT_WORKSPACE
    # the policy's grasp goal within this of the hand: the final approach to the object
    final_approach_m: float = 0.25
    # a protective stop brakes with these fractions of the rated acceleration and jerk
    # (below 1: the arm's tracking overshoots its reference by up to ~20 % in acceleration)
    stop_acceleration_fraction: float = 0.6
    stop_jerk_fraction: float = 0.6
    cap_samples: int = 24  # TCP-speed samples per planned trajectory (Cartesian cap check)


@dataclasses.dataclass(frozen=True)
class JointDecision:
    q_target: np.ndarray | None  # None: no new target (the current motion goes on)
    duration_s: float
    gripper_closed: bool
    protective_stop: bool
    reason: str | None = None  # why the action was replaced by a hold or a stop
    halt: bool = False  # brake to rest where the arm gets to (q_target is then where it is now)
    # fractions of the rated joint limits the controller may use
    speed_scale: float = 1.0
    acceleration_scale: float = 1.0
    jerk_scale: float = 1.0
    hand_distance_m: float | None = None  # robot to the nearest hand point; None: no hand seen
    separation_scale: float = 1.0  # the separation monitor's share of speed_scale
    reasons: tuple[str, ...] = ()  # everything that shaped this decision (slow, workspace, ...)


def delta_to_pose(delta: np.ndarray) -> np.ndarray:
    """(dx, dy, dz, rx, ry, rz), Euler xyz with R = Rx Ry Rz (``core.transforms.pose_from_delta``), as a 4x4
    relative pose applied as ``T_new = T_cur @ delta``."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("XYZ", delta[3:]).as_matrix()  # intrinsic XYZ = Rx Ry Rz
    T[:3, 3] = delta[:3]
    return T


def _field(action, name: str, default):
    if isinstance(action, Mapping):
        return action.get(name, default)
    return getattr(action, name, default)


def _goal_distance(action) -> float | None:
    goal = _field(action, "T_ee_goal", None)
    return None if goal is None else float(np.linalg.norm(_goal_matrix(goal)[:3, 3]))


class SafetyStage:
    def __init__(self, ik: IKSolver, config: SafetyStageConfig = SafetyStageConfig(), robot: RobotModel | None = None):
        self.ik, self.config, self.robot = ik, config, robot
        self.counters = ValidationCounters()
        self.gripper_closed = False
        self.ik_rejected = 0
        self.plan_rejected = 0

    def start_trial(self) -> None:
        """A new trial: its robot starts with the gripper open (holds and stops keep it so)."""
        self.gripper_closed = False

    def _tcp_speeds(self, qs: np.ndarray, dqs: np.ndarray) -> np.ndarray:
        return np.array([float(np.linalg.norm(v)) for v in self.robot.tcp_velocities(qs, dqs)])

    def _hold(self, q_now: np.ndarray, reason: str, protective: bool = False, **extra) -> JointDecision:
        c, p = self.config, self.config.profile
        accel, jerk = ((c.stop_acceleration_fraction, c.stop_jerk_fraction) if protective
                       else (p.acceleration_fraction, p.jerk_fraction))
        return JointDecision(np.asarray(q_now, dtype=float), c.hold_duration_s, self.gripper_closed,
                             protective_stop=protective, reason=reason, halt=True, speed_scale=0.0,
                             acceleration_scale=accel, jerk_scale=jerk, **extra)

    def stop(self, q_now: np.ndarray, reason: str = "protective_stop", **extra) -> JointDecision:
        """A protective stop: brake as fast as the stop fractions allow, gripper as it was."""
        return self._hold(q_now, reason, protective=True, **extra)

    def halt(self, q_now: np.ndarray, reason: str, **extra) -> JointDecision:
        """A smooth halt with the HRI profile's deceleration, gripper as it was."""
        return self._hold(q_now, reason, **extra)

    def guard(self, status: WatchdogStatus, q_now: np.ndarray) -> JointDecision | None:
        """The stop a watchdog status asks for (None when every input is fresh)."""
        if status.ok:
            return None
        reason = ",".join(status.reasons)
        if status.state == PROTECTIVE_STOP:
            return self.stop(q_now, reason, reasons=status.reasons)
        assert status.state == HALT
        return self.halt(q_now, reason, reasons=status.reasons)

    def separation(self, q_now: np.ndarray, q_target: np.ndarray | None, person: PersonView | None,
                   dq_now: np.ndarray, duration_s: float, final_approach: bool) -> tuple[SeparationDecision, float | None]:
        """The separation monitor's decision for moving from q_now to q_target (None: staying),
        with the distance it used (the nearer of now and the target)."""
        if self.robot is None or person is None:
            return SeparationDecision(1.0, False, 0.0, None), None
        hand = np.asarray(person.hand_points, dtype=float).reshape(-1, 3)
        d_now = min_distance(self.robot.surface_points(q_now), hand)
        d_target = d_now if q_target is None else min_distance(self.robot.surface_points(q_target), hand)
        d = math.nan if math.isnan(d_now) or math.isnan(d_target) else min(d_now, d_target)
        if math.isinf(d):  # no hand points: nothing to keep clear of
            return SeparationDecision(1.0, False, 0.0, None), None
        v_r = max(0.0, (d_now - d_target) / duration_s) if math.isfinite(d) else 0.0
        if len(hand) and math.isfinite(d):
            tcp_v = self.robot.tcp_velocity(q_now, dq_now)
            tcp = self.robot.surface_points(q_now)[0]
            v_r = max(v_r, approach_speed(tcp, tcp_v, hand.mean(axis=0)))
        v_h = None
        if person.hand_velocity_mps is not None:
            v = np.asarray(person.hand_velocity_mps, dtype=float)
            v_h = float(np.linalg.norm(v)) if np.all(np.isfinite(v)) else None
        withdrawing = q_target is not None and d_target > d_now
        decision = separation_decision(d, v_r, self.config.separation, final_approach or withdrawing, v_h)
        return decision, (None if math.isnan(d) else d)

    def step(self, action, T_world_ee: np.ndarray, q_now: np.ndarray, person: PersonView | None = None,
             state: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> JointDecision:
        """``action``: any form :func:`safety.validation.validate_action` reads (a
        ``PolicyAction`` message with ``move``, ``duration_s``, ``phase`` and ``T_ee_goal``, or a
        mapping). ``state``: (q, dq, ddq) of the trajectory the robot's controller follows
        (default: at rest at ``q_now``), where the planned motion starts."""
        c = self.config
        q_now = np.asarray(q_now, dtype=float)
        duration = _field(action, "duration_s", c.hold_duration_s)
        if not (isinstance(duration, (int, float)) and 0.0 < duration <= c.max_duration_s):
            self.counters.record(False, "out_of_bounds")  # NaN fails the comparison too
            return self.halt(q_now, "out_of_bounds")
        delta, close, reason = action_or_hold(action, self.counters, c.bounds, self.gripper_closed)
        if reason is not None:
            return self.halt(q_now, reason)
        self.gripper_closed = close
        q0, dq0, ddq0 = state if state is not None else (q_now, np.zeros_like(q_now), np.zeros_like(q_now))
        goal = _goal_distance(action)
        final_approach = _field(action, "phase", "approach") in ("approach", "closing") and (
            goal is None or goal <= c.final_approach_m)
        reasons: list[str] = []
        q = None
        if _field(action, "move", True):
            T_target = np.asarray(T_world_ee) @ delta_to_pose(delta)
            inside = clip_to_workspace(T_target[:3, 3], c.workspace)
            if np.any(inside != T_target[:3, 3]):
                T_target[:3, 3] = inside
                reasons.append("workspace")
            q, _, _ = self.ik(T_target, q_now)
            ok, why = validate_joint_target(q, PANDA_LIMITS)
            if not ok:
                self.ik_rejected += 1
                return self.halt(q_now, f"ik_{why}")
            q = clamp_to_limits(q, c.margins)
        sep, distance = self.separation(q_now, q, person, dq0, float(duration),
                                        final_approach)
        if sep.reason is not None:
            reasons.append(sep.reason)
        shared = dict(hand_distance_m=distance, separation_scale=sep.scale, reasons=tuple(reasons))
        if sep.protective_stop:
            return self.stop(q_now, sep.reason, **shared)
        p = c.profile
        scales = dict(speed_scale=p.velocity_fraction * sep.scale, acceleration_scale=p.acceleration_fraction,
                      jerk_scale=p.jerk_fraction)
        if q is None:
            return JointDecision(None, float(duration), close, protective_stop=False, **scales, **shared)
        if self.robot is not None:
            try:
                traj = plan_with_cartesian_cap(q0, dq0, ddq0, q, self._tcp_speeds, PANDA_LIMITS, p,
                                               sep.scale, c.margins, samples=c.cap_samples,
                                               minimum_duration_s=float(duration))
            except TrajectoryError as e:
                self.plan_rejected += 1
                return self.halt(q_now, f"plan: {e}", **shared)
            scales["speed_scale"] = p.velocity_fraction * traj.scale
        return JointDecision(q, float(duration), close, protective_stop=False, **scales, **shared)
