"""The grasp executive: what happens around the policy's decision to close, for every policy alike.

While approaching, the policy is in charge. Once it asks to close, the executive waits for
the fingers to stop (on the object or on each other), then carries the object to the goal
point; if nothing is between the fingers the gripper reopens, backs off along the approach
axis and the policy tries again (another grasp attempt).

It reads proprioception only (:class:`RobotSnapshot`: time, hand pose, finger width and
speed), so the same step runs in lock-step trials and in the live policy node, where the
snapshot comes from the robot's state message. Grasp attempts and their events are counted
on the robot's side, from the gripper commands it receives.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from core.interface import Action
from core.transforms import limit_delta, make_pose, pose_from_delta

PHASES = ("approach", "closing", "retreat", "reopening")


@dataclasses.dataclass(frozen=True)
class ExecutiveConfig:
    min_close_s: float = 0.3
    max_close_s: float = 1.2
    fingers_still_mps: float = 0.005
    # per-step motion allowed while the fingers close: as fast as the final approach, so that
    # the hand keeps up with a moving object until the person yields (at 1 cm the object of a
    # 0.15 m/s sweep ran out of the closing fingers)
    closing_track_m: float = 0.03
    closing_track_rad: float = 0.08
    empty_grasp_width_m: float = 0.002  # fingers closer than this hold nothing
    back_off_m: float = 0.05
    retreat_speed_mps: float = 0.3


@dataclasses.dataclass(frozen=True)
class PolicyStageConfig:
    """What the policy and its executive need to know of a trial (the trial configuration's
    ``policy_stage()``), so that the live policy node runs without the simulator."""

    executive: ExecutiveConfig = ExecutiveConfig()
    policy_dt_s: float = 0.15  # one policy step
    timeout_s: float = 13.0  # the trial's length: the policy's step budget is its steps
    goal_position_m: tuple[float, float, float] = (0.30, 0.0, 0.55)  # where a held object is carried

    @property
    def horizon_steps(self) -> int:
        return int(np.ceil(self.timeout_s / self.policy_dt_s))


@dataclasses.dataclass(frozen=True)
class RobotSnapshot:
    time_s: float
    T_world_ee: np.ndarray
    finger_width_m: float
    finger_speed_mps: float


@dataclasses.dataclass(frozen=True)
class ArmCommand:
    """Move the hand to ``T_world_ee`` over ``duration_s`` (``None``: no new target, the
    current motion goes on), with the gripper closed or open."""

    T_world_ee: np.ndarray | None
    duration_s: float
    gripper_closed: bool
    T_ee_goal: np.ndarray | None = None  # the policy's predicted grasp, for views and logs
    grasp_score: float | None = None  # the policy's grasp score, if it has one


class GraspExecutive:
    def __init__(self, config: ExecutiveConfig, policy_dt_s: float, goal_position_m):
        self.config, self.dt = config, policy_dt_s
        self.goal_position_m = np.asarray(goal_position_m, dtype=float)  # where the object is carried
        self.phase = "approach"
        self.phase_started = 0.0

    @property
    def gripper_closed(self) -> bool:
        return self.phase in ("closing", "retreat")

    def _set_phase(self, phase: str, t: float) -> None:
        self.phase, self.phase_started = phase, t

    def step(self, robot: RobotSnapshot, act: Callable[[], Action]) -> ArmCommand:
        """One policy step; ``act`` asks the policy, and is called only while it is in charge."""
        c, t, T_ee = self.config, robot.time_s, robot.T_world_ee
        in_phase = t - self.phase_started
        closed = self.phase == "closing" and (
            (in_phase >= c.min_close_s - 1e-9 and robot.finger_speed_mps < c.fingers_still_mps)
            or in_phase >= c.max_close_s - 1e-9)
        if closed and robot.finger_width_m > c.empty_grasp_width_m:
            self._set_phase("retreat", t)
        elif closed or (self.phase == "retreat" and robot.finger_width_m <= c.empty_grasp_width_m):
            # nothing between the fingers (missed, or pulled out while carrying)
            self._set_phase("reopening", t)
            return ArmCommand(T_ee @ make_pose((0, 0, -c.back_off_m)), self.dt * 2, gripper_closed=False)
        if self.phase == "reopening":
            if in_phase < 2 * self.dt - 1e-9:
                return ArmCommand(None, self.dt, gripper_closed=False)
            self._set_phase("approach", t)
        if self.phase == "retreat":
            offset = self.goal_position_m - T_ee[:3, 3]
            step = c.retreat_speed_mps * self.dt
            target = T_ee.copy()
            target[:3, 3] += offset * min(1.0, step / max(np.linalg.norm(offset), 1e-9))
            return ArmCommand(target, self.dt, gripper_closed=True)
        action = act()
        if self.phase == "approach" and action.close:
            self._set_phase("closing", t)
        target = None
        if np.any(action.delta):
            delta = pose_from_delta(action.delta)
            if self.phase == "closing":  # follow the object gently while the fingers close
                delta = limit_delta(delta, c.closing_track_m, c.closing_track_rad)
            target = T_ee @ delta
        return ArmCommand(target, self.dt, gripper_closed=self.gripper_closed, T_ee_goal=action.T_ee_goal,
                          grasp_score=action.grasp_score)
