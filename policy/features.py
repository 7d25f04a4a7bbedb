"""The policy's input, one function for training and inference (the GA-DDPG paper's state, Sec. 3.2).

Object points from the perception track (world frame) are expressed in the current hand
frame, exactly ``n_object_points`` of them, from the latest frame or aggregated over the last
few (``aggregate_frames``); optionally ``hand_points`` points of the person's
hand follow, marked by a label channel (object 0, hand 1). The remaining step budget of the
attempt enters as ``remaining / horizon_steps`` in [0, 1].
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from core.transforms import invert, transform_points
from perception.cloud import resample
from perception.pipeline import Track


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    n_object_points: int = 1024
    hand_points: int = 0  # 0: object points only; else this many hand points with a label channel
    horizon_steps: int = 30  # the step budget of one grasp attempt (the paper's T)
    # the points moved by the track's velocity times this (s): the object where it will be when
    # the step's motion ends, where the expert aims (sim_handover/expert.py), which one frame of
    # points does not show; 0: the points as seen
    lead_s: float = 0.0
    # the object points of the track's last this many frames, each moved by the track's motion
    # since (the paper's aggregated point cloud, for a camera that stays put while the person
    # moves the object): one frame of a thin object on the far side of the camera holds a
    # handful of points (a pen on the left about 6, on the right about 46); 1: the latest frame
    aggregate_frames: int = 1

    def __post_init__(self):
        if (self.n_object_points < 1 or self.hand_points < 0 or self.horizon_steps < 1 or not self.lead_s >= 0
                or self.aggregate_frames < 1):
            raise ValueError("features: n_object_points, horizon_steps and aggregate_frames must be >= 1, "
                             f"hand_points and lead_s >= 0; got {self}")

    @property
    def n_points(self) -> int:
        return self.n_object_points + self.hand_points

    @property
    def point_channels(self) -> int:
        """Per-point channels the networks get: the hand label, when hand points are in."""
        return 1 if self.hand_points else 0


@dataclasses.dataclass(frozen=True)
class PolicyInput:
    points: np.ndarray  # (n_points, 3) float32, hand frame
    labels: np.ndarray  # (n_points,) uint8: 0 object, 1 hand
    remaining: float  # remaining / horizon_steps, in [0, 1]


def policy_input(object_points_world: np.ndarray, T_world_ee: np.ndarray, remaining_steps: int,
                 config: FeatureConfig, rng: np.random.Generator,
                 hand_points_world: np.ndarray | None = None,
                 object_velocity_world: np.ndarray | None = None) -> PolicyInput:
    """Network input from world-frame points and the hand pose.

    Point sets of the wrong size are resampled with ``rng`` (perception already delivers
    exactly 1024 object points). Without any hand point in view the hand rows repeat object
    points, labelled as object: the network sees no invented hand. With ``config.lead_s`` all
    points move by ``object_velocity_world * lead_s`` (the hand carries the object).
    """
    if len(object_points_world) == 0:
        raise ValueError("policy_input: no object points (wait for a track before asking the policy)")
    objects = _exactly(object_points_world, config.n_object_points, rng)
    labels = np.zeros(config.n_points, np.uint8)
    world = objects
    if config.hand_points:
        have_hand = hand_points_world is not None and len(hand_points_world) > 0
        hand = _exactly(hand_points_world if have_hand else objects, config.hand_points, rng)
        labels[config.n_object_points:] = 1 if have_hand else 0
        world = np.concatenate([objects, hand])
    if config.lead_s and object_velocity_world is not None:
        world = world + np.asarray(object_velocity_world, dtype=np.float64) * config.lead_s
    points = transform_points(invert(T_world_ee), np.asarray(world, dtype=np.float64)).astype(np.float32)
    remaining = float(np.clip(remaining_steps / config.horizon_steps, 0.0, 1.0))
    return PolicyInput(points, labels, remaining)


def aggregated_object_points(tracks: Sequence[Track], n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` object points of ``tracks`` (oldest first), each track's points moved by the
    track's filtered position from then to the last track's, every track weighted alike."""
    latest = tracks[-1]
    if len(tracks) == 1:
        return latest.object_points
    merged = np.concatenate([np.asarray(t.object_points, np.float64) + (latest.position - t.position) for t in tracks])
    picks = rng.choice(len(merged), n, replace=len(merged) < n)
    return merged[picks].astype(np.float32)


def _exactly(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    points = np.asarray(points, dtype=np.float32)
    return points if len(points) == n else resample(points, n, rng)


def label_channels(labels: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """``(..., n_points)`` labels -> ``(..., n_points, point_channels)`` float32 network channels."""
    return labels[..., None].astype(np.float32)[..., : config.point_channels]
