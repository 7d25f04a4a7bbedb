"""Privileged expert planner: knows the object pose, re-plans every policy step.

From any hand pose it picks the nearest reachable grasp of the object's grasp set (by the
point-matching distance of the gripper keypoints, with hysteresis so it does not flicker
between near-equal grasps; a moving object's grasps cost more the faster the object moves
across their approach line, since an object that comes along the approach comes into the
fingers and one that comes across it runs into the palm), approaches along the grasp's
approach line from a standoff behind it, and moves within the per-step action bounds. Each
step yields the delta-pose action and the grasp goal relative to the current hand: the labels
for BC, DAgger and the goal heads.

The approach is a smooth function of the hand's pose relative to the grasp: it aims at a point
on the approach line as far behind the grasp as the hand is off that line (the full standoff
beyond ``approach_blend`` alignment tolerances, the grasp itself within ``on_line``), and
slows from the full step to ``final_approach_m`` inside the standoff. A learner imitates a
smooth expert; a mode switch (standoff first, then the line) would give nearby states
contradictory labels exactly where the learner has to be precise.

On a moving object each step is two motions: following the object (its predicted displacement
over the step, from the person's path: the privileged state's velocity is the path's mean over
the coming step, so a sudden start or jump is foreseen, uncapped but for the action bound) and the
capped approach relative to the object, from where following puts the hand. Capping the hand's
absolute motion instead, the hand closed in on an object moving 3-4 cm per step by only the
remainder of the 3 cm final-approach cap, and fell behind. Both parts are continuous in the
hand's pose and the object's velocity. The expert closes on the approach line from slightly
behind the grasp (``close_ahead_m``, plus how far the object comes against the approach in a
step): the fingers need longer than the hand for the last millimetres, and a step spent
waiting at the grasp is one in which a moving object runs into the palm (a push makes the
person let go of an object the fingers do not hold).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from core.interface import Action, Observation
from core.transforms import delta_from_pose, invert, limit_delta, make_pose, point_matching_distances, rotation_angle
from sim_handover.grasps import with_finger_swaps


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    standoff_m: float = 0.08
    max_translation_m: float = 0.06  # per step and axis: GA-DDPG's action bound
    max_rotation_rad: float = np.deg2rad(30.0)
    final_approach_m: float = 0.03  # per-step cap inside the standoff, gentle near the hand
    align_tolerance_m: float = 0.012  # off the approach line by this (or this angle): one tolerance
    align_tolerance_rad: float = np.deg2rad(12.0)
    on_line: float = 0.5  # within this many tolerances: aim at the grasp itself
    approach_blend: float = 2.5  # beyond this many: aim at the full standoff; in between, blend
    close_tolerance_m: float = 0.004  # handles and rims leave little room
    close_tolerance_rad: float = np.deg2rad(6.0)
    # on the line (within the close tolerances), close already this far behind the grasp: the
    # fingers take longer to reach the object than the hand takes for the last millimetres (the
    # executive follows the grasp while they close), and a step spent waiting at the grasp is
    # a step in which a moving object can run into the palm
    close_ahead_m: float = 0.008
    switch_ratio: float = 0.75  # switch grasps only when the new one is this much nearer
    # metres of choice cost per metre the object moves across a grasp's approach line in a step
    across_motion_weight: float = 1.0
    min_approach_dot_x: float = -0.1  # never approach pointing back at the robot
    max_approach_dot_z: float = 0.5  # nor steeply from below
    policy_dt_s: float = 0.15
    reach_checks: int = 20  # IK checks per step, nearest grasps first


class ExpertPlanner:
    name = "expert"
    needs_camera = False

    def __init__(self, config: ExpertConfig = ExpertConfig()):
        self.config = config
        self._goal_obj: np.ndarray | None = None  # current grasp in the object frame

    def reset(self, seed: int) -> None:
        self._goal_obj = None

    def _candidates(self, T_world_obj: np.ndarray, grasps_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        grasps_obj = with_finger_swaps(grasps_obj)
        world = T_world_obj @ grasps_obj
        z = world[:, :3, 2]
        ok = (z[:, 0] > self.config.min_approach_dot_x) & (z[:, 2] < self.config.max_approach_dot_z)
        return grasps_obj[ok], world[ok]

    def _reachable(self, grasp_world: np.ndarray, reachable) -> bool:
        """The grasp and its standoff pose both have IK solutions."""
        return reachable(grasp_world) and reachable(grasp_world @ make_pose((0, 0, -self.config.standoff_m)))

    def _cost(self, T_world_ee, grasps_world, object_velocity) -> np.ndarray:
        """How far each grasp is from the hand (point matching), plus how far the object moves
        across its approach line in a step: a moving object is best met along its motion."""
        v = np.asarray(object_velocity, dtype=float)
        z = grasps_world[:, :3, 2]
        across = v[None, :] - (z @ v)[:, None] * z
        return (point_matching_distances(T_world_ee, grasps_world)
                + self.config.across_motion_weight * np.linalg.norm(across, axis=1) * self.config.policy_dt_s)

    def choose_grasp(self, T_world_ee, T_world_obj, grasps_obj, reachable, object_velocity=np.zeros(3)) -> np.ndarray | None:
        """World grasp pose to aim for, or None when no grasp is reachable."""
        cand_obj, cand_world = self._candidates(T_world_obj, grasps_obj)
        if len(cand_obj) == 0:
            return None
        dist = self._cost(T_world_ee, cand_world, object_velocity)
        order = np.argsort(dist)
        if self._goal_obj is not None:
            current_world = T_world_obj @ self._goal_obj
            d_current = self._cost(T_world_ee, current_world[None], object_velocity)[0]
            if d_current * self.config.switch_ratio <= dist[order[0]] and self._reachable(current_world, reachable):
                return current_world
        for i in order[: self.config.reach_checks]:
            if self._reachable(cand_world[i], reachable):
                self._goal_obj = cand_obj[i]
                return cand_world[i]
        # nothing verifiably reachable from here: head for the nearest; IK is re-tried next step
        self._goal_obj = cand_obj[order[0]]
        return cand_world[order[0]]

    def _object_after_step(self, T_world_obj: np.ndarray, object_velocity) -> np.ndarray:
        """Where the object will be when this step's motion ends: where the expert aims."""
        T_obj_next = T_world_obj.copy()
        T_obj_next[:3, 3] += np.asarray(object_velocity) * self.config.policy_dt_s
        return T_obj_next

    def nearest_grasps(self, obs: Observation, k: int) -> np.ndarray:
        """World poses ``(<= k, 4, 4)`` of the candidate grasps nearest the hand (point matching),
        the set ``choose_grasp`` picks from (reachability unchecked), nearest first."""
        s = obs.privileged
        _, cand_world = self._candidates(self._object_after_step(s.T_world_obj, s.object_velocity), s.grasps_obj)
        return cand_world[np.argsort(point_matching_distances(obs.T_world_ee, cand_world))[:k]]

    def plan(self, T_world_ee, T_world_obj, object_velocity, grasps_obj, reachable, remaining_steps: int) -> Action:
        c = self.config
        T_obj_next = self._object_after_step(T_world_obj, object_velocity)
        grasp = self.choose_grasp(T_world_ee, T_obj_next, grasps_obj, reachable, object_velocity)
        if grasp is None:
            return Action(np.zeros(6), close=False, T_ee_goal=None)
        T_ee_goal = invert(T_world_ee) @ grasp
        # follow the object: the hand carried along by the object's displacement over the step;
        # the approach (and its caps) is relative to the object, from there
        carried = T_world_ee.copy()
        carried[:3, 3] += T_obj_next[:3, 3] - T_world_obj[:3, 3]
        e = invert(grasp) @ carried  # the hand in the grasp frame, relative to the moving object
        distance = np.linalg.norm(e[:3, 3])
        rot = rotation_angle(e[:3, :3])
        behind = -e[2, 3]  # how far the hand is behind the grasp along its approach
        # an object moving against the approach comes into the fingers by itself
        coming = max(0.0, -float(np.asarray(object_velocity) @ grasp[:3, 2])) * c.policy_dt_s
        if (np.linalg.norm(e[:2, 3]) < c.close_tolerance_m and rot < c.close_tolerance_rad
                and -c.close_tolerance_m < behind < max(c.close_ahead_m + coming, c.close_tolerance_m)):
            # on the line and (nearly) there: close, and let the hand finish its last millimetres
            # while the fingers close
            final = limit_delta(invert(T_world_ee) @ grasp, c.max_translation_m, c.max_rotation_rad)
            return Action(delta_from_pose(final), close=True, T_ee_goal=T_ee_goal, close_reason="at_grasp")
        off_line = max(np.linalg.norm(e[:2, 3]) / c.align_tolerance_m, rot / c.align_tolerance_rad)
        back = c.standoff_m * np.clip((off_line - c.on_line) / (c.approach_blend - c.on_line), 0.0, 1.0)
        inside = np.clip((distance - c.standoff_m) / c.standoff_m, 0.0, 1.0)  # 0 within the standoff
        step = c.final_approach_m + inside * (c.max_translation_m - c.final_approach_m)
        standoff = grasp @ make_pose((0, 0, -c.standoff_m))
        to_standoff = np.linalg.norm(invert(carried)[:3, :3] @ (standoff[:3, 3] - carried[:3, 3]))
        steps_via_standoff = np.ceil(to_standoff / c.max_translation_m) + np.ceil(c.standoff_m / c.final_approach_m)
        if remaining_steps < steps_via_standoff:  # no time for the approach line: straight for the grasp
            back, step = 0.0, c.max_translation_m
        approach = limit_delta(invert(carried) @ grasp @ make_pose((0, 0, -back)), step, c.max_rotation_rad)
        delta = limit_delta(invert(T_world_ee) @ carried @ approach, c.max_translation_m, c.max_rotation_rad)
        return Action(delta_from_pose(delta), close=False, T_ee_goal=T_ee_goal)

    def act(self, obs: Observation) -> Action:
        s = obs.privileged
        return self.plan(obs.T_world_ee, s.T_world_obj, s.object_velocity, s.grasps_obj, s.reachable,
                         obs.remaining_steps)
