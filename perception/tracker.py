"""Kalman tracking of the held object's position (filterpy).

Constant-velocity model on the centroid of the object's points. Measurements that fall
outside the Mahalanobis gate are rejected as outliers; without measurements the filter keeps
predicting with growing covariance, and after ``lost_after_s`` the track is lost and the next
measurement starts it afresh. ``predict_at`` looks ahead (by the pipeline latency) without
changing the filter, so the robot aims where the object will be.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

STATUSES = ("init", "tracking", "predicting", "lost")
CHI2_3DOF_999 = 16.27  # 99.9% quantile of chi-square with 3 degrees of freedom


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    measurement_std_m: float = 0.004  # centroid noise of a noisy 1k-point view
    acceleration_std_mps2: float = 0.8  # a hand handing over moves smoothly (min-jerk sweeps peak ~0.3 m/s^2)
    initial_velocity_std_mps: float = 0.5
    gate_chi2: float = CHI2_3DOF_999
    lost_after_s: float = 0.5


@dataclasses.dataclass
class TrackState:
    status: str
    time: float
    position: np.ndarray  # (3,)
    velocity: np.ndarray  # (3,)
    covariance: np.ndarray  # (6, 6) over [position, velocity]


class ObjectTracker:
    def __init__(self, config: TrackerConfig = TrackerConfig()):
        self.config = config
        self.kf: KalmanFilter | None = None
        self.time: float | None = None
        self.last_measurement_time: float | None = None
        self.rejected = 0  # measurements outside the gate

    def _start(self, z: np.ndarray, t: float) -> None:
        c = self.config
        kf = KalmanFilter(dim_x=6, dim_z=3)
        kf.x = np.concatenate([z, np.zeros(3)])
        kf.P = np.diag([c.measurement_std_m**2] * 3 + [c.initial_velocity_std_mps**2] * 3)
        kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        kf.R = np.eye(3) * c.measurement_std_m**2
        self.kf, self.time, self.last_measurement_time = kf, t, t

    def _propagate(self, t: float) -> None:
        dt = t - self.time
        if dt <= 0:
            return
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt
        # state order [x, y, z, vx, vy, vz]: blocks by derivative, not by axis
        Q = Q_discrete_white_noise(dim=2, dt=dt, var=self.config.acceleration_std_mps2**2, block_size=3,
                                   order_by_dim=False)
        self.kf.predict(F=F, Q=Q)
        self.time = t

    def update(self, measurement: np.ndarray | None, t: float) -> TrackState:
        """Advance to time t and fuse the measurement (the object centroid), if any."""
        if self.kf is None or self.status_at(t) == "lost":
            if measurement is None:
                return self.state(t)
            self._start(np.asarray(measurement, float), t)
            return self.state(t, "tracking")
        self._propagate(t)
        if measurement is None:
            return self.state(t)
        z = np.asarray(measurement, float)
        S = self.kf.H @ self.kf.P @ self.kf.H.T + self.kf.R
        innovation = z - self.kf.H @ self.kf.x
        if innovation @ np.linalg.solve(S, innovation) > self.config.gate_chi2:
            self.rejected += 1
            return self.state(t)
        self.kf.update(z)
        self.last_measurement_time = t
        return self.state(t, "tracking")

    def status_at(self, t: float) -> str:
        if self.kf is None:
            return "init"
        return "lost" if t - self.last_measurement_time > self.config.lost_after_s else "predicting"

    def state(self, t: float, status: str | None = None) -> TrackState:
        if self.kf is None:
            return TrackState("init", t, np.full(3, np.nan), np.zeros(3), np.full((6, 6), np.nan))
        return TrackState(status or self.status_at(t), self.time, self.kf.x[:3].copy(), self.kf.x[3:].copy(),
                          self.kf.P.copy())

    def predict_at(self, t: float) -> np.ndarray:
        """Where the object will be at time t (constant velocity), without touching the filter."""
        if self.kf is None:
            return np.full(3, np.nan)
        return self.kf.x[:3] + self.kf.x[3:] * (t - self.time)
