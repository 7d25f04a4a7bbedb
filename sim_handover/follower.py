"""The arm's joint controller: a jerk-limited trajectory re-planned online toward the newest target.

As on a real arm, the controller runs ruckig every control cycle (here every physics step)
from the state of the trajectory it is following (position, velocity, acceleration) toward
the newest commanded target, within the limits that command carries, and never faster than
the command's duration (``minimum_duration``). A halt brakes to rest wherever the arm gets
to (ruckig's velocity interface, target velocity 0). A collision reflex brings the reference
back to where the arm was held, jerk-limited from the reference's own state, so the commanded
trajectory stays within the limits through it. Only single-target planning is used; ruckig's
intermediate waypoints (a cloud service) never are.
"""

from __future__ import annotations

import numpy as np
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig, RuckigError

from core.interface import JointLimits

N_JOINTS = 7
_PLANNED = (Result.Working, Result.Finished)


class JointFollower:
    def __init__(self, q0, dt: float):
        self._otg = Ruckig(N_JOINTS, dt)
        self._out = OutputParameter(N_JOINTS)
        self._input: InputParameter | None = None  # None: at rest, nothing to follow
        self.q = np.asarray(q0, dtype=float).copy()
        self.dq = np.zeros(N_JOINTS)
        self.ddq = np.zeros(N_JOINTS)
        self.failures = 0  # plans ruckig refused (the arm then brakes at its rated limits)
        self.reflexing = False  # a collision reflex's return is under way: commands wait until it is at rest
        self._rated: JointLimits | None = None  # the unscaled limits of the newest command

    def reset(self, q) -> None:
        self.q, self.dq, self.ddq = np.asarray(q, dtype=float).copy(), np.zeros(N_JOINTS), np.zeros(N_JOINTS)
        self._input = None
        self.reflexing = False

    @property
    def moving(self) -> bool:
        return self._input is not None

    def _new_input(self, limits: JointLimits, speed_scale: float, acceleration_scale: float,
                   jerk_scale: float) -> InputParameter:
        self._rated = limits
        inp = InputParameter(N_JOINTS)
        inp.current_position, inp.current_velocity, inp.current_acceleration = self.q, self.dq, self.ddq
        inp.max_velocity = np.asarray(limits.velocity, float) * speed_scale
        inp.max_acceleration = np.asarray(limits.acceleration, float) * acceleration_scale
        inp.max_jerk = np.asarray(limits.jerk, float) * jerk_scale
        inp.target_velocity = np.zeros(N_JOINTS)
        inp.target_acceleration = np.zeros(N_JOINTS)
        return inp

    def move_to(self, q_target, duration_s: float, limits: JointLimits, speed_scale: float = 1.0,
                acceleration_scale: float = 1.0, jerk_scale: float = 1.0) -> None:
        """Follow a new trajectory to ``q_target`` at rest, taking at least ``duration_s``.
        A ``speed_scale`` of 0 (or less) halts instead. Ignored during a reflex's return."""
        if self.reflexing:
            return
        if not speed_scale > 0:
            self.halt(limits, acceleration_scale, jerk_scale)
            return
        inp = self._new_input(limits, speed_scale, acceleration_scale, jerk_scale)
        inp.target_position = np.asarray(q_target, dtype=float)
        inp.minimum_duration = float(duration_s)
        self._input = inp

    def halt(self, limits: JointLimits, acceleration_scale: float = 1.0, jerk_scale: float = 1.0) -> None:
        """Brake to rest within the given fractions of the rated limits (a reflex's return
        already ends at rest)."""
        if not self.moving or self.reflexing:
            return
        inp = self._new_input(limits, 1.0, acceleration_scale, jerk_scale)
        inp.control_interface = ControlInterface.Velocity
        self._input = inp

    def reflex(self, q) -> None:
        """Collision reflex: something holds the arm back at ``q`` (its tracking error grew too
        large). The reference returns there and comes to rest, planned from its own position,
        velocity and acceleration within the rated limits (the fastest lawful stop, as the
        Panda's reflex brakes): the stored-up error is let go gradually rather than released at
        once, and the command stays jerk-limited (a jump to the measured state would be a step
        the Panda itself rejects)."""
        if self._input is None or self.reflexing:
            return
        inp = self._new_input(self._rated, 1.0, 1.0, 1.0)
        inp.target_position = np.asarray(q, dtype=float).copy()
        self._input = inp
        self.reflexing = True

    def _update(self) -> Result:
        try:
            return self._otg.update(self._input, self._out)
        except RuckigError:  # some inputs make ruckig raise instead of returning an error code
            return Result.Error

    def step(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance one control cycle; the reference (q, dq, ddq) to track."""
        if self._input is None:
            return self.q, self.dq, self.ddq
        result = self._update()
        if result not in _PLANNED:
            # a refused plan must not leave the arm running on: brake at the limits it had;
            # if ruckig refuses that too (it can, from a high acceleration), brake from zero
            # acceleration (a step in the reference's acceleration, not a runaway)
            self.failures += 1
            if self._input.control_interface != ControlInterface.Velocity:
                self._input.control_interface = ControlInterface.Velocity
                result = self._update()
            if result not in _PLANNED:
                self.ddq = np.zeros(N_JOINTS)
                self._input.current_acceleration = self.ddq
                result = self._update()
            if result not in _PLANNED:
                self._input, self.dq, self.ddq = None, np.zeros(N_JOINTS), np.zeros(N_JOINTS)
                self.reflexing = False
                return self.q, self.dq, self.ddq
        self._out.pass_to_input(self._input)
        self.q = np.array(self._out.new_position)
        self.dq = np.array(self._out.new_velocity)
        self.ddq = np.array(self._out.new_acceleration)
        if result == Result.Finished:
            self.dq, self.ddq = np.zeros(N_JOINTS), np.zeros(N_JOINTS)  # at rest (target, or braked)
            self._input = None
            self.reflexing = False
        return self.q, self.dq, self.ddq
