"""Kinematic human-hand proxy and the ways a person holds an object out.

A grip says which object axis the forearm extends along (``held_axis``, the hand on its
``held_sign`` end) and which axis the fingers and thumb clamp across (``pinch_axis``), and its
``kind`` says how the hand closes on the object:

- ``end``: the four fingers and the thumb clamp one end of the object, palm and forearm beyond it;
- ``middle``: the same hand from the side of a long object, its fingers around the middle, both
  ends free (``held_axis`` is then a short axis);
- ``pinch``: thumb and index fingertips pinch a small object's end, the palm set back;
- ``palm``: a flat object lies on the open palm, supported from below over its near half
  (``pinch_axis`` is the palm's normal, pointing up into the object).

Hand frame: x from the object toward the wrist, y along the pinch axis (fingers on +y, thumb on
-y; for ``palm`` from the palm up into the object), z = x cross y. Its origin is the centre of the
held end face (``palm``: that face's bottom edge). The hand never collides with the object it
holds (the hold is a wrench, sim_handover/hold.py): the hand's shape decides what the camera sees
of the object, which grasps stay clear of the person, and where the robot can touch the person.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from core.transforms import make_pose, rotation_about_axis
from sim_handover.shapes import Part, TriMesh

GripKind = Literal["end", "middle", "pinch", "palm"]
GRIP_KINDS: tuple[GripKind, ...] = ("end", "middle", "pinch", "palm")

FINGER_WIDTH_M = 0.080  # four fingers side by side
FINGER_THICKNESS_M = 0.018
THUMB_WIDTH_M = 0.025
PALM_THICKNESS_M = 0.030
FOREARM_LENGTH_M = 0.22
MAX_GRIP_DEPTH_M = 0.035
# fingertip pinch: an index fingertip and the thumb's, the knuckles this far behind the object
FINGERTIP_WIDTH_M = 0.017
MAX_FINGERTIP_DEPTH_M = 0.012
PINCH_REACH_M = 0.055
# open palm: palm and fingers one plate under the object
HAND_LENGTH_M = 0.18  # wrist to fingertips
PALM_PLATE_THICKNESS_M = 0.022
PALM_SUPPORT_FRACTION = 0.5  # the fingertips reach this far under the object, from its near edge
# which objects a person holds which way (extents sorted longest first: L, M, S)
MIDDLE_MIN_LENGTH_M = 0.15  # long enough to leave both ends free around an 8 cm hand
PINCH_MAX_LENGTH_M = 0.10
PALM_MAX_THICKNESS_M = 0.05
PALM_MIN_WIDTH_M = 0.08


@dataclasses.dataclass(frozen=True)
class Grip:
    held_axis: int  # object axis the forearm extends along (0, 1, 2)
    held_sign: int  # +1 or -1: which end of that axis is in the hand
    pinch_axis: int  # object axis the fingers clamp across (palm: the palm's normal)
    kind: GripKind = "end"

    @property
    def label(self) -> str:
        """How the Trials JSON names the grip, e.g. ``end axis0+``."""
        return f"{self.kind} axis{self.held_axis}{'+' if self.held_sign > 0 else '-'}"

    def grip_depth(self, extents) -> float:
        """How far the fingers reach over the object from its held end."""
        if self.kind == "pinch":
            return float(min(MAX_FINGERTIP_DEPTH_M, 0.4 * extents[self.held_axis]))
        if self.kind == "palm":
            return float(PALM_SUPPORT_FRACTION * extents[self.held_axis])
        return float(min(MAX_GRIP_DEPTH_M, 0.3 * extents[self.held_axis]))

    def T_obj_hand(self, extents) -> np.ndarray:
        x = np.zeros(3)
        x[self.held_axis] = self.held_sign
        y = np.zeros(3)
        y[self.pinch_axis] = 1.0
        R = np.stack([x, y, np.cross(x, y)], axis=1)
        origin = x * extents[self.held_axis] / 2
        if self.kind == "palm":
            origin = origin - y * extents[self.pinch_axis] / 2
        return make_pose(origin, R)


def hand_parts_for(model, grip: Grip) -> list[Part]:
    """The hand holding ``model`` (an ObjectModel) with ``grip``."""
    thickness = 0.0 if grip.kind == "palm" else held_thickness(model.mesh, grip, model.extents)
    return hand_parts(grip, model.extents, thickness)


def _both_ends(kind: GripKind, held_axis, pinch_axis) -> list[Grip]:
    return [Grip(int(held_axis), s, int(pinch_axis), kind) for s in (1, -1)]


def candidate_grips(extents) -> list[Grip]:
    """Grips a person would use on an object of these extents, each from either end:

    - ``end``: along the longest axis, and the second-longest when the object is long enough
      that way; the fingers clamp the thinnest remaining axis;
    - ``middle``: a long, narrow object from its side (the forearm along its second axis, the
      fingers clamping its thinnest);
    - ``pinch``: a small object's end between fingertips;
    - ``palm``: a flat object on the open palm, the forearm along its longest or second axis.
    """
    extents = np.asarray(extents, dtype=float)
    longest, second, thinnest = (int(i) for i in np.argsort(extents)[::-1])
    length, width, thickness = extents[longest], extents[second], extents[thinnest]
    held_axes = [longest] + ([second] if width > 0.06 else [])
    grips = []
    for a in held_axes:
        others = [i for i in range(3) if i != a]
        grips += _both_ends("end", a, min(others, key=lambda i: extents[i]))
    if length >= MIDDLE_MIN_LENGTH_M and second not in held_axes:
        grips += _both_ends("middle", second, thinnest)
    if length <= PINCH_MAX_LENGTH_M:
        grips += _both_ends("pinch", longest, second if width < 0.7 * length else thinnest)
    if thickness <= PALM_MAX_THICKNESS_M and width >= PALM_MIN_WIDTH_M:
        grips += _both_ends("palm", longest, thinnest) + _both_ends("palm", second, thinnest)
    return grips


def held_thickness(mesh: TriMesh, grip: Grip, extents) -> float:
    """How thick the object is between finger and thumb: its extent along the pinch axis
    within the gripped end only (a mug's handle, not its body)."""
    points, _ = mesh.sample_surface(4000, np.random.default_rng(0))
    along = points[:, grip.held_axis] * grip.held_sign
    held = points[along > extents[grip.held_axis] / 2 - grip.grip_depth(extents)]
    across = np.abs(held[:, grip.pinch_axis])  # fingers are centred on the object's axis
    return float(2 * across.max()) if len(held) else float(extents[grip.pinch_axis])


def _box(lo, hi) -> Part:
    """An axis-aligned box in the hand frame between two corners."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    return Part("box", tuple(hi - lo), make_pose((lo + hi) / 2))


def _forearm(start_x: float, centre_y: float = 0.0) -> Part:
    return _box((start_x, centre_y - 0.0275, -0.0325), (start_x + FOREARM_LENGTH_M, centre_y + 0.0275, 0.0325))


def hand_parts(grip: Grip, extents, thickness: float) -> list[Part]:
    """The hand as boxes in the hand frame; fingers and thumb clamp ``thickness`` of object
    between them (``palm``: the plate lies under the object)."""
    depth = grip.grip_depth(extents)
    if grip.kind == "palm":
        fingertips = -depth
        wrist = fingertips + HAND_LENGTH_M
        return [_box((fingertips, -PALM_PLATE_THICKNESS_M - 0.001, -FINGER_WIDTH_M / 2),
                     (wrist, -0.001, FINGER_WIDTH_M / 2)),
                _forearm(wrist, centre_y=-0.0285)]
    half_gap = thickness / 2 + 0.001
    if grip.kind == "pinch":
        tip_lo, tip_hi = -depth - 0.003, PINCH_REACH_M
        knuckles = 2 * half_gap + 2 * FINGER_THICKNESS_M
        return [
            _box((tip_lo, half_gap, -FINGERTIP_WIDTH_M / 2), (tip_hi, half_gap + FINGER_THICKNESS_M, FINGERTIP_WIDTH_M / 2)),
            _box((tip_lo, -half_gap - FINGER_THICKNESS_M, -FINGERTIP_WIDTH_M / 2), (tip_hi, -half_gap, FINGERTIP_WIDTH_M / 2)),
            _box((tip_hi, -knuckles / 2, -FINGER_WIDTH_M / 2), (tip_hi + PALM_THICKNESS_M, knuckles / 2, FINGER_WIDTH_M / 2)),
            _forearm(tip_hi + PALM_THICKNESS_M),
        ]
    thumb_depth = 0.8 * depth
    palm_height = 2 * half_gap + 2 * FINGER_THICKNESS_M
    return [
        _box((-depth, half_gap, -FINGER_WIDTH_M / 2), (0.01, half_gap + FINGER_THICKNESS_M, FINGER_WIDTH_M / 2)),
        _box((-thumb_depth, -half_gap - FINGER_THICKNESS_M, -THUMB_WIDTH_M / 2), (0.01, -half_gap, THUMB_WIDTH_M / 2)),
        _box((0.01, -palm_height / 2, -(FINGER_WIDTH_M + 0.005) / 2),
             (0.01 + PALM_THICKNESS_M, palm_height / 2, (FINGER_WIDTH_M + 0.005) / 2)),
        _forearm(0.01 + PALM_THICKNESS_M),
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
