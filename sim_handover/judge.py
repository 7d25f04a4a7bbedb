"""Outcome judge from simulator contacts and poses (HandoverSim's rules). It reads only the
world's ``ContactState``: never the policy's state or belief."""

from __future__ import annotations

import dataclasses

import numpy as np

from sim_handover.world import ContactState


@dataclasses.dataclass(frozen=True)
class JudgeConfig:
    goal_position_m: tuple[float, float, float] = (0.30, 0.0, 0.55)  # near the robot, away from the person
    goal_radius_m: float = 0.15
    success_hold_s: float = 0.1
    timeout_s: float = 13.0
    table_top_z_m: float = 0.0


class OutcomeJudge:
    def __init__(self, config: JudgeConfig, dt: float):
        self.config, self.dt = config, dt
        self.failures: list[str] = []  # in the order they first happened
        self.failure_times: dict[str, float] = {}
        self.success_time: float | None = None
        self.done = False
        self._at_goal_s = 0.0

    def _flag(self, name: str, t: float) -> None:
        if name not in self.failure_times:
            self.failures.append(name)
            self.failure_times[name] = t

    def update(self, c: ContactState) -> None:
        if self.done:
            return
        cfg = self.config
        if c.robot_hand_contact:
            self._flag("hand_contact", c.time)
        held = all(c.finger_contacts)
        if c.released and not held and (c.object_table_contact or c.object_position[2] < cfg.table_top_z_m):
            self._flag("drop", c.time)
            self.done = True
            return
        if c.robot_hand_contact:  # HandoverSim ends an episode at its first failure
            self.done = True
            return
        at_goal = np.linalg.norm(c.ee_position - np.asarray(cfg.goal_position_m)) < cfg.goal_radius_m
        if c.released and held and at_goal:
            self._at_goal_s += self.dt
            if self._at_goal_s >= cfg.success_hold_s - 1e-9:
                self.success_time = c.time
                self.done = True
                return
        else:
            self._at_goal_s = 0.0
        if c.time >= cfg.timeout_s - 1e-9:
            self._flag("timeout", c.time)
            self.done = True

    @property
    def outcome(self) -> str:
        """The first thing that happened: a failure before success wins."""
        if self.failures:
            return self.failures[0]
        return "success" if self.success_time is not None else "timeout"
