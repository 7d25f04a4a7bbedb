"""Peak joint velocity, acceleration and jerk measured from the simulated joints.

Velocities are the simulator's joint velocities at every physics step; acceleration and jerk
are their first and second finite differences over that step, so the figures are what the
arm did (the tracking controller and contacts included), not what was planned. The same meter
fed the joint controller's reference velocity gives the commanded trajectory's figures; the
two differ by the tracking transients (a wrist joint catching up, finger contacts at a grasp).

A meter told which steps the robot touched something also keeps the peaks of free motion: the
samples whose differences span no step with a contact (an acceleration spans this step, a jerk
this and the previous one). Contact forces in a rigid-body simulator change within one step (a
finger meeting the held object, the object slipping in the fingers, a link striking the hand),
and the 12 N m wrist motors cannot hold against them; the free-motion figures tell the
controller's own motion apart from those transients.
"""

from __future__ import annotations

import numpy as np

from core.interface import JointLimits


class JointMeter:
    def __init__(self, dt: float, n_joints: int = 7):
        self.dt = dt
        self.peak_velocity = np.zeros(n_joints)
        self.peak_acceleration = np.zeros(n_joints)
        self.peak_jerk = np.zeros(n_joints)
        self.free_peak_velocity = np.zeros(n_joints)
        self.free_peak_acceleration = np.zeros(n_joints)
        self.free_peak_jerk = np.zeros(n_joints)
        self._velocity: np.ndarray | None = None
        self._acceleration: np.ndarray | None = None
        self._contact_before = False  # a contact in the previous step

    def update(self, velocity: np.ndarray, contact: bool = False) -> None:
        """One step's joint velocities; ``contact``: the robot touched something in this step."""
        v = np.asarray(velocity, dtype=float)
        np.maximum(self.peak_velocity, np.abs(v), out=self.peak_velocity)
        if not contact:
            np.maximum(self.free_peak_velocity, np.abs(v), out=self.free_peak_velocity)
        if self._velocity is not None:
            a = (v - self._velocity) / self.dt
            np.maximum(self.peak_acceleration, np.abs(a), out=self.peak_acceleration)
            if not contact:
                np.maximum(self.free_peak_acceleration, np.abs(a), out=self.free_peak_acceleration)
            if self._acceleration is not None:
                jerk = np.abs(a - self._acceleration) / self.dt
                np.maximum(self.peak_jerk, jerk, out=self.peak_jerk)
                if not (contact or self._contact_before):
                    np.maximum(self.free_peak_jerk, jerk, out=self.free_peak_jerk)
            self._acceleration = a
        self._velocity = v
        self._contact_before = contact

    def ratios(self, limits: JointLimits, prefix: str = "max_joint") -> dict[str, float]:
        """The largest fraction of the limit any joint reached, for each quantity."""
        return _ratios(limits, prefix, self.peak_velocity, self.peak_acceleration, self.peak_jerk)

    def free_ratios(self, limits: JointLimits, prefix: str = "max_free_joint") -> dict[str, float]:
        """The same over free motion (no contact in the steps a sample spans)."""
        return _ratios(limits, prefix, self.free_peak_velocity, self.free_peak_acceleration, self.free_peak_jerk)


def _ratios(limits: JointLimits, prefix: str, velocity, acceleration, jerk) -> dict[str, float]:
    return {f"{prefix}_velocity_ratio": float(np.max(velocity / limits.velocity)),
            f"{prefix}_acceleration_ratio": float(np.max(acceleration / limits.acceleration)),
            f"{prefix}_jerk_ratio": float(np.max(jerk / limits.jerk))}
