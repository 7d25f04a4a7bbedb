"""Generated human motions: named, seeded families of paths inside the handover volume.

A name ``gen-<family>-<seed>`` fixes the whole geometry (where the object goes, when, how it
turns); the trial's rng only sets the tremor's phase, as for the paper's settings. Seeds are
split like the objects': train 0..999_999, validation 1_000_000..1_999_999, test 2_000_000 and
up. Every motion starts moving 0.2-1.0 s after the robot starts, stays inside the handover
volume (object centre x 0.45..0.78, y -0.32..0.32, z 0.15..0.55 m of the robot base, tremor
included) and within a person's limits (sim_handover.motions.HUMAN_MAX_*): a draw that
would be faster is played slower, the same way for every trial.

Families:
    approach  toward the robot and back (x changes by 0.05-0.2 m), once or a few times
    sweep     lateral or diagonal sweeps at a mean 0.05-0.5 m/s, one or several passes
    pause     move, pause 0.5-2 s, move again (sometimes twice)
    jump      slow drift, then sudden jumps of 3-8 cm in 0.15-0.3 s, one to three
    wander    a smooth path through 5-10 points that never stops until its end (may run past
              the trial's timeout)
    wrist     still or drifting slowly while the object turns up to 45 degrees about a
              random axis and back
Half the seeds of every family but wrist also turn the object mildly (up to 20 degrees).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import zlib

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from core.suite import SETTINGS
from sim_handover.motions import (
    HUMAN_MAX_ACCELERATION_MPS2,
    HUMAN_MAX_ANGULAR_SPEED_RADPS,
    HUMAN_MAX_SPEED_MPS,
    Motion,
    MotionConfig,
    SampledMotion,
    WaypointMotion,
    motion_peaks,
    setting_motion,
    tremor_phase,
    within_human_limits,
)

VOLUME_MIN = np.array([0.45, -0.32, 0.15])
VOLUME_MAX = np.array([0.78, 0.32, 0.55])
MOTION_FAMILIES = ("approach", "sweep", "pause", "jump", "wander", "wrist")
SPLIT_FIRST_SEED = {"train": 0, "validation": 1_000_000, "test": 2_000_000}
SPLIT_SIZE = 1_000_000  # train and validation; test is open-ended

_MARGIN_M = 0.01  # the path keeps this far inside the volume: room for the tremor (3 mm by default)
_LO, _HI = VOLUME_MIN + _MARGIN_M, VOLUME_MAX - _MARGIN_M
_HEADROOM = 0.9  # the path alone stays under 90 % of each limit: room for the tremor
_START_S = (0.2, 1.0)
_MILD_TURN_DEG = 20.0
_WRIST_TURN_DEG = (15.0, 45.0)
_WANDER_HZ = 50.0  # the wander spline's samples
_NAME = re.compile(r"gen-([a-z]+)-(0|[1-9][0-9]*)")

# min-jerk over a distance d in T seconds: peak speed 1.875 d/T, peak acceleration 5.7735 d/T^2
_MJ_SPEED, _MJ_ACCEL = 1.875, 10 / math.sqrt(3)


# --- names ---------------------------------------------------------------------------------


def parse_motion_name(name: str) -> tuple[str, int]:
    """(family, seed) of ``gen-<family>-<seed>``; KeyError otherwise."""
    m = _NAME.fullmatch(name)
    if not m or m.group(1) not in MOTION_FAMILIES:
        raise KeyError(f"unknown motion {name!r}; motions: the paper's settings ({', '.join(SETTINGS)}) "
                       f"or gen-<family>-<seed> with family one of {', '.join(MOTION_FAMILIES)}")
    return m.group(1), int(m.group(2))


def motion_split(name: str) -> str:
    """Which split a generated motion's seed is in: train, validation or test."""
    _, seed = parse_motion_name(name)
    return "test" if seed >= SPLIT_FIRST_SEED["test"] else "validation" if seed >= SPLIT_FIRST_SEED["validation"] else "train"


def generated_motion_names(n: int, split: str = "train", families: tuple[str, ...] | None = None) -> list[str]:
    """``n`` names of a split: the families round-robin, seeds counting up from the split's first."""
    if split not in SPLIT_FIRST_SEED:
        raise ValueError(f"split must be one of {', '.join(SPLIT_FIRST_SEED)}, got {split!r}")
    families = MOTION_FAMILIES if families is None else tuple(families)
    unknown = [f for f in families if f not in MOTION_FAMILIES]
    if unknown or not families:
        raise ValueError(f"families must be some of {', '.join(MOTION_FAMILIES)}, got {list(families)}")
    if n < 0 or (split != "test" and n > SPLIT_SIZE):
        raise ValueError(f"n must be 0..{SPLIT_SIZE} for the {split} split, got {n}")
    first = SPLIT_FIRST_SEED[split]
    return [f"gen-{families[i % len(families)]}-{first + i}" for i in range(n)]


HELD_OUT_MOTIONS = tuple(generated_motion_names(10, "test"))  # every family at least once


# --- the motions -------------------------------------------------------------------------------


def generated_motion(name: str, config: MotionConfig, rng: np.random.Generator) -> Motion:
    """The motion ``gen-<family>-<seed>``: its geometry from the name, its tremor from ``config``
    and its tremor phase from ``rng`` (three draws, like setting_motion)."""
    family, seed = parse_motion_name(name)
    return _checked_plan(family, seed).motion(config.tremor_m, config.tremor_hz, tremor_phase(rng))


def resolve_motion(setting: str, config: MotionConfig, rng: np.random.Generator) -> Motion:
    """A paper setting (setting_motion) or a generated motion (``gen-<family>-<seed>``)."""
    if setting in SETTINGS:
        return setting_motion(setting, config, rng)
    parse_motion_name(setting)  # the KeyError that names both forms
    return generated_motion(setting, config, rng)


@dataclasses.dataclass(frozen=True, eq=False)
class _Plan:
    """A motion without its tremor: times from its start ``t0`` (scaled by ``scale``)."""

    kind: str  # "waypoints" or "samples"
    t0: float
    rel_t: np.ndarray
    positions: np.ndarray
    rotvecs: np.ndarray | None
    scale: float = 1.0

    def motion(self, tremor_m: float, tremor_hz: float, phase) -> Motion:
        times = self.t0 + self.scale * self.rel_t
        if self.kind == "samples":
            return SampledMotion(times, self.positions, tremor_m, tremor_hz, phase, self.rotvecs, "clamped")
        rotvecs = None if self.rotvecs is None else tuple(map(tuple, self.rotvecs.tolist()))
        return WaypointMotion(tuple(times.tolist()), tuple(map(tuple, self.positions.tolist())),
                              tremor_m, tremor_hz, phase, rotvecs)


@functools.lru_cache(maxsize=256)
def _checked_plan(family: str, seed: int) -> _Plan:
    """The family's draw, played slower (the same for every trial) until the path without tremor
    is within _HEADROOM of the human limits."""
    plan = _FAMILIES[family](np.random.default_rng([zlib.crc32(family.encode()), seed]))
    for _ in range(20):
        speed, accel, omega = motion_peaks(plan.motion(0.0, 0.0, (0.0, 0.0, 0.0)))
        if within_human_limits((speed, accel, omega), _HEADROOM):
            return plan
        slower = max(speed / (_HEADROOM * HUMAN_MAX_SPEED_MPS), math.sqrt(accel / (_HEADROOM * HUMAN_MAX_ACCELERATION_MPS2)),
                     omega / (_HEADROOM * HUMAN_MAX_ANGULAR_SPEED_RADPS))
        plan = dataclasses.replace(plan, scale=plan.scale * slower * 1.02)
    raise AssertionError(f"gen-{family}-{seed}: could not slow it down to a person's limits")


# --- drawing ---------------------------------------------------------------------------------


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _point(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(_LO, _HI)


def _point_near(rng: np.random.Generator, p: np.ndarray, d_min: float, d_max: float) -> np.ndarray:
    """A point ``d_min..d_max`` from ``p`` inside the volume (clipped into it if no draw lands)."""
    for _ in range(100):
        q = p + rng.uniform(d_min, d_max) * _unit(rng)
        if np.all(q >= _LO) and np.all(q <= _HI):
            return q
    return np.clip(q, _LO, _HI)


def _mild_turn(rng: np.random.Generator) -> np.ndarray:
    return _unit(rng) * math.radians(rng.uniform(0.0, _MILD_TURN_DEG))


class _Keys:
    """Waypoints drawn one move at a time; each move lasts at least what the limits need."""

    def __init__(self, rng: np.random.Generator, mild_turns: bool | None = None):
        self.rng = rng
        self.t0 = rng.uniform(*_START_S)
        self.mild = rng.random() < 0.5 if mild_turns is None else mild_turns
        self.t, self.p, self.r = [0.0], [], [np.zeros(3)]

    def start(self, p: np.ndarray) -> _Keys:
        self.p.append(np.asarray(p, dtype=float))
        return self

    def to(self, p: np.ndarray, seconds: float, r: np.ndarray | None = None) -> None:
        if r is None:
            r = _mild_turn(self.rng) if self.mild else self.r[-1]
        d = float(np.linalg.norm(p - self.p[-1]))
        turn = float(np.linalg.norm((Rotation.from_rotvec(r) * Rotation.from_rotvec(self.r[-1]).inv()).as_rotvec()))
        seconds = max(seconds, _MJ_SPEED * d / (_HEADROOM * HUMAN_MAX_SPEED_MPS),
                      math.sqrt(_MJ_ACCEL * d / (_HEADROOM * HUMAN_MAX_ACCELERATION_MPS2)),
                      _MJ_SPEED * turn / (_HEADROOM * HUMAN_MAX_ANGULAR_SPEED_RADPS))
        self.t.append(self.t[-1] + seconds)
        self.p.append(np.asarray(p, dtype=float))
        self.r.append(np.asarray(r, dtype=float))

    def hold(self, seconds: float) -> None:
        self.t.append(self.t[-1] + seconds)
        self.p.append(self.p[-1])
        self.r.append(self.r[-1])

    @property
    def moved_s(self) -> float:
        return self.t[-1]

    def plan(self) -> _Plan:
        r = np.array(self.r)
        return _Plan("waypoints", self.t0, np.array(self.t), np.array(self.p), r if np.any(r) else None)


def _approach(rng: np.random.Generator) -> _Plan:
    k = _Keys(rng)
    dx = rng.uniform(0.05, 0.2)
    p0 = rng.uniform([_LO[0] + dx, _LO[1], _LO[2]], _HI)
    k.start(p0)
    repeats = int(rng.integers(1, 4))
    done = 0
    while (done < repeats and k.moved_s < 7.0) or (k.moved_s < 2.0 and done < 4):
        if done:
            k.hold(rng.uniform(0.3, 1.5))
        near = np.clip(p0 - [dx, 0.0, 0.0] + rng.uniform(-0.01, 0.01, 3) * [0.0, 1.0, 1.0], _LO, _HI)
        k.to(near, rng.uniform(0.6, 2.0))
        k.hold(rng.uniform(0.2, 1.0))
        k.to(p0, rng.uniform(0.6, 2.0))
        done += 1
    return k.plan()


def _sweep(rng: np.random.Generator) -> _Plan:
    k = _Keys(rng)
    side = 1.0 if rng.random() < 0.5 else -1.0
    a, b = _point(rng), _point(rng)
    a[1] = side * rng.uniform(_HI[1] - 0.15, _HI[1])
    b[1] = -side * rng.uniform(_HI[1] - 0.15, _HI[1])
    if rng.random() < 0.5:  # lateral; otherwise diagonal (x and z change too)
        b[[0, 2]] = a[[0, 2]]
    k.start(a)
    pass_s = min(float(np.linalg.norm(b - a)) / rng.uniform(0.05, 0.5), 10.0)
    passes = max(1, min(int(rng.integers(1, 5)), int(10.0 // pass_s)))
    while passes * pass_s < 2.0:
        passes += 1
    for i in range(passes):
        if i:
            k.hold(rng.uniform(0.05, 0.4))
        k.to(b if i % 2 == 0 else a, pass_s)
    return k.plan()


def _pause(rng: np.random.Generator) -> _Plan:
    k = _Keys(rng).start(_point(rng))
    for i in range(2 if rng.random() < 0.5 else 3):
        if i:
            k.hold(rng.uniform(0.5, 2.0))
        q = _point_near(rng, k.p[-1], 0.08, 0.3)
        k.to(q, max(float(np.linalg.norm(q - k.p[-1])) / rng.uniform(0.1, 0.35), 0.5))
    return k.plan()


def _jump(rng: np.random.Generator) -> _Plan:
    k = _Keys(rng).start(_point(rng))
    for i in range(int(rng.integers(1, 4))):
        # mostly still: a slow drift of a centimetre or so
        k.to(_point_near(rng, k.p[-1], 0.005, 0.015), rng.uniform(0.8, 2.5) if i == 0 else rng.uniform(0.5, 2.0))
        k.to(_point_near(rng, k.p[-1], 0.03, 0.08), rng.uniform(0.15, 0.3), k.r[-1])  # the jump, no turn
    k.to(_point_near(rng, k.p[-1], 0.005, 0.015), rng.uniform(0.5, 1.5))
    return k.plan()


def _wrist(rng: np.random.Generator) -> _Plan:
    k = _Keys(rng, mild_turns=False).start(_point(rng))
    drift = rng.random() < 0.5
    turns = int(rng.integers(1, 3))
    for i in range(turns):
        if i:
            k.hold(rng.uniform(0.3, 1.0))
        turn = _unit(rng) * math.radians(rng.uniform(*_WRIST_TURN_DEG))
        for r in (turn, np.zeros(3)):
            k.to(_point_near(rng, k.p[-1], 0.003, 0.015) if drift else k.p[-1], rng.uniform(0.6, 2.0), r)
            if r is turn:
                k.hold(rng.uniform(0.2, 1.5))
    return k.plan()


def _wander(rng: np.random.Generator) -> _Plan:
    t0 = rng.uniform(*_START_S)
    mild = rng.random() < 0.5
    n = int(rng.integers(5, 11))
    points = [_point(rng)]
    for _ in range(n - 1):
        points.append(_point_near(rng, points[-1], 0.06, 0.25))
    points = np.array(points)
    chords = np.maximum(np.linalg.norm(np.diff(points, axis=0), axis=1), 0.03)
    total = max(rng.uniform(4.0, 14.5), chords.sum() / 0.3)
    knots = np.concatenate([[0.0], np.cumsum(chords)]) / chords.sum() * total
    ts = np.linspace(0.0, total, math.ceil(total * _WANDER_HZ) + 1)
    centre = (VOLUME_MIN + VOLUME_MAX) / 2
    for _ in range(30):  # a spline can overshoot its points: pull them in until it stays inside
        path = CubicSpline(knots, points, bc_type="clamped")(ts)
        if np.all(path >= VOLUME_MIN + _MARGIN_M / 2) and np.all(path <= VOLUME_MAX - _MARGIN_M / 2):
            break
        points = centre + 0.85 * (points - centre)
    rotvecs = None
    if mild:
        keys = np.array([np.zeros(3)] + [_mild_turn(rng) for _ in range(n - 1)])
        rotvecs = CubicSpline(knots, keys, bc_type="clamped")(ts)
        largest = np.linalg.norm(rotvecs, axis=1).max()
        if largest > math.radians(_MILD_TURN_DEG):
            rotvecs *= math.radians(_MILD_TURN_DEG) / largest
    return _Plan("samples", t0, ts, path, rotvecs)


_FAMILIES = {"approach": _approach, "sweep": _sweep, "pause": _pause, "jump": _jump, "wander": _wander,
             "wrist": _wrist}
assert tuple(_FAMILIES) == MOTION_FAMILIES
