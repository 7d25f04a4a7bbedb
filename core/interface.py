"""What a policy sees and returns each policy step of a trial.

Policies live in other packages (``policy/``, ``app/``) and implement ``Policy``; the
simulator calls them in lock-step. Only the privileged expert may read ``privileged``.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Protocol

import numpy as np

from core.camera import Frame


@dataclasses.dataclass
class PrivilegedState:
    """Simulator truth, for the expert planner and for training labels only."""

    T_world_obj: np.ndarray
    # (3,) m/s: the person's mean velocity over the coming policy step along their path (how
    # far the hand carries the object in it, sudden starts and jumps included), after they
    # let go the object's own
    object_velocity: np.ndarray
    grasps_obj: np.ndarray  # (N, 4, 4) feasible grasps in the object frame (hand-proxy filtered)
    reachable: Callable[[np.ndarray], bool]  # IK check of a world hand pose


@dataclasses.dataclass
class Observation:
    time_s: float  # since the start of robot motion
    step: int
    remaining_steps: int
    T_world_ee: np.ndarray
    joint_positions: np.ndarray
    finger_width_m: float
    gripper_closed: bool
    frames: list[Frame]  # camera frames captured since the previous step (empty without camera)
    privileged: PrivilegedState


@dataclasses.dataclass
class Action:
    delta: np.ndarray  # (6,) [dx, dy, dz, rx, ry, rz] in the hand frame, T_new = T_cur @ delta
    close: bool = False
    T_ee_goal: np.ndarray | None = None  # predicted grasp relative to the current hand
    grasp_score: float | None = None  # the grasp evaluator's success probability here (gated policies)
    # why it closes (with close=True): "cage" (object points between the fingers), "at_goal"
    # (at the predicted grasp), "at_grasp" (the expert at its grasp), "score" (the grasp-score
    # gate), "budget" (the step budget ran out)
    close_reason: str | None = None


@dataclasses.dataclass(frozen=True)
class JointLimits:
    """The arm's rated joint limits (rad/s, rad/s^2, rad/s^3; 7 each), as its controller knows them."""

    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray


@dataclasses.dataclass(frozen=True)
class JointCommand:
    """What the robot executes: move to ``q_target`` (rad, 7) over ``duration_s`` (``None``:
    keep the current motion), gripper closed or open.

    With ``limits`` the joint controller follows a jerk-limited trajectory (ruckig, re-planned
    toward the newest target) within ``speed_scale``, ``acceleration_scale`` and
    ``jerk_scale`` times the rated limits, never faster than ``duration_s``; ``halt`` (or a
    protective stop) brakes to rest wherever the arm gets to. Without ``limits`` (a bare
    world, no safety layer) it interpolates linearly over ``duration_s``."""

    q_target: np.ndarray | None
    duration_s: float
    gripper_closed: bool
    protective_stop: bool = False  # the safety layer stops the arm (recorded in the trial)
    halt: bool = False  # brake smoothly to rest (no target)
    limits: JointLimits | None = None
    speed_scale: float = 1.0
    acceleration_scale: float = 1.0
    jerk_scale: float = 1.0


class Policy(Protocol):
    name: str
    needs_camera: bool

    def reset(self, seed: int) -> None: ...

    def act(self, obs: Observation) -> Action: ...
