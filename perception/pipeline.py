"""The perception step: one camera cloud in, one object track out (docs/architecture.md, "Data flow").

A node wraps ``Perception.step``; lock-step trials and training call it directly.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from perception.cloud import CloudConfig, split_cloud
from perception.tracker import ObjectTracker, TrackerConfig


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    cloud: CloudConfig = CloudConfig()
    tracker: TrackerConfig = TrackerConfig()
    seed: int = 0  # point resampling


@dataclasses.dataclass
class Track:
    """What perception publishes for one camera frame (world frame = robot base)."""

    capture_time: float
    status: str  # init | tracking | predicting | lost
    position: np.ndarray  # (3,) filtered object centroid
    velocity: np.ndarray  # (3,)
    covariance: np.ndarray  # (6, 6) over [position, velocity]
    object_points: np.ndarray  # (n_object_points, 3) float32 of this frame, or (0, 3)
    hand_points: np.ndarray  # (<= max_hand_points, 3) float32
    measured_centroid: np.ndarray | None  # raw centroid of this frame, before filtering

    def predicted_position(self, t: float) -> np.ndarray:
        """Constant-velocity look-ahead to time t (e.g. now plus the pipeline latency)."""
        return self.position + self.velocity * (t - self.capture_time)


class Perception:
    def __init__(self, config: PerceptionConfig = PerceptionConfig()):
        self.config = config
        self.tracker = ObjectTracker(config.tracker)
        self.rng = np.random.default_rng(config.seed)
        self.last: Track | None = None

    def step(self, points: np.ndarray, labels: np.ndarray, capture_time: float) -> Track:
        split = split_cloud(points, labels, self.config.cloud, self.rng)
        state = self.tracker.update(split.object_centroid, capture_time)
        object_points = split.object_points
        if len(object_points) == 0 and self.last is not None and len(self.last.object_points):
            # no view this frame: carry the last points along with the predicted motion
            object_points = (self.last.object_points + (state.position - self.last.position)).astype(np.float32)
        self.last = Track(capture_time, state.status, state.position, state.velocity, state.covariance,
                          object_points, split.hand_points, split.object_centroid)
        return self.last
