"""``servo``: the non-learned baseline on perception output.

It never reads the simulator's truth. Each step it runs perception on the new camera
frames, picks a grasp point on the part of the object farthest from the person's hand,
orients the gripper to approach it from the robot's side with the fingers closing across
the object's thinnest direction there, moves through a standoff, and closes when the cage
test holds (enough object points between the fingers, as in the original system).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from core.interface import Action, Observation
from core.transforms import delta_from_pose, invert, limit_delta, make_pose, rotation_angle
from perception.pipeline import PerceptionConfig, Track
from policy.cage import cage_count
from policy.perceive import PerceptionFeed

PALM_FRONT_M = 0.066  # the palm's front face along the approach axis of the hand frame


@dataclasses.dataclass(frozen=True)
class ServoConfig:
    perception: PerceptionConfig = PerceptionConfig()
    grasp_depth_m: float = 0.094  # hand origin to the grasp point along the approach
    standoff_m: float = 0.10
    free_end_fraction: float = 0.35  # grasp among the object points this far from the hand
    approach_tilt_rad: float = 0.6  # approach from the robot's side, tilted down
    max_translation_m: float = 0.05
    final_approach_m: float = 0.015
    palm_clearance_m: float = 0.015
    max_rotation_rad: float = np.deg2rad(30.0)
    align_tolerance_m: float = 0.015
    final_line_slack: float = 2.5  # leave the approach line only past this many tolerances
    cage_points: int = 25  # of 1024: close when this many object points are between the fingers
    cage_points_at_grasp: int = 6  # ... or this many once the hand is at the grasp pose
    at_grasp_m: float = 0.012
    latency_s: float = 0.1  # aim ahead by the time from capture to motion


def grasp_pose(track: Track, T_world_ee: np.ndarray, config: ServoConfig, aim: np.ndarray) -> np.ndarray | None:
    """A heuristic grasp on the free end of the tracked object, in the world frame."""
    points = track.object_points
    if len(points) == 0:
        return None
    centroid = points.mean(axis=0)
    if len(track.hand_points):
        away = centroid - track.hand_points.mean(axis=0)
        away /= max(np.linalg.norm(away), 1e-9)
        along = (points - centroid) @ away
        free = points[along >= np.quantile(along, 1.0 - config.free_end_fraction)]
    else:
        free = points
    target = free.mean(axis=0) + (aim - centroid)  # shift with the object's predicted motion
    # approach from the robot base toward the target, tilted down
    horizontal = np.array([target[0], target[1], 0.0])
    horizontal /= max(np.linalg.norm(horizontal), 1e-9)
    z = np.cos(config.approach_tilt_rad) * horizontal - np.sin(config.approach_tilt_rad) * np.array([0, 0, 1.0])
    # fingers close across the thinnest direction of the free end, perpendicular to the approach
    centred = free - free.mean(axis=0)
    projector = np.eye(3) - np.outer(z, z)
    _, _, vt = np.linalg.svd(centred @ projector, full_matrices=False)
    y = vt[-2] if len(vt) > 2 else vt[-1]  # the smallest in-plane spread (vt[-1] ~ z itself)
    y = projector @ y
    y /= max(np.linalg.norm(y), 1e-9)
    if y @ T_world_ee[:3, 1] < 0:  # the gripper is symmetric: take the nearer of y, -y
        y = -y
    R = np.stack([np.cross(y, z), y, z], axis=1)
    origin = target - z * config.grasp_depth_m
    # never so deep that the palm meets the object's nearest point (objects seen end-on)
    nearest = float((points @ z).min())
    overshoot = origin @ z + PALM_FRONT_M + config.palm_clearance_m - nearest
    if overshoot > 0:
        origin -= z * overshoot
    return make_pose(origin, R)


class ServoPolicy:
    name = "servo"
    needs_camera = True

    def __init__(self, config: ServoConfig = ServoConfig(), close_gate=None):
        self.config = config
        self.feed = PerceptionFeed(config.perception)
        self._on_final_line = False
        # optional grasp-score gate (policy/grasp_gate.ScoreGate): it decides when to close,
        # with the cage test as its fallback; without it the cage test alone closes
        self.close_gate = close_gate
        if close_gate is not None:
            self.name = "servo+gate"

    @property
    def track(self) -> Track | None:
        return self.feed.track

    def observe_track(self, track: Track) -> None:
        self.feed.observe(track)

    def reset(self, seed: int) -> None:
        self.feed.reset(seed)
        self._on_final_line = False
        if self.close_gate is not None:
            self.close_gate.reset(seed)

    def act(self, obs: Observation) -> Action:
        c = self.config
        track = self.feed.update(obs.frames)
        if track is None:
            return Action(np.zeros(6))
        T_ee = obs.T_world_ee
        caged = cage_count(track.object_points, T_ee)
        # while the fingers close the cage test steers as without a gate (nothing to decide)
        gated = self.close_gate is not None and not obs.gripper_closed
        if caged >= c.cage_points and not gated:
            return Action(np.zeros(6), close=True, close_reason="cage")
        aim = track.predicted_position(obs.time_s + c.latency_s)
        grasp = grasp_pose(track, T_ee, c, aim)
        e = None if grasp is None else invert(grasp) @ T_ee
        # at the grasp: a large object spreads its 1024 points thin, so fewer suffice
        at_grasp = e is not None and np.linalg.norm(e[:3, 3]) < c.at_grasp_m and caged >= c.cage_points_at_grasp
        score = None
        if gated:
            cage_reason = "cage" if caged >= c.cage_points else "at_grasp" if at_grasp else None
            decision = self.close_gate.decide(track, T_ee, cage_reason is not None, obs.remaining_steps)
            score = decision.score
            if decision.close:
                reason = cage_reason if decision.reason == "cage" else decision.reason
                return Action(np.zeros(6), close=True, grasp_score=score, close_reason=reason)
        elif at_grasp:
            return Action(np.zeros(6), close=True, close_reason="at_grasp")
        if grasp is None:
            return Action(np.zeros(6), grasp_score=score)
        # hysteresis: once on the approach line, noise in the grasp estimate does not send it back
        slack = c.final_line_slack if self._on_final_line else 1.0
        aligned = (np.linalg.norm(e[:2, 3]) < c.align_tolerance_m * slack and e[2, 3] < 0.01
                   and rotation_angle(e[:3, :3]) < 0.3 * slack)
        self._on_final_line = aligned
        target = grasp if aligned else grasp @ make_pose((0, 0, -c.standoff_m))
        step = c.final_approach_m if aligned else c.max_translation_m
        delta = limit_delta(invert(T_ee) @ target, step, c.max_rotation_rad)
        return Action(delta_from_pose(delta), close=False, T_ee_goal=invert(T_ee) @ grasp, grasp_score=score)
