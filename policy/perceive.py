"""Perception inside a policy: run the perception step on each new camera frame of an
observation and keep the latest object track (what the servo and the learned policy act on).

In lock-step trials the policy perceives its own frames; in the live pipeline the perception
node does, and the policy node hands its tracks in through ``observe``. Either way the feed
keeps the latest ``history_frames`` tracks it could act on, for a policy that aggregates their
points (``FeatureConfig.aggregate_frames``)."""

from __future__ import annotations

import dataclasses
from collections import deque

from core.camera import frame_to_points
from perception.pipeline import Perception, PerceptionConfig, Track


class PerceptionFeed:
    def __init__(self, config: PerceptionConfig = PerceptionConfig(), history_frames: int = 1):
        self.config = config
        self.perception = Perception(config)
        self.track: Track | None = None
        self.history: deque[Track] = deque(maxlen=history_frames)  # actable tracks, oldest first

    def reset(self, seed: int) -> None:
        self.perception = Perception(dataclasses.replace(self.config, seed=seed))
        self.track = None
        self.history.clear()

    def _see(self, track: Track) -> None:
        self.track = track
        if _actable(track):
            self.history.append(track)

    def observe(self, track: Track) -> None:
        """A track from outside (the live perception node) in place of the policy's own
        perception; the next ``update([])`` acts on it."""
        self._see(track)

    def update(self, frames) -> Track | None:
        """The track after the frames; None while there is nothing to act on (no track yet,
        still initialising, lost, or no object points)."""
        for frame in frames:
            points, labels = frame_to_points(frame)
            self._see(self.perception.step(points, labels, frame.capture_time))
        return self.track if self.track is not None and _actable(self.track) else None


def _actable(track: Track) -> bool:
    return track.status not in ("init", "lost") and len(track.object_points) > 0
