"""Scripted human motions: where the held object's centre is at each time of a trial.

The five settings of the paper's systematic evaluation, plus user motions from a TOML trial
spec. Times are seconds from the start of robot motion; moving settings start moving after
the robot starts. A small seeded hand tremor rides on every motion.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from core.config import SpecError, load_toml
from core.suite import SETTINGS
from sim_handover.specs import Fields


@dataclasses.dataclass(frozen=True)
class MotionConfig:
    handover_x_m: float = 0.62  # in front of the robot base
    handover_z_m: float = 0.30  # above the table top (the base plane)
    lateral_m: float = 0.22  # left (+y) / right (-y) positions
    move_delay_s: float = 0.4  # moving settings start this long after the robot
    move_speed_mps: float = 0.15  # mean speed of the left<->right sweep
    tremor_m: float = 0.003  # amplitude of the hand's natural sway
    tremor_hz: float = 0.7


def _min_jerk(s: np.ndarray | float) -> np.ndarray | float:
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


@dataclasses.dataclass(frozen=True)
class Motion:
    """Piecewise minimum-jerk path through timed waypoints, then holding the last one."""

    times: tuple[float, ...]
    positions: tuple[tuple[float, float, float], ...]
    tremor_m: float
    tremor_hz: float
    tremor_phase: tuple[float, float, float]

    def position(self, t: float) -> np.ndarray:
        times, points = np.asarray(self.times), np.asarray(self.positions)
        if t <= times[0]:
            p = points[0]
        elif t >= times[-1]:
            p = points[-1]
        else:
            i = int(np.searchsorted(times, t, side="right") - 1)
            s = _min_jerk((t - times[i]) / (times[i + 1] - times[i]))
            p = points[i] + s * (points[i + 1] - points[i])
        phase = np.asarray(self.tremor_phase)
        sway = self.tremor_m * np.sin(2 * np.pi * self.tremor_hz * t * np.array([1.0, 1.3, 0.8]) + phase)
        return p + sway

    @property
    def moving(self) -> bool:
        return len(self.positions) > 1 and not np.allclose(self.positions[0], self.positions[-1])


def setting_motion(setting: str, config: MotionConfig, rng: np.random.Generator) -> Motion:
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
    phase = tuple(float(v) for v in rng.uniform(0, 2 * np.pi, 3))
    if start == end:
        return Motion((0.0,), (p0,), c.tremor_m, c.tremor_hz, phase)
    # min-jerk peaks at 1.875x the mean speed; the mean is the configured one
    duration = abs(p1[1] - p0[1]) / c.move_speed_mps
    return Motion((c.move_delay_s, c.move_delay_s + duration), (p0, p1), c.tremor_m, c.tremor_hz, phase)


TRIAL_SPEC_FIELDS = {"name", "waypoints", "hold_s", "tremor_m", "tremor_hz"}
WAYPOINT_FIELDS = {"t", "position"}
WORKSPACE_MIN = np.array([0.25, -0.6, 0.05])
WORKSPACE_MAX = np.array([0.95, 0.6, 0.8])


@dataclasses.dataclass(frozen=True)
class TrialSpec:
    name: str
    waypoints_t: tuple[float, ...]
    waypoints: tuple[tuple[float, float, float], ...]
    hold_s: float
    tremor_m: float
    tremor_hz: float

    def motion(self, rng: np.random.Generator) -> Motion:
        phase = tuple(float(v) for v in rng.uniform(0, 2 * np.pi, 3))
        times = tuple(t + self.hold_s for t in self.waypoints_t)
        return Motion(times, self.waypoints, self.tremor_m, self.tremor_hz, phase)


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
    """
    path = Path(path)
    f = Fields(path, load_toml(path))
    f.reject_unknown(TRIAL_SPEC_FIELDS)
    times, points = [], []
    for w in f.tables("waypoints"):
        w.reject_unknown(WAYPOINT_FIELDS)
        t = w.number("t", minimum=0.0, exclusive_minimum=False)
        if times and t <= times[-1]:
            raise SpecError(path, w._name("t"), f"a time greater than the previous waypoint's ({times[-1]})", t)
        p = w.vector("position", 3)
        if np.any(np.array(p) < WORKSPACE_MIN) or np.any(np.array(p) > WORKSPACE_MAX):
            raise SpecError(path, w._name("position"),
                            f"a point inside the handover workspace {WORKSPACE_MIN.tolist()}..{WORKSPACE_MAX.tolist()}", list(p))
        times.append(t)
        points.append(p)
    return TrialSpec(
        name=f.string("name", default=path.stem),
        waypoints_t=tuple(times),
        waypoints=tuple(points),
        hold_s=f.number("hold_s", 0.0, minimum=0.0, exclusive_minimum=False),
        tremor_m=f.number("tremor_m", defaults.tremor_m, minimum=0.0, exclusive_minimum=False),
        tremor_hz=f.number("tremor_hz", defaults.tremor_hz, minimum=0.0),
    )
