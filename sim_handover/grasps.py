"""Antipodal grasp sampling on an object mesh, filtered against the gripper and the human hand.

A grasp is a Panda hand pose in the object frame (z = approach, fingers close along y) whose
finger pads meet two opposite surface points. Grasps whose gripper or wrist volume would hit
the object outside the pads, or come near the person's hand, are dropped; near the hand that
includes the slab the fingers sweep as they close from their full opening, where a person's
fingertip beside the object would be caught.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d

from core.transforms import make_pose, rotation_about_axis
from sim_handover.shapes import TriMesh

# Gripper volumes in the hand frame (from the pybullet_data Panda collision meshes).
PALM_BOX = (np.array([-0.032, -0.104, -0.03]), np.array([0.032, 0.104, 0.066]))
FINGER_Z = (0.0584, 0.1124)  # finger pads span this along the approach axis
FINGER_OPEN_HALF_M = 0.04
FINGER_HALF_WIDTH_M = 0.011  # the pads' half-width across the closing direction
PANDA_FINGER_THICKNESS_M = 0.027  # each finger, along the closing axis


def _between_fingers(y_lo: float, y_hi: float) -> tuple[np.ndarray, np.ndarray]:
    """The box of the pads' width and length between two offsets along the closing axis."""
    return (np.array([-FINGER_HALF_WIDTH_M, y_lo, FINGER_Z[0]]), np.array([FINGER_HALF_WIDTH_M, y_hi, FINGER_Z[1]]))


FINGER_BOXES = [_between_fingers(FINGER_OPEN_HALF_M, FINGER_OPEN_HALF_M + PANDA_FINGER_THICKNESS_M),
                _between_fingers(-FINGER_OPEN_HALF_M - PANDA_FINGER_THICKNESS_M, -FINGER_OPEN_HALF_M)]
# what the fingers sweep closing from their full opening onto the object between them
CLOSING_BOX = _between_fingers(-FINGER_OPEN_HALF_M, FINGER_OPEN_HALF_M)
WRIST_RADIUS_M = 0.065  # link 7 and the flange behind the palm
WRIST_LENGTH_M = 0.20


@dataclasses.dataclass(frozen=True)
class GraspConfig:
    surface_samples: int = 800
    approach_angles: int = 16
    grasp_depth_m: float = 0.094  # hand origin to the grasp centre along the approach: mid-pad
    min_width_m: float = 0.003
    max_width_m: float = 0.072
    antipodal_cos: float = 0.94  # opposite normals within ~20 degrees: inside the friction cone
    object_clearance_m: float = 0.003
    hand_clearance_m: float = 0.025
    # a fingertip pinch's clearance: two fingertips are all of the hand near a small object,
    # and at 25 mm no grasp of a 2-5 cm object stays clear of them
    fingertip_clearance_m: float = 0.010
    standoff_m: float = 0.08  # the expert's approach line, kept clear of the hand
    max_grasps: int = 400
    pad_support_m: float = 0.005  # the object must extend this far along each pad's width
    pad_support_slack_m: float = 0.006  # ... with its surface this close to the contact plane
    collision_samples: int = 1200


def _inside_box(points_h: np.ndarray, box, margin: float) -> np.ndarray:
    lo, hi = box
    return np.all((points_h > lo - margin) & (points_h < hi + margin), axis=-1)


def _inside_wrist(points_h: np.ndarray, margin: float) -> np.ndarray:
    radial = np.linalg.norm(points_h[..., :2], axis=-1)
    return (radial < WRIST_RADIUS_M + margin) & (points_h[..., 2] < -0.03 + margin) & (points_h[..., 2] > -WRIST_LENGTH_M)


def gripper_collides(T_obj_grasps: np.ndarray, points_obj: np.ndarray, margin: float, include_fingers: bool = True,
                     include_closing: bool = False) -> np.ndarray:
    """(N,) bool: any point falls inside the palm, wrist or (opened) finger volumes, or, with
    ``include_closing``, between the open fingers (the points then must not be the object's)."""
    T_inv = np.linalg.inv(T_obj_grasps).astype(np.float32)
    points_obj = points_obj.astype(np.float32)
    out = np.zeros(len(T_obj_grasps), dtype=bool)
    for start in range(0, len(T_obj_grasps), 256):  # chunks keep the (N, K, 3) block small
        T = T_inv[start:start + 256]
        points_h = np.einsum("nij,kj->nki", T[:, :3, :3], points_obj) + T[:, None, :3, 3]
        hit = _inside_box(points_h, PALM_BOX, margin) | _inside_wrist(points_h, margin)
        if include_fingers:
            for box in FINGER_BOXES:
                hit |= _inside_box(points_h, box, margin)
        if include_closing:
            hit |= _inside_box(points_h, CLOSING_BOX, margin)
        out[start:start + 256] = hit.any(axis=1)
    return out


def sample_grasps(mesh: TriMesh, rng: np.random.Generator, config: GraspConfig = GraspConfig()) -> np.ndarray:
    """(N, 4, 4) antipodal grasps ``T_obj_grasp`` on the mesh whose gripper misses the object."""
    points, normals = mesh.sample_surface(config.surface_samples, rng)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    # shoot from just inside each surface point straight through the object
    origins = points - normals * 1e-4
    rays = np.concatenate([origins, -normals], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    dist = hit["t_hit"].numpy()
    exit_normals = hit["primitive_normals"].numpy()
    ok = np.isfinite(dist) & (dist > config.min_width_m) & (dist < config.max_width_m)
    # the exit face must oppose the entry face (normals are outward for our meshes)
    cos = np.einsum("ij,ij->i", exit_normals, normals)
    ok &= np.abs(cos) > config.antipodal_cos
    centres = (points - normals * dist[:, None] / 2)[ok]
    closing = normals[ok]
    if len(centres) == 0:
        return np.zeros((0, 4, 4))

    grasps = []
    angles = np.linspace(0, 2 * np.pi, config.approach_angles, endpoint=False)
    for c, y in zip(centres, closing):
        ref = np.array([1.0, 0, 0]) if abs(y[0]) < 0.9 else np.array([0, 1.0, 0])
        z0 = np.cross(y, ref)
        z0 /= np.linalg.norm(z0)
        for a in angles + rng.uniform(0, angles[1] if len(angles) > 1 else 0):
            z = rotation_about_axis(y, a) @ z0
            R = np.stack([np.cross(y, z), y, z], axis=1)
            grasps.append(make_pose(c - z * config.grasp_depth_m, R))
    grasps = np.array(grasps)
    grasps = grasps[_pads_supported(grasps, widths=np.repeat(dist[ok], len(angles)), scene=scene, config=config)]

    dense, _ = mesh.sample_surface(config.collision_samples, rng)
    keep = ~gripper_collides(grasps, dense, config.object_clearance_m)
    grasps = grasps[keep]
    if len(grasps) > config.max_grasps:
        grasps = grasps[rng.choice(len(grasps), config.max_grasps, replace=False)]
    return grasps


def _pads_supported(grasps: np.ndarray, widths: np.ndarray, scene, config: GraspConfig) -> np.ndarray:
    """(N,) bool: both finger pads find the object under them ``pad_support_m`` to either
    side of the grasp centre along the pad's width (x), so a grasp does not pinch an edge or a
    corner and squeeze the object out."""
    centres = grasps[:, :3, 3] + grasps[:, :3, 2] * config.grasp_depth_m
    x, y = grasps[:, :3, 0], grasps[:, :3, 1]
    start = 0.05  # begin the rays this far out, beyond either pad
    ok = np.ones(len(grasps), dtype=bool)
    for side in (1.0, -1.0):
        for offset in (config.pad_support_m, -config.pad_support_m):
            origins = centres + offset * x + side * start * y
            rays = np.concatenate([origins, -side * y], axis=1).astype(np.float32)
            t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            ok &= t < start - widths / 2 + config.pad_support_slack_m
    return ok


def away_from_hand(grasps: np.ndarray, hand_points_obj: np.ndarray, clearance_m: float,
                   config: GraspConfig = GraspConfig()) -> np.ndarray:
    """The grasps whose gripper and wrist keep ``clearance_m`` from the person's hand at the
    grasp and all along the final approach line from the standoff, and whose closing fingers
    sweep no closer to it than that."""
    keep = np.ones(len(grasps), dtype=bool)
    for back in np.linspace(0.0, config.standoff_m, 3):
        if keep.any():
            shifted = grasps[keep] @ make_pose((0, 0, -back))
            keep[keep] = ~gripper_collides(shifted, hand_points_obj, clearance_m, include_closing=back == 0.0)
    return grasps[keep]


def with_finger_swaps(grasps: np.ndarray) -> np.ndarray:
    """Each grasp and its twin rotated 180 degrees about the approach: the same physical grasp
    for a symmetric gripper, but a different keypoint assignment."""
    flip = make_pose(rotation=rotation_about_axis([0, 0, 1], np.pi))
    return np.concatenate([grasps, grasps @ flip])
