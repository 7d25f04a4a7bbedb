"""Labelled camera points to the policy's input: crop, clean, split, resample.

Pure functions on arrays (world-frame points, per-point labels); no simulator handles, so a
real camera driver that labels its points (object / hand segmentation) feeds the same code.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d

# Label values of the camera contract (sim_handover.camera.Label); repeated here as plain
# ints so perception does not import the simulator.
OBJECT_LABEL = 1
HAND_LABEL = 2


@dataclasses.dataclass(frozen=True)
class CloudConfig:
    # handover workspace in the robot base frame: above the table, in front of the robot
    workspace_min_m: tuple[float, float, float] = (0.15, -0.75, 0.02)
    workspace_max_m: tuple[float, float, float] = (1.2, 0.75, 1.0)
    voxel_m: float = 0.004  # evens out density when the object comes close to the camera
    outlier_neighbors: int = 10
    outlier_std_ratio: float = 2.5
    min_object_points: int = 8  # fewer is no measurement
    n_object_points: int = 1024  # exactly what the policy expects
    max_hand_points: int = 512


def crop_to_workspace(points: np.ndarray, config: CloudConfig) -> np.ndarray:
    """Mask of the points inside the workspace box."""
    lo, hi = np.asarray(config.workspace_min_m), np.asarray(config.workspace_max_m)
    return np.all((points >= lo) & (points <= hi), axis=1)


def clean(points: np.ndarray, config: CloudConfig) -> np.ndarray:
    """Voxel down-sampling, then statistical outlier removal (flying pixels, stray noise)."""
    if len(points) == 0:
        return points.reshape(0, 3).astype(np.float32)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    cloud = cloud.voxel_down_sample(config.voxel_m)
    if len(cloud.points) > config.outlier_neighbors:
        cloud, _ = cloud.remove_statistical_outlier(config.outlier_neighbors, config.outlier_std_ratio)
    return np.asarray(cloud.points, dtype=np.float32)


def resample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly n points: a random subset, or every point plus random duplicates."""
    if len(points) == 0:
        return np.zeros((0, 3), np.float32)
    if len(points) >= n:
        return points[rng.choice(len(points), n, replace=False)]
    extra = rng.choice(len(points), n - len(points), replace=True)
    return np.concatenate([points, points[extra]])


@dataclasses.dataclass
class SplitCloud:
    object_points: np.ndarray  # (n_object_points, 3) float32, or (0, 3) without a measurement
    hand_points: np.ndarray  # (<= max_hand_points, 3) float32
    object_centroid: np.ndarray | None  # of the cleaned object points, before resampling


def split_cloud(points: np.ndarray, labels: np.ndarray, config: CloudConfig, rng: np.random.Generator) -> SplitCloud:
    inside = crop_to_workspace(points, config)
    obj = clean(points[inside & (labels == OBJECT_LABEL)], config)
    hand = clean(points[inside & (labels == HAND_LABEL)], config)
    if len(hand) > config.max_hand_points:
        hand = hand[rng.choice(len(hand), config.max_hand_points, replace=False)]
    if len(obj) < config.min_object_points:
        return SplitCloud(np.zeros((0, 3), np.float32), hand, None)
    return SplitCloud(resample(obj, config.n_object_points, rng), hand, obj.mean(axis=0))
