"""Scripted human motions: where the held object's centre is, and how it has turned, at each time.

The five settings of the paper's systematic evaluation, user motions from a TOML trial spec,
generated families (sim_handover/motion_families.py) and motion capture (sim_handover/mocap.py).
Times are seconds from the start of robot motion; moving settings start moving after the robot
starts. A small seeded hand tremor rides on every motion.

A motion has ``position(t)`` (the object's centre, robot base frame), ``rotation(t)`` (the
object's turn from its starting orientation, world frame: the world holds it at
``rotation(t) @ R_start``), ``moving``, ``rotates`` and ``times`` (at least when it starts and stops moving).
"""

from __future__ import annotations

import dataclasses
import math
from bisect import bisect_right
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from core.config import SpecError, load_toml
from core.suite import SETTINGS
from sim_handover.specs import Fields

# What a person's hand does when handing an object over, rounded up: reaching and handover
# studies put the wrist's peak speed at about 1 m/s (fast reaches 1-1.5 m/s), its peak
# acceleration at a few m/s^2 (10 m/s^2 for a sudden jerk of the hand) and a wrist turn at
# up to about 3 rad/s (a quick pronation or supination; deliberate turns are slower).
HUMAN_MAX_SPEED_MPS = 1.2
HUMAN_MAX_ACCELERATION_MPS2 = 10.0
HUMAN_MAX_ANGULAR_SPEED_RADPS = 3.0

_TREMOR_AXES = np.array([1.0, 1.3, 0.8])  # the sway's frequency on x, y, z, times tremor_hz
_IDENTITY = np.eye(3)
_IDENTITY.flags.writeable = False


@dataclasses.dataclass(frozen=True)
class MotionConfig:
    handover_x_m: float = 0.62  # in front of the robot base
    handover_z_m: float = 0.30  # above the table top (the base plane)
    lateral_m: float = 0.22  # left (+y) / right (-y) positions
    move_delay_s: float = 0.4  # moving settings start this long after the robot
    move_speed_mps: float = 0.15  # mean speed of the left<->right sweep
    tremor_m: float = 0.003  # amplitude of the hand's natural sway
    tremor_hz: float = 0.7


def _min_jerk(s: float) -> float:
    """The minimum-jerk time scaling of a segment's fraction 0 <= s <= 1 (no clip: callers are inside)."""
    return s**3 * (10 - 15 * s + 6 * s**2)


def _linear(s: float) -> float:
    return s


def rotvec_matrix(v) -> np.ndarray:
    """The rotation matrix of rotation vector ``v`` (radians), written out (Rodrigues)."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return np.eye(3)
    x, y, z = x / angle, y / angle, z / angle
    c, s = math.cos(angle), math.sin(angle)
    k = 1.0 - c
    return np.array([
        [c + x * x * k, x * y * k - z * s, x * z * k + y * s],
        [y * x * k + z * s, c + y * y * k, y * z * k - x * s],
        [z * x * k - y * s, z * y * k + x * s, c + z * z * k],
    ])


def _segment(times, t: float) -> int:
    """The segment ``i`` with times[i] <= t < times[i + 1], for times[0] < t < times[-1]."""
    return bisect_right(times, t) - 1


class _RotationTrack:
    """Key rotations at times, joined by geodesics: R(t) = exp(s(t) * w_i) @ R_i on segment i."""

    __slots__ = ("starts", "steps", "times")

    def __init__(self, times, rotvecs):
        keys = Rotation.from_rotvec(np.array(rotvecs, dtype=float))
        self.times = tuple(float(t) for t in times)
        self.starts = keys.as_matrix()
        self.starts.flags.writeable = False
        self.steps = (keys[1:] * keys[:-1].inv()).as_rotvec() if len(keys) > 1 else np.zeros((0, 3))

    def at(self, t: float, ease) -> np.ndarray:
        times = self.times
        if t <= times[0]:
            return self.starts[0].copy()
        if t >= times[-1]:
            return self.starts[-1].copy()
        i = _segment(times, t)
        s = ease((t - times[i]) / (times[i + 1] - times[i]))
        return rotvec_matrix(s * self.steps[i]) @ self.starts[i]

    @staticmethod
    def make(times, rotvecs) -> _RotationTrack | None:
        """None where every rotation is zero: a motion that never turns pays nothing per step."""
        if rotvecs is None or not np.any(np.asarray(rotvecs, dtype=float)):
            return None
        return _RotationTrack(times, rotvecs)


class Motion:
    """What the world plays: the tremor, the turn, ``moving`` and ``rotates``, shared by the
    kinds of path (WaypointMotion, SampledMotion).

    A subclass calls ``_init_common`` from its ``__post_init__`` and defines ``_path(t)`` (the
    path without tremor); ``_ease`` maps a segment's time fraction to its turn's fraction.
    """

    times: tuple[float, ...]
    tremor_m: float
    tremor_hz: float
    tremor_phase: tuple[float, float, float]
    _ease = staticmethod(_linear)

    def _init_common(self, rotation_times, rotvecs, path_moves: bool) -> None:
        set_ = object.__setattr__
        set_(self, "_sway_omega", 2 * np.pi * self.tremor_hz)
        set_(self, "_sway_phase", np.asarray(self.tremor_phase, dtype=float))
        track = _RotationTrack.make(rotation_times, rotvecs)
        set_(self, "_rotations", track)
        set_(self, "_moving", bool(path_moves or track is not None))

    def _path(self, t: float) -> np.ndarray:
        raise NotImplementedError

    def position(self, t: float) -> np.ndarray:
        """The object's centre (robot base frame, metres) at ``t``, tremor included."""
        p = self._path(t)
        if self.tremor_m == 0.0:
            return p.copy()
        return p + self.tremor_m * np.sin(self._sway_omega * t * _TREMOR_AXES + self._sway_phase)

    def rotation(self, t: float) -> np.ndarray:
        """The object's turn from its starting orientation (world frame), a (3, 3) matrix."""
        track = self._rotations
        if track is None:
            return _IDENTITY
        return track.at(t, self._ease)

    @property
    def moving(self) -> bool:
        return self._moving

    @property
    def rotates(self) -> bool:
        """Whether it ever turns the object: if not, rotation(t) is always the identity."""
        return self._rotations is not None


@dataclasses.dataclass(frozen=True)
class WaypointMotion(Motion):
    """Piecewise minimum-jerk path through timed waypoints, then holding the last one.

    ``rotvecs``: the object's turn from its start at each waypoint (rotation vectors, radians,
    world frame), interpolated with the same minimum-jerk time scaling; None: no turn.
    """

    times: tuple[float, ...]
    positions: tuple[tuple[float, float, float], ...]
    tremor_m: float
    tremor_hz: float
    tremor_phase: tuple[float, float, float]
    rotvecs: tuple[tuple[float, float, float], ...] | None = None

    _ease = staticmethod(_min_jerk)

    def __post_init__(self):
        if len(self.times) != len(self.positions) or not self.times:
            raise ValueError(f"{len(self.times)} waypoint times for {len(self.positions)} positions")
        if self.rotvecs is not None and len(self.rotvecs) != len(self.times):
            raise ValueError(f"{len(self.rotvecs)} waypoint rotations for {len(self.times)} waypoints")
        points = np.array(self.positions, dtype=float).reshape(-1, 3)
        points.flags.writeable = False
        object.__setattr__(self, "_points", points)
        object.__setattr__(self, "_steps", np.diff(points, axis=0))
        object.__setattr__(self, "_t", tuple(float(t) for t in self.times))
        self._init_common(self.times, self.rotvecs, not np.allclose(points, points[0]))

    def _path(self, t: float) -> np.ndarray:
        times = self._t
        if t <= times[0]:
            return self._points[0]
        if t >= times[-1]:
            return self._points[-1]
        i = _segment(times, t)
        s = _min_jerk((t - times[i]) / (times[i + 1] - times[i]))
        return self._points[i] + s * self._steps[i]


@dataclasses.dataclass(frozen=True, eq=False)
class SampledMotion(Motion):
    """Dense samples joined by a cubic spline (positions) and geodesics (rotations).

    Before the first sample it holds the first, after the last the last. ``bc_type`` is the
    spline's end condition ("clamped": at rest at both ends; "not-a-knot": as the samples say).
    ``times`` defaults to the first and last sample times (when it starts and stops moving).
    """

    sample_t: np.ndarray
    sample_p: np.ndarray
    tremor_m: float
    tremor_hz: float
    tremor_phase: tuple[float, float, float]
    sample_rotvecs: np.ndarray | None = None
    bc_type: str = "not-a-knot"
    times: tuple[float, ...] | None = None

    def __post_init__(self):
        t = np.array(self.sample_t, dtype=float)
        p = np.array(self.sample_p, dtype=float).reshape(-1, 3)
        if len(t) < 2 or len(t) != len(p) or np.any(np.diff(t) <= 0):
            raise ValueError("a sampled motion needs at least 2 samples at increasing times, one position each")
        rv = None if self.sample_rotvecs is None else np.array(self.sample_rotvecs, dtype=float).reshape(-1, 3)
        if rv is not None and len(rv) != len(t):
            raise ValueError(f"{len(rv)} sample rotations for {len(t)} samples")
        for a in (t, p) + ((rv,) if rv is not None else ()):
            a.flags.writeable = False
        set_ = object.__setattr__
        set_(self, "sample_t", t)
        set_(self, "sample_p", p)
        set_(self, "sample_rotvecs", rv)
        if self.times is None:
            set_(self, "times", (float(t[0]), float(t[-1])))
        spline = CubicSpline(t, p, bc_type=self.bc_type if len(t) > 2 else "not-a-knot")
        set_(self, "_coef", np.ascontiguousarray(np.moveaxis(spline.c, 1, 0)))  # (segments, 4, 3), highest power first
        set_(self, "_t", tuple(t.tolist()))
        self._init_common(t, rv, not np.allclose(p, p[0]))

    def _path(self, t: float) -> np.ndarray:
        times = self._t
        if t <= times[0]:
            return self.sample_p[0]
        if t >= times[-1]:
            return self.sample_p[-1]
        i = _segment(times, t)
        d = t - times[i]
        c = self._coef[i]
        return ((c[0] * d + c[1]) * d + c[2]) * d + c[3]


def motion_peaks(motion: Motion, dt: float = 1 / 240, t_end: float | None = None) -> tuple[float, float, float]:
    """(peak speed m/s, peak acceleration m/s^2, peak angular speed rad/s) of ``motion`` sampled
    every ``dt`` from 0 to ``t_end`` (default: half a second after it stops), finite differences."""
    t_end = float(motion.times[-1]) + 0.5 if t_end is None else t_end
    ts = np.arange(0.0, t_end + dt, dt)
    p = np.array([motion.position(t) for t in ts])
    v = np.diff(p, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    speed = float(np.linalg.norm(v, axis=1).max()) if len(v) else 0.0
    accel = float(np.linalg.norm(a, axis=1).max()) if len(a) else 0.0
    if not motion.rotates:
        return speed, accel, 0.0
    R = np.array([motion.rotation(t) for t in ts])
    turns = Rotation.from_matrix(np.einsum("nij,nkj->nik", R[1:], R[:-1]))  # R(t+dt) R(t)^T
    omega = float(np.linalg.norm(turns.as_rotvec(), axis=1).max() / dt)
    return speed, accel, omega


def within_human_limits(peaks: tuple[float, float, float], fraction: float = 1.0) -> bool:
    speed, accel, omega = peaks
    return (speed <= fraction * HUMAN_MAX_SPEED_MPS and accel <= fraction * HUMAN_MAX_ACCELERATION_MPS2
            and omega <= fraction * HUMAN_MAX_ANGULAR_SPEED_RADPS)


def setting_motion(setting: str, config: MotionConfig, rng: np.random.Generator) -> WaypointMotion:
    if setting not in SETTINGS:
        raise KeyError(f"unknown setting {setting!r}; settings: {', '.join(SETTINGS)}")
    c = config
    y = {"left": c.lateral_m, "middle": 0.0, "right": -c.lateral_m}
    start, end = {
        "left_to_right": ("left", "right"),
        "right_to_left": ("right", "left"),
    }.get(setting, (setting, setting))
    p0 = (c.handover_x_m, y[start], c.handover_z_m)
    p1 = (c.handover_x_m, y[end], c.handover_z_m)
    phase = tremor_phase(rng)
    if start == end:
        return WaypointMotion((0.0,), (p0,), c.tremor_m, c.tremor_hz, phase)
    # min-jerk peaks at 1.875x the mean speed; the mean is the configured one
    duration = abs(p1[1] - p0[1]) / c.move_speed_mps
    return WaypointMotion((c.move_delay_s, c.move_delay_s + duration), (p0, p1), c.tremor_m, c.tremor_hz, phase)


def tremor_phase(rng: np.random.Generator) -> tuple[float, float, float]:
    """The sway's phase on x, y, z: every kind of motion draws it, and only it, from the trial's rng."""
    return tuple(float(v) for v in rng.uniform(0, 2 * np.pi, 3))


TRIAL_SPEC_FIELDS = {"name", "waypoints", "hold_s", "tremor_m", "tremor_hz"}
WAYPOINT_FIELDS = {"t", "position", "rotation_deg"}
WORKSPACE_MIN = np.array([0.25, -0.6, 0.05])
WORKSPACE_MAX = np.array([0.95, 0.6, 0.8])
MAX_WAYPOINT_TURN_DEG = 180.0


@dataclasses.dataclass(frozen=True)
class TrialSpec:
    name: str
    waypoints_t: tuple[float, ...]
    waypoints: tuple[tuple[float, float, float], ...]
    hold_s: float
    tremor_m: float
    tremor_hz: float
    waypoint_rotations_deg: tuple[tuple[float, float, float], ...] = ()  # () or one per waypoint

    def motion(self, rng: np.random.Generator) -> WaypointMotion:
        phase = tremor_phase(rng)
        times = tuple(t + self.hold_s for t in self.waypoints_t)
        rotvecs = None
        if any(any(r) for r in self.waypoint_rotations_deg):
            rotvecs = tuple(tuple(math.radians(v) for v in r) for r in self.waypoint_rotations_deg)
        return WaypointMotion(times, self.waypoints, self.tremor_m, self.tremor_hz, phase, rotvecs)


def load_trial_spec(path: Path | str, defaults: MotionConfig = MotionConfig()) -> TrialSpec:
    """A user motion from TOML::

        name = "wave_in"
        hold_s = 0.5              # stay at the first waypoint this long after the robot starts
        tremor_m = 0.003
        [[waypoints]]
        t = 0.0                   # seconds, increasing
        position = [0.62, 0.25, 0.30]   # object centre in the robot base frame, metres
        [[waypoints]]
        t = 2.0
        position = [0.55, -0.10, 0.35]
        rotation_deg = [0, 0, 30]       # turned from the start: rotation vector, degrees, world frame
    """
    path = Path(path)
    f = Fields(path, load_toml(path))
    f.reject_unknown(TRIAL_SPEC_FIELDS)
    times, points, turns = [], [], []
    for w in f.tables("waypoints"):
        w.reject_unknown(WAYPOINT_FIELDS)
        t = w.number("t", minimum=0.0, exclusive_minimum=False)
        if times and t <= times[-1]:
            raise SpecError(path, w._name("t"), f"a time greater than the previous waypoint's ({times[-1]})", t)
        p = w.vector("position", 3)
        if np.any(np.array(p) < WORKSPACE_MIN) or np.any(np.array(p) > WORKSPACE_MAX):
            raise SpecError(path, w._name("position"),
                            f"a point inside the handover workspace {WORKSPACE_MIN.tolist()}..{WORKSPACE_MAX.tolist()}", list(p))
        r = w.vector("rotation_deg", 3, default=(0.0, 0.0, 0.0))
        if math.hypot(*r) > MAX_WAYPOINT_TURN_DEG:
            raise SpecError(path, w._name("rotation_deg"),
                            f"a rotation vector of at most {MAX_WAYPOINT_TURN_DEG:g} degrees", list(r))
        if not times and any(r):
            raise SpecError(path, w._name("rotation_deg"),
                            "[0, 0, 0] at the first waypoint (the turn is from the starting orientation)", list(r))
        times.append(t)
        points.append(p)
        turns.append(r)
    return TrialSpec(
        name=f.string("name", default=path.stem),
        waypoints_t=tuple(times),
        waypoints=tuple(points),
        hold_s=f.number("hold_s", 0.0, minimum=0.0, exclusive_minimum=False),
        tremor_m=f.number("tremor_m", defaults.tremor_m, minimum=0.0, exclusive_minimum=False),
        tremor_hz=f.number("tremor_hz", defaults.tremor_hz, minimum=0.0),
        waypoint_rotations_deg=tuple(turns) if any(any(r) for r in turns) else (),
    )

