"""Peak joint velocity, acceleration and jerk measured from the simulated joints.

Velocities are the simulator's joint velocities at every physics step; acceleration and jerk
are their first and second finite differences over that step, so the figures are what the
arm did (the tracking controller and contacts included), not what was planned. The same meter
fed the joint controller's reference velocity gives the commanded trajectory's figures; the
two differ by the tracking transients (a wrist joint catching up, finger contacts at a grasp).
"""

from __future__ import annotations

import numpy as np

from sim_handover.interface import JointLimits


class JointMeter:
    def __init__(self, dt: float, n_joints: int = 7):
        self.dt = dt
        self.peak_velocity = np.zeros(n_joints)
        self.peak_acceleration = np.zeros(n_joints)
        self.peak_jerk = np.zeros(n_joints)
        self._velocity: np.ndarray | None = None
        self._acceleration: np.ndarray | None = None

    def update(self, velocity: np.ndarray) -> None:
        v = np.asarray(velocity, dtype=float)
        np.maximum(self.peak_velocity, np.abs(v), out=self.peak_velocity)
        if self._velocity is not None:
            a = (v - self._velocity) / self.dt
            np.maximum(self.peak_acceleration, np.abs(a), out=self.peak_acceleration)
            if self._acceleration is not None:
                np.maximum(self.peak_jerk, np.abs(a - self._acceleration) / self.dt, out=self.peak_jerk)
            self._acceleration = a
        self._velocity = v

    def ratios(self, limits: JointLimits, prefix: str = "max_joint") -> dict[str, float]:
        """The largest fraction of the limit any joint reached, for each quantity."""
        return {f"{prefix}_velocity_ratio": float(np.max(self.peak_velocity / limits.velocity)),
                f"{prefix}_acceleration_ratio": float(np.max(self.peak_acceleration / limits.acceleration)),
                f"{prefix}_jerk_ratio": float(np.max(self.peak_jerk / limits.jerk))}
