"""Perception inside a policy: run the perception step on each new camera frame of an
observation and keep the latest object track (what the servo and the learned policy act on).

In lock-step trials the policy perceives its own frames; in the live pipeline the perception
node does, and the policy node hands its tracks in through ``observe``."""

from __future__ import annotations

import dataclasses

from perception.pipeline import Perception, PerceptionConfig, Track
from sim_handover.camera import frame_to_points


class PerceptionFeed:
    def __init__(self, config: PerceptionConfig = PerceptionConfig()):
        self.config = config
        self.perception = Perception(config)
        self.track: Track | None = None

    def reset(self, seed: int) -> None:
        self.perception = Perception(dataclasses.replace(self.config, seed=seed))
        self.track = None

    def observe(self, track: Track) -> None:
        """A track from outside (the live perception node) in place of the policy's own
        perception; the next ``update([])`` acts on it."""
        self.track = track

    def update(self, frames) -> Track | None:
        """The track after the frames; None while there is nothing to act on (no track yet,
        still initialising, lost, or no object points)."""
        for frame in frames:
            points, labels = frame_to_points(frame)
            self.track = self.perception.step(points, labels, frame.capture_time)
        track = self.track
        if track is None or track.status in ("init", "lost") or len(track.object_points) == 0:
            return None
        return track
