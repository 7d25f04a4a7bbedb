"""Kinematic human-hand proxy and the ways a person holds an object out.

A grip pinches one end of the object: the fingers and thumb clamp the object's thickness
(the ``pinch_axis``) at the end of its ``held_axis``; palm and forearm lie beyond that end.
Hand frame: origin at the centre of the held end face, x from the object toward the wrist,
y along the pinch axis (fingers on +y, thumb on -y), z = x cross y.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from core.transforms import make_pose, rotation_about_axis
from sim_handover.shapes import Part, TriMesh

FINGER_WIDTH_M = 0.080  # four fingers side by side
FINGER_THICKNESS_M = 0.018
THUMB_WIDTH_M = 0.025
PALM_THICKNESS_M = 0.030
FOREARM_LENGTH_M = 0.22
MAX_GRIP_DEPTH_M = 0.035


@dataclasses.dataclass(frozen=True)
class Grip:
    held_axis: int  # object axis the person holds along (0, 1, 2)
    held_sign: int  # +1 or -1: which end of that axis is in the hand
    pinch_axis: int  # object axis the fingers clamp across

    def grip_depth(self, extents) -> float:
        return float(min(MAX_GRIP_DEPTH_M, 0.3 * extents[self.held_axis]))

    def T_obj_hand(self, extents) -> np.ndarray:
        x = np.zeros(3)
        x[self.held_axis] = self.held_sign
        y = np.zeros(3)
        y[self.pinch_axis] = 1.0
        R = np.stack([x, y, np.cross(x, y)], axis=1)
        return make_pose(x * extents[self.held_axis] / 2, R)


def hand_parts_for(model, grip: Grip) -> list[Part]:
    """The hand holding ``model`` (an ObjectModel) with ``grip``."""
    return hand_parts(grip, model.extents, held_thickness(model.mesh, grip, model.extents))


def candidate_grips(extents) -> list[Grip]:
    """Grips a person would use: either end of the longest axis, and of the second-longest
    when the object is long enough that way; the fingers clamp the thinnest remaining axis."""
    order = np.argsort(extents)[::-1]
    held_axes = [order[0]] + ([order[1]] if extents[order[1]] > 0.06 else [])
    grips = []
    for a in held_axes:
        others = [i for i in range(3) if i != a]
        b = min(others, key=lambda i: extents[i])
        grips += [Grip(int(a), s, int(b)) for s in (1, -1)]
    return grips


def held_thickness(mesh: TriMesh, grip: Grip, extents) -> float:
    """How thick the object is between finger and thumb: its extent along the pinch axis
    within the gripped end only (a mug's handle, not its body)."""
    points, _ = mesh.sample_surface(4000, np.random.default_rng(0))
    along = points[:, grip.held_axis] * grip.held_sign
    held = points[along > extents[grip.held_axis] / 2 - grip.grip_depth(extents)]
    across = np.abs(held[:, grip.pinch_axis])  # fingers are centred on the object's axis
    return float(2 * across.max()) if len(held) else float(extents[grip.pinch_axis])


def hand_parts(grip: Grip, extents, thickness: float) -> list[Part]:
    """Palm, fingers, thumb and forearm as boxes in the hand frame; the fingers and thumb
    clamp ``thickness`` of object between them."""
    depth = grip.grip_depth(extents)
    half_gap = thickness / 2 + 0.001
    thumb_depth = 0.8 * depth
    palm_height = 2 * half_gap + 2 * FINGER_THICKNESS_M
    return [
        Part("box", (depth + 0.01, FINGER_THICKNESS_M, FINGER_WIDTH_M),
             make_pose((-depth / 2 + 0.005, half_gap + FINGER_THICKNESS_M / 2, 0))),
        Part("box", (thumb_depth + 0.01, FINGER_THICKNESS_M, THUMB_WIDTH_M),
             make_pose((-thumb_depth / 2 + 0.005, -half_gap - FINGER_THICKNESS_M / 2, 0))),
        Part("box", (PALM_THICKNESS_M, palm_height, FINGER_WIDTH_M + 0.005),
             make_pose((0.01 + PALM_THICKNESS_M / 2, 0, 0))),
        Part("box", (FOREARM_LENGTH_M, 0.055, 0.065),
             make_pose((0.01 + PALM_THICKNESS_M + FOREARM_LENGTH_M / 2, 0, 0))),
    ]


@dataclasses.dataclass(frozen=True)
class HoldPose:
    """How the held object is presented: the world direction of the forearm and the roll of the
    pinch axis about it. Sampled per trial from the seed."""

    wrist_direction: tuple[float, float, float]
    roll_rad: float


def sample_hold(rng: np.random.Generator) -> HoldPose:
    """Mostly held out from the person's side (+x), sometimes from below; random roll and tilt."""
    if rng.random() < 0.75:
        yaw = rng.uniform(-0.35, 0.35)
        pitch = rng.uniform(-0.25, 0.35)  # wrist a little below the object, as people hold things out
        d = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
    else:
        tilt = rng.uniform(0.3, 0.6)
        d = np.array([np.sin(tilt), rng.uniform(-0.1, 0.1), -np.cos(tilt)])
    roll = rng.choice([0.0, np.pi / 2, np.pi, 3 * np.pi / 2]) + rng.uniform(-0.3, 0.3)
    return HoldPose(tuple(float(v) for v in d / np.linalg.norm(d)), float(roll))


def R_world_hand(hold: HoldPose) -> np.ndarray:
    """Hand orientation: x along the wrist direction, y rolled about it from the world z-ish axis."""
    x = np.asarray(hold.wrist_direction, dtype=float)
    ref = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    y0 = ref - x * (ref @ x)
    y0 /= np.linalg.norm(y0)
    y = rotation_about_axis(x, hold.roll_rad) @ y0
    return np.stack([x, y, np.cross(x, y)], axis=1)
