"""Procedural objects: ten families of household-like shapes, each object drawn from a seed.

Families, in ``PROCEDURAL_FAMILIES`` order:

- ``box``: boxes and cards, from a 2 cm block to a 40 cm long box; cards down to 3 mm thick.
- ``cylinder``: pens, rods and cans.
- ``cup``: a hollow cup (wall segments and a bottom) with a C-shaped handle, as the library mug.
- ``bottle``: a lathe profile as a stack of coaxial cylinders: body, shoulder steps, neck, cap.
- ``tool``: a handle and a head: hammer, screwdriver, spatula or brush.
- ``flat``: plates, books, tablets and trays: wide and thin.
- ``l_shape``, ``t_shape``: a bar and a crossbar at its end, to one side or centred.
- ``folded``: two to four stacked slabs, each a little offset and turned, as a folded towel or shirt.
- ``freeform``: one convex hull of a superellipsoid with random bumps.

Objects span 2-40 cm, weigh 10 g to 1 kg (their volume times a density drawn per family) and
have a friction coefficient of 0.3 to 1.2. Every family is graspable by construction: one part
is 5-70 mm thick in some direction, inside the 3-72 mm the Panda's fingers close on.

A name is ``proc-<family>-<seed>``; the crc32 of the family name and the seed seed the draw,
so a name always builds the same object. Seeds 0..999_999 are for training,
1_000_000..1_999_999 for validation, and 2_000_000 and up for testing; ``HELD_OUT_OBJECTS`` is
the fixed test set, four objects per family.
"""

from __future__ import annotations

import functools
import zlib
from collections.abc import Callable

import numpy as np
from scipy.spatial import ConvexHull

from sim_handover.objects import ObjectModel, _box, _centred, _cyl
from sim_handover.shapes import Part

PREFIX = "proc-"
GRIP_WIDTH_M = (0.005, 0.070)  # what the Panda can close on (3-72 mm), with a margin either side
MASS_KG = (0.01, 1.0)
FRICTION = (0.3, 1.2)  # slippery plastic to grippy rubber
ALONG_X = (0.0, np.pi / 2, 0.0)  # rpy turning a cylinder's axis from z onto x

Builder = Callable[[np.random.Generator], list[Part]]  # a family or a kind within one: seeded draw -> parts

# --- box ---
BOX_LENGTH_M = (0.02, 0.40)  # log-uniform, as the thickness: small objects as often as large ones
BOX_THICKNESS_M = (0.003, 0.070)
CARD_MIN_LENGTH_M = 0.05  # a shorter card leaves no grasp clear of the fingertips holding it

# --- cylinder ---
CYLINDER_RADIUS_M = (0.003, 0.035)  # log-uniform: the diameter is what the gripper closes on
CYLINDER_LENGTH_M = (0.02, 0.40)

# --- cup ---
CUP_RADIUS_M = (0.030, 0.048)
CUP_WALL_M = (0.004, 0.007)
# height over the cup's width with its handle: the handle side stays the longest, as on most mugs,
# so a person holding the cup by its long axis leaves either the handle or the rim free
CUP_HEIGHT_RATIO = (0.55, 0.95)
CUP_BOTTOM_M = (0.005, 0.009)
CUP_WALL_SEGMENTS = 12  # with the bottom and a three-box handle: 16 parts, PyBullet's most
HANDLE_REACH_M = (0.018, 0.026)  # gap between wall and handle bar: room for a Panda finger
HANDLE_BAR_M = (0.007, 0.011)
HANDLE_WIDTH_M = (0.010, 0.018)
HANDLE_SPAN = (0.45, 0.80)  # handle height over cup height
HANDLE_TOP_GAP = (0.03, 0.15)  # from the rim down to the handle, over cup height
HANDLE_OVERLAP_M = 0.002  # the arms reach into the wall, so the parts touch

# --- bottle ---
BOTTLE_RADIUS_M = (0.018, 0.042)
BOTTLE_BODY_M = (0.07, 0.20)
BOTTLE_NECK_RATIO = (0.3, 0.6)  # neck radius over body radius
BOTTLE_SHOULDER_STEPS = (1, 4)
BOTTLE_STEP_M = (0.005, 0.015)
BOTTLE_SHOULDER_CURVE = (0.6, 1.6)  # exponent of the shoulder profile: sloping below 1, rounded above
BOTTLE_NECK_M = (0.012, 0.05)
BOTTLE_CAP_RATIO = (1.05, 1.3)  # cap radius over neck radius
BOTTLE_CAP_M = (0.010, 0.025)

# --- tool ---
HAMMER_HANDLE_RADIUS_M = (0.009, 0.014)
HAMMER_HANDLE_M = (0.18, 0.30)
HAMMER_HEAD_M = (0.08, 0.13)
HAMMER_HEAD_EXCESS_M = (0.004, 0.014)  # head cross-section beyond the handle's diameter
SCREWDRIVER_HANDLE_RADIUS_M = (0.010, 0.018)
SCREWDRIVER_HANDLE_M = (0.08, 0.12)
SCREWDRIVER_SHAFT_RADIUS_M = (0.0025, 0.004)
SCREWDRIVER_SHAFT_M = (0.06, 0.16)
TOOL_HANDLE_M = (0.10, 0.20)  # the flat handle of spatulas and brushes
TOOL_HANDLE_WIDTH_M = (0.015, 0.030)
TOOL_HANDLE_THICKNESS_M = (0.008, 0.015)
SPATULA_BLADE_M = (0.06, 0.10)
SPATULA_BLADE_WIDTH_M = (0.05, 0.10)
SPATULA_BLADE_THICKNESS_M = (0.002, 0.004)
BRUSH_HEAD_M = (0.05, 0.10)
BRUSH_HEAD_WIDTH_M = (0.03, 0.06)
BRUSH_HEAD_THICKNESS_M = (0.012, 0.025)
BRUSH_BRISTLES_M = (0.010, 0.025)
BRUSH_BRISTLE_INSET = 0.9  # the bristle block's footprint over the head's

# --- flat ---
PLATE_RADIUS_M = (0.07, 0.14)
PLATE_THICKNESS_M = (0.008, 0.016)
PLATE_FOOT_RATIO = (0.5, 0.7)  # foot radius over plate radius
PLATE_FOOT_M = (0.003, 0.008)
BOOK_LENGTH_M = (0.14, 0.30)
BOOK_WIDTH_RATIO = (0.6, 0.9)
BOOK_THICKNESS_M = (0.008, 0.060)
TABLET_LENGTH_M = (0.14, 0.28)
TABLET_WIDTH_RATIO = (0.6, 0.75)
TABLET_THICKNESS_M = (0.006, 0.012)
TRAY_LENGTH_M = (0.20, 0.38)
TRAY_WIDTH_RATIO = (0.6, 0.85)
TRAY_BASE_M = (0.004, 0.008)
TRAY_RIM_HEIGHT_M = (0.018, 0.035)  # above the base
TRAY_RIM_WALL_M = (0.005, 0.009)

# --- l_shape, t_shape ---
BAR_LENGTH_M = (0.06, 0.30)
BAR_WIDTH_M = (0.012, 0.050)
BAR_THICKNESS_M = (0.008, 0.050)
CROSSBAR_REACH_M = (0.03, 0.17)  # how far the crossbar sticks out beyond the bar, all sides together

# --- folded ---
FOLDED_LENGTH_M = (0.12, 0.30)
FOLDED_WIDTH_RATIO = (0.5, 0.9)
FOLDED_LAYERS = (2, 4)
FOLDED_LAYER_M = (0.006, 0.016)  # four layers stay under the gripper's 70 mm
FOLDED_SHRINK = (0.92, 1.0)  # each layer's footprint over the fold's
FOLDED_OFFSET_M = 0.008
FOLDED_YAW_RAD = 0.06

# --- freeform ---
BLOB_LENGTH_M = (0.03, 0.30)
BLOB_THICKNESS_M = (0.012, 0.058)  # with the bumps: 10-67 mm
# superellipsoid exponents, boxy below 1 and an ellipsoid at 1: flat top and bottom (along z,
# the grasp) so that the faces stay parallel out to the rim, where the gripper's palm clears the blob
BLOB_LATITUDE_EXPONENT = (0.1, 0.4)
BLOB_LONGITUDE_EXPONENT = (0.3, 1.2)
BLOB_BUMPS = 3
BLOB_BUMP = 0.05  # each bump changes the radius by at most this fraction
BLOB_BUMP_FREQUENCY = (1.0, 3.0)  # radians per unit of direction
BLOB_POINTS = 200

# kg/m^3, times the parts' summed volume (their overlaps are small)
DENSITY_KG_M3 = {
    "box": (150.0, 900.0),  # cardboard to wood
    "cylinder": (300.0, 3000.0),  # hollow plastic to metal
    "cup": (900.0, 2400.0),  # plastic to ceramic walls
    "bottle": (400.0, 1100.0),  # part full to full
    "tool": (500.0, 3000.0),  # wood and plastic to steel heads
    "flat": (400.0, 1500.0),
    "l_shape": (300.0, 2000.0),
    "t_shape": (300.0, 2000.0),
    "folded": (80.0, 350.0),  # loosely folded cloth
    "freeform": (200.0, 1500.0),
}

SPLIT_FIRST_SEED = {"train": 0, "validation": 1_000_000, "test": 2_000_000}
SPLIT_SEEDS = 1_000_000  # seeds in each of train and validation; test is open-ended


def _log_uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(np.exp(rng.uniform(np.log(bounds[0]), np.log(bounds[1]))))


def _box_family(rng: np.random.Generator) -> list[Part]:
    length = _log_uniform(rng, BOX_LENGTH_M)
    thinnest = BOX_THICKNESS_M[0] if length >= CARD_MIN_LENGTH_M else GRIP_WIDTH_M[0]
    thickness = _log_uniform(rng, (thinnest, min(BOX_THICKNESS_M[1], length)))
    if thickness < GRIP_WIDTH_M[0]:
        # a card: too thin to take flat, so it must be narrow enough to take across its width
        width = rng.uniform(GRIP_WIDTH_M[0], min(GRIP_WIDTH_M[1], length))
    else:
        width = rng.uniform(thickness, length)
    return [_box(length, width, thickness)]


def _cylinder_family(rng: np.random.Generator) -> list[Part]:
    return [_cyl(_log_uniform(rng, CYLINDER_RADIUS_M), _log_uniform(rng, CYLINDER_LENGTH_M))]


def _cup_family(rng: np.random.Generator) -> list[Part]:
    """Wall segments and a bottom as the library mug, and a C handle on +x: two arms and a bar."""
    r_out, wall, bottom = rng.uniform(*CUP_RADIUS_M), rng.uniform(*CUP_WALL_M), rng.uniform(*CUP_BOTTOM_M)
    reach, bar, width = rng.uniform(*HANDLE_REACH_M), rng.uniform(*HANDLE_BAR_M), rng.uniform(*HANDLE_WIDTH_M)
    height = (2 * r_out + reach + bar) * rng.uniform(*CUP_HEIGHT_RATIO)
    n = CUP_WALL_SEGMENTS
    seg_len = 2 * r_out * np.tan(np.pi / n) * 1.02  # a little long, so neighbouring segments close the corners
    r_mid = r_out - wall / 2
    parts = [_cyl(r_out, bottom, at=(0, 0, bottom / 2))]
    for a in 2 * np.pi * np.arange(n) / n:
        parts.append(_box(wall, seg_len, height, at=(r_mid * np.cos(a), r_mid * np.sin(a), height / 2), rpy=(0, 0, a)))
    span = height * rng.uniform(*HANDLE_SPAN)
    z_hi = height * (1 - rng.uniform(*HANDLE_TOP_GAP))
    z_lo = z_hi - span
    arm_len = reach + bar + HANDLE_OVERLAP_M
    arm_x = r_out + (reach + bar - HANDLE_OVERLAP_M) / 2  # from just inside the wall to the bar's outer face
    parts += [
        _box(arm_len, width, bar, at=(arm_x, 0, z_hi - bar / 2)),
        _box(bar, width, span, at=(r_out + reach + bar / 2, 0, (z_lo + z_hi) / 2)),
        _box(arm_len, width, bar, at=(arm_x, 0, z_lo + bar / 2)),
    ]
    return parts


def _coaxial_stack(radii: list[float], heights: list[float]) -> list[Part]:
    """Cylinders on the z axis, each on top of the one before."""
    tops = np.cumsum(heights)
    return [_cyl(r, h, at=(0, 0, top - h / 2)) for r, h, top in zip(radii, heights, tops)]


def _bottle_family(rng: np.random.Generator) -> list[Part]:
    radius = rng.uniform(*BOTTLE_RADIUS_M)
    neck = radius * rng.uniform(*BOTTLE_NECK_RATIO)
    steps = int(rng.integers(BOTTLE_SHOULDER_STEPS[0], BOTTLE_SHOULDER_STEPS[1] + 1))
    fractions = (np.arange(1, steps + 1) / (steps + 1)) ** rng.uniform(*BOTTLE_SHOULDER_CURVE)
    radii = [radius, *(radius + (neck - radius) * fractions), neck, neck * rng.uniform(*BOTTLE_CAP_RATIO)]
    heights = [rng.uniform(*BOTTLE_BODY_M), *rng.uniform(*BOTTLE_STEP_M, size=steps),
               rng.uniform(*BOTTLE_NECK_M), rng.uniform(*BOTTLE_CAP_M)]
    return _coaxial_stack(radii, heights)


def _hammer(rng: np.random.Generator) -> list[Part]:
    r, length = rng.uniform(*HAMMER_HANDLE_RADIUS_M), rng.uniform(*HAMMER_HANDLE_M)
    cross = 2 * r + rng.uniform(*HAMMER_HEAD_EXCESS_M)
    return [_cyl(r, length, rpy=ALONG_X), _box(cross, rng.uniform(*HAMMER_HEAD_M), cross, at=(length / 2, 0, 0))]


def _screwdriver(rng: np.random.Generator) -> list[Part]:
    r, length = rng.uniform(*SCREWDRIVER_HANDLE_RADIUS_M), rng.uniform(*SCREWDRIVER_HANDLE_M)
    shaft_r, shaft = rng.uniform(*SCREWDRIVER_SHAFT_RADIUS_M), rng.uniform(*SCREWDRIVER_SHAFT_M)
    return [_cyl(r, length, at=(length / 2, 0, 0), rpy=ALONG_X),
            _cyl(shaft_r, shaft, at=(length + shaft / 2, 0, 0), rpy=ALONG_X)]


def _flat_handle(rng: np.random.Generator) -> Part:
    """A spatula's or brush's handle along -x, ending at the origin where the head begins."""
    length = rng.uniform(*TOOL_HANDLE_M)
    return _box(length, rng.uniform(*TOOL_HANDLE_WIDTH_M), rng.uniform(*TOOL_HANDLE_THICKNESS_M), at=(-length / 2, 0, 0))


def _spatula(rng: np.random.Generator) -> list[Part]:
    handle = _flat_handle(rng)
    blade = rng.uniform(*SPATULA_BLADE_M)
    return [handle, _box(blade, rng.uniform(*SPATULA_BLADE_WIDTH_M), rng.uniform(*SPATULA_BLADE_THICKNESS_M),
                         at=(blade / 2, 0, 0))]


def _brush(rng: np.random.Generator) -> list[Part]:
    handle = _flat_handle(rng)
    head, width = rng.uniform(*BRUSH_HEAD_M), rng.uniform(*BRUSH_HEAD_WIDTH_M)
    thickness, bristles = rng.uniform(*BRUSH_HEAD_THICKNESS_M), rng.uniform(*BRUSH_BRISTLES_M)
    return [handle, _box(head, width, thickness, at=(head / 2, 0, 0)),
            _box(head * BRUSH_BRISTLE_INSET, width * BRUSH_BRISTLE_INSET, bristles,
                 at=(head / 2, 0, -(thickness + bristles) / 2))]


TOOLS: tuple[Builder, ...] = (_hammer, _screwdriver, _spatula, _brush)


def _tool_family(rng: np.random.Generator) -> list[Part]:
    return TOOLS[int(rng.integers(len(TOOLS)))](rng)


def _plate(rng: np.random.Generator) -> list[Part]:
    radius = rng.uniform(*PLATE_RADIUS_M)
    return _coaxial_stack([radius * rng.uniform(*PLATE_FOOT_RATIO), radius],
                          [rng.uniform(*PLATE_FOOT_M), rng.uniform(*PLATE_THICKNESS_M)])


def _slab(rng: np.random.Generator, length_m, width_ratio, thickness_m) -> list[Part]:
    length = rng.uniform(*length_m)
    return [_box(length, length * rng.uniform(*width_ratio), rng.uniform(*thickness_m))]


def _tray(rng: np.random.Generator) -> list[Part]:
    """A base with four rim walls standing on its edges."""
    length = rng.uniform(*TRAY_LENGTH_M)
    width = length * rng.uniform(*TRAY_WIDTH_RATIO)
    base, rim, wall = rng.uniform(*TRAY_BASE_M), rng.uniform(*TRAY_RIM_HEIGHT_M), rng.uniform(*TRAY_RIM_WALL_M)
    z = base + rim / 2
    return [
        _box(length, width, base, at=(0, 0, base / 2)),
        _box(length, wall, rim, at=(0, (width - wall) / 2, z)),
        _box(length, wall, rim, at=(0, -(width - wall) / 2, z)),
        _box(wall, width - 2 * wall, rim, at=((length - wall) / 2, 0, z)),
        _box(wall, width - 2 * wall, rim, at=(-(length - wall) / 2, 0, z)),
    ]


FLATS: tuple[Builder, ...] = (
    _plate,
    functools.partial(_slab, length_m=BOOK_LENGTH_M, width_ratio=BOOK_WIDTH_RATIO, thickness_m=BOOK_THICKNESS_M),
    functools.partial(_slab, length_m=TABLET_LENGTH_M, width_ratio=TABLET_WIDTH_RATIO, thickness_m=TABLET_THICKNESS_M),
    _tray,
)


def _flat_family(rng: np.random.Generator) -> list[Part]:
    return FLATS[int(rng.integers(len(FLATS)))](rng)


def _bar_and_crossbar(rng: np.random.Generator, centred: bool) -> list[Part]:
    """A bar along x and, flush with its +x end, a crossbar along y: centred (T) or to one side (L)."""
    length, width = rng.uniform(*BAR_LENGTH_M), rng.uniform(*BAR_WIDTH_M)
    thickness, cross_width = rng.uniform(*BAR_THICKNESS_M), rng.uniform(*BAR_WIDTH_M)
    cross_len = width + rng.uniform(*CROSSBAR_REACH_M)
    cross_y = 0.0 if centred else (cross_len - width) / 2
    return [_box(length, width, thickness),
            _box(cross_width, cross_len, thickness, at=((length - cross_width) / 2, cross_y, 0))]


def _l_family(rng: np.random.Generator) -> list[Part]:
    return _bar_and_crossbar(rng, centred=False)


def _t_family(rng: np.random.Generator) -> list[Part]:
    return _bar_and_crossbar(rng, centred=True)


def _folded_family(rng: np.random.Generator) -> list[Part]:
    length = rng.uniform(*FOLDED_LENGTH_M)
    width = length * rng.uniform(*FOLDED_WIDTH_RATIO)
    layers = int(rng.integers(FOLDED_LAYERS[0], FOLDED_LAYERS[1] + 1))
    parts, z = [], 0.0
    for _ in range(layers):
        t = rng.uniform(*FOLDED_LAYER_M)
        dx, dy = rng.uniform(-FOLDED_OFFSET_M, FOLDED_OFFSET_M, size=2)
        parts.append(_box(length * rng.uniform(*FOLDED_SHRINK), width * rng.uniform(*FOLDED_SHRINK), t,
                          at=(dx, dy, z + t / 2), rpy=(0, 0, rng.uniform(-FOLDED_YAW_RAD, FOLDED_YAW_RAD))))
        z += t
    return parts


def _sphere_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly (a Fibonacci spiral)."""
    k = np.arange(n)
    z = 1 - 2 * (k + 0.5) / n
    rho = np.sqrt(1 - z * z)
    phi = np.pi * (3 - np.sqrt(5)) * k
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)


def _signed_power(v: np.ndarray, e: float) -> np.ndarray:
    return np.sign(v) * np.abs(v) ** e


def _freeform_family(rng: np.random.Generator) -> list[Part]:
    """A superellipsoid with semi-axes a >= b >= c (c along z, the grasp), bumped by a few
    low-frequency waves over the directions, as one convex hull."""
    thickness = rng.uniform(*BLOB_THICKNESS_M)
    length = rng.uniform(max(thickness, BLOB_LENGTH_M[0]), BLOB_LENGTH_M[1])
    semi_axes = np.array([length, rng.uniform(thickness, length), thickness]) / 2
    e_lat, e_lon = rng.uniform(*BLOB_LATITUDE_EXPONENT), rng.uniform(*BLOB_LONGITUDE_EXPONENT)
    u = _sphere_directions(BLOB_POINTS)
    lat, lon = np.arcsin(u[:, 2]), np.arctan2(u[:, 1], u[:, 0])
    c_lat = _signed_power(np.cos(lat), e_lat)
    unit = np.stack([c_lat * _signed_power(np.cos(lon), e_lon), c_lat * _signed_power(np.sin(lon), e_lon),
                     _signed_power(np.sin(lat), e_lat)], axis=1)
    waves = rng.normal(size=(BLOB_BUMPS, 3))
    waves *= rng.uniform(*BLOB_BUMP_FREQUENCY, size=(BLOB_BUMPS, 1)) / np.linalg.norm(waves, axis=1, keepdims=True)
    bumps = BLOB_BUMP * rng.uniform(-1, 1, size=BLOB_BUMPS) @ np.sin(waves @ u.T + rng.uniform(0, 2 * np.pi, size=(BLOB_BUMPS, 1)))
    points = unit * semi_axes * (1 + bumps)[:, None]
    return [Part("hull", vertices=points[ConvexHull(points).vertices])]


# name -> parts builder; the order is PROCEDURAL_FAMILIES and procedural_names' round robin
_FAMILIES: dict[str, Builder] = {
    "box": _box_family,
    "cylinder": _cylinder_family,
    "cup": _cup_family,
    "bottle": _bottle_family,
    "tool": _tool_family,
    "flat": _flat_family,
    "l_shape": _l_family,
    "t_shape": _t_family,
    "folded": _folded_family,
    "freeform": _freeform_family,
}
PROCEDURAL_FAMILIES: tuple[str, ...] = tuple(_FAMILIES)
assert set(DENSITY_KG_M3) == set(_FAMILIES), "every family has a density range"


def _volume(part: Part) -> float:
    if part.kind == "box":
        return float(np.prod(part.size))
    if part.kind == "cylinder":
        radius, length = part.size
        return float(np.pi * radius**2 * length)
    return float(ConvexHull(part.vertices).volume)


def _parse_name(name: str) -> tuple[str, int]:
    """``proc-<family>-<seed>`` -> (family, seed)."""
    family, _, seed = name.removeprefix(PREFIX).rpartition("-")
    families = ", ".join(PROCEDURAL_FAMILIES)
    if not name.startswith(PREFIX) or not seed.isdigit() or str(int(seed)) != seed:
        raise ValueError(f"procedural object names are proc-<family>-<seed> (seed a whole number without "
                         f"leading zeros), got {name!r}; families: {families}")
    if family not in _FAMILIES:
        raise KeyError(f"unknown procedural family {family!r} in {name!r}; families: {families}")
    return family, int(seed)


@functools.lru_cache(maxsize=4096)
def procedural_object(name: str) -> ObjectModel:
    """The object ``proc-<family>-<seed>``, built from the family and the seed alone."""
    family, seed = _parse_name(name)
    rng = np.random.default_rng([zlib.crc32(family.encode()), seed])
    parts = _FAMILIES[family](rng)
    mass = float(np.clip(rng.uniform(*DENSITY_KG_M3[family]) * sum(map(_volume, parts)), *MASS_KG))
    friction = float(rng.uniform(*FRICTION))
    return _centred(name, parts, mass, friction, "procedural")


def _first_seed(split: str) -> int:
    if split not in SPLIT_FIRST_SEED:
        raise ValueError(f"split must be one of {', '.join(SPLIT_FIRST_SEED)}, got {split!r}")
    return SPLIT_FIRST_SEED[split]


def procedural_names(n: int, split: str = "train") -> list[str]:
    """``n`` object names of a split: the families in turn, each family's seeds counting up from
    the split's first seed."""
    first, families = _first_seed(split), len(PROCEDURAL_FAMILIES)
    if n < 0:
        raise ValueError(f"n must be 0 or more, got {n}")
    if split != "test" and n > SPLIT_SEEDS * families:
        raise ValueError(f"the {split} split holds {SPLIT_SEEDS * families} names ({SPLIT_SEEDS} seeds a family), got n={n}")
    return [f"{PREFIX}{PROCEDURAL_FAMILIES[i % families]}-{first + i // families}" for i in range(n)]


def seed_split(name: str) -> str:
    """Which split (train, validation, test) the seed of a procedural object's name is in."""
    _, seed = _parse_name(name)
    return max((first, split) for split, first in SPLIT_FIRST_SEED.items() if first <= seed)[1]


HELD_OUT_OBJECTS: tuple[str, ...] = tuple(procedural_names(4 * len(PROCEDURAL_FAMILIES), "test"))
