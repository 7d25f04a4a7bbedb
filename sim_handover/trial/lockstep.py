"""The live pipeline's safety stage inside lock-step trials.

``handover trials --mode lockstep`` runs the simulator, the policy with its executive and
the safety stage in one process; the stage is the very :class:`safety.stage.SafetyStage` the
safety node runs, fed the same action fields the node receives, with the world's kinematic
model (sim_handover/kinematics.py; the node has the same chain in numpy,
core/panda_kinematics.py) for IK and geometry.

The separation monitor's hand points come from where the live safety node gets them: the
perception of the camera frames (perception/pipeline.py on each frame of the step, timed by
its capture, as the perception node's ``perception/track``). A trial without a camera (the
privileged expert needs none) gets an ideal perception instead: points sampled on the
surface of the simulated hand, where it is now. The stage's perception
watchdog (safety/watchdog.py) checks that track's age on the simulation clock.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from core.camera import frame_to_points
from core.interface import JointCommand, JointLimits
from core.transforms import delta_from_pose, invert
from perception.pipeline import Perception
from policy.executive import ArmCommand
from safety.robot_model import PANDA_JOINT_LIMITS, PandaRobotModel
from safety.stage import JointDecision, PersonView, SafetyStage, SafetyStageConfig, centroid_velocity
from safety.watchdog import PROTECTIVE_STOP, InputSpec, Watchdog, WatchdogConfig
from sim_handover.shapes import body_mesh

HAND_SURFACE_POINTS = 400


@dataclasses.dataclass(frozen=True)
class HandSighting:
    """One view of the person's hand: world points, velocity (None: not measured), capture time."""

    points: np.ndarray
    velocity_mps: np.ndarray | None
    capture_time_s: float


#: (runner) -> the newest hand sighting, or None when there has been none
HandSource = Callable[[object], HandSighting | None]


class CameraOrTrueHand:
    """With the camera on: the hand points perception makes of each camera frame (a perception
    of the stage's own, as the perception node's track live), with the hand's velocity from
    their centroid; without a camera: the simulated hand's surface, an ideal perception."""

    def __init__(self):
        self.perception = Perception()
        self._points_in_hand: np.ndarray | None = None
        self._last: HandSighting | None = None

    def _sighting(self, points: np.ndarray, t: float) -> HandSighting:
        velocity = None if self._last is None else centroid_velocity(self._last.points, self._last.capture_time_s,
                                                                       points, t)
        self._last = HandSighting(points, velocity, t)
        return self._last

    def __call__(self, runner) -> HandSighting | None:
        if runner.camera is not None:
            for frame in runner.step_frames:
                points, labels = frame_to_points(frame)
                track = self.perception.step(points, labels, frame.capture_time)
                self._sighting(np.asarray(track.hand_points, float), float(frame.capture_time))
            return self._last
        w = runner.world
        if self._points_in_hand is None:
            self._points_in_hand, _ = body_mesh(w.hand_parts).sample_surface(HAND_SURFACE_POINTS,
                                                                              np.random.default_rng(0))
        T = w.T_world_hand()
        return self._sighting(self._points_in_hand @ T[:3, :3].T + T[:3, 3], w.time)


def joint_command(decision: JointDecision, limits: JointLimits = PANDA_JOINT_LIMITS) -> JointCommand:
    return JointCommand(decision.q_target, decision.duration_s, decision.gripper_closed, decision.protective_stop,
                        halt=decision.halt, limits=limits, speed_scale=decision.speed_scale,
                        acceleration_scale=decision.acceleration_scale, jerk_scale=decision.jerk_scale)


class LockstepSafety:
    """``to_joints`` of a :class:`sim_handover.trial.runner.TrialRunner`; one per trial."""

    def __init__(self, config: SafetyStageConfig = SafetyStageConfig(), hand_source: HandSource | None = None,
                 perception_deadline_s: float = 0.15):
        self.config = config
        self.hand_source = hand_source or CameraOrTrueHand()
        self.watchdog = Watchdog(WatchdogConfig(inputs={"perception": InputSpec(perception_deadline_s, PROTECTIVE_STOP)}))
        self.stage: SafetyStage | None = None
        self.decisions: list[tuple[float, JointDecision]] = []  # (sim time, decision), for tests and benches

    def action(self, command: ArmCommand, T_world_ee: np.ndarray, phase: str) -> dict:
        """The policy action message's fields, as the safety node would receive them."""
        move = command.T_world_ee is not None
        return {"delta_pose": delta_from_pose(invert(T_world_ee) @ command.T_world_ee) if move else np.zeros(6),
                "close": command.gripper_closed, "duration_s": command.duration_s, "move": move, "phase": phase,
                **({"T_ee_goal": command.T_ee_goal} if command.T_ee_goal is not None else {})}

    def __call__(self, command: ArmCommand, runner) -> JointCommand:
        world = runner.world
        if self.stage is None:
            self.stage = SafetyStage(world.kinematics.solve_ik, self.config, PandaRobotModel(world.kinematics))
        T_world_ee, q_now = world.T_world_ee(), world.joint_positions()
        sighting = self.hand_source(runner)
        person = None
        if sighting is not None:
            self.watchdog.feed("perception", sighting.capture_time_s)
            person = PersonView(sighting.points, sighting.velocity_mps)
        f = world.follower
        decision = self.stage.guard(self.watchdog.check(world.time), q_now)
        if decision is None:
            decision = self.stage.step(self.action(command, T_world_ee, runner.phase), T_world_ee, q_now, person,
                                       (f.q, f.dq, f.ddq) if f.moving else None)
        self.decisions.append((world.time, decision))
        return joint_command(decision)
