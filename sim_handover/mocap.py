"""Motion capture: a recorded path of the held object, from CSV, played as the giver's motion.

The CSV has a header row naming at least the columns ``t,x,y,z,qx,qy,qz,qw`` (any order;
other columns are ignored): time in seconds from the trial's start (after ``hold_s``), the
object centre in metres in the robot base frame, and its orientation as a quaternion
(x, y, z, w; normalised on reading). The path is resampled to 100 Hz (a cubic spline for the
position, slerp for the orientation) and played with the positions as recorded and the
orientation relative to the first row (``rotation(t) = R(t) @ R(0).T``), so the trial's hold
still sets how the object is presented. No tremor is added: a recording has its own.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

from core.config import SpecError
from sim_handover.motions import (
    HUMAN_MAX_SPEED_MPS,
    WORKSPACE_MAX,
    WORKSPACE_MIN,
    MotionConfig,
    SampledMotion,
    TrialSpec,
    load_trial_spec,
    tremor_phase,
)

_DEFAULTS = MotionConfig()
MOCAP_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")
MOCAP_RESAMPLE_HZ = 100.0
MOCAP_MAX_SPEED_MPS = 2 * HUMAN_MAX_SPEED_MPS  # faster than this is a marker that jumped, not a hand
MOCAP_MOVING_MPS = 0.01  # the motion starts and stops where the object moves faster than this ...
MOCAP_MOVING_RADPS = 0.05  # ... or turns faster than this


class MocapError(SpecError):
    """A malformed motion capture CSV: ``file: line N, column 'c': expected ..., got ...``."""

    def __init__(self, path: Path | str, field: str, expected: str, got=None, got_text: str | None = None):
        super().__init__(path, field, expected, got)
        detail = f", got {got_text}" if got_text is not None else "" if got is None else f", got {got!r}"
        self.args = (f"{path}: {field}: expected {expected}{detail}",)


@dataclasses.dataclass(frozen=True, eq=False)
class MocapSpec:
    """A recorded motion, resampled: ``t`` from the CSV's time 0, positions as recorded,
    rotation vectors relative to the first row. ``motion(rng)`` plays it after ``hold_s``."""

    name: str
    path: str
    t: np.ndarray
    positions: np.ndarray
    rotvecs: np.ndarray
    hold_s: float = 0.0
    moving_s: tuple[float, float] = (0.0, 0.0)  # when it starts and stops moving, CSV time

    def motion(self, rng: np.random.Generator) -> SampledMotion:
        tremor_phase(rng)  # drawn as every motion draws it: the trial's later draws stay the same
        times = (self.moving_s[0] + self.hold_s, self.moving_s[1] + self.hold_s)
        return SampledMotion(self.t + self.hold_s, self.positions, 0.0, 0.0, (0.0, 0.0, 0.0),
                             self.rotvecs, "not-a-knot", times)


def _number(path, line: int, column: str, text: str | None, width: int) -> float:
    if text is None:
        raise MocapError(path, f"line {line}, column '{column}'", f"a number (the row has only {width} values)")
    try:
        value = float(text)
    except ValueError:
        raise MocapError(path, f"line {line}, column '{column}'", "a number", text) from None
    if not math.isfinite(value):
        raise MocapError(path, f"line {line}, column '{column}'", "a finite number", text)
    return value


def _read_rows(path: Path) -> tuple[list[int], np.ndarray]:
    """(line numbers, rows of the eight columns) of the CSV."""
    if not path.is_file():
        raise MocapError(path, "<file>", "an existing CSV file")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise MocapError(path, "<file>", f"UTF-8 text ({e.reason} at byte {e.start})") from None
    reader = csv.reader(text.splitlines())
    header, lines, rows = None, [], []
    for cells in reader:
        line = reader.line_num
        if not any(c.strip() for c in cells):
            continue  # blank lines
        cells = [c.strip() for c in cells]
        if header is None:
            header = {}
            for i, name in enumerate(cells):
                if name in header:
                    raise MocapError(path, f"line {line}, column '{name}'", "each column named once in the header")
                header[name] = i
            for name in MOCAP_COLUMNS:
                if name not in header:
                    raise MocapError(path, f"line {line}, column '{name}'",
                                     f"a header row naming the columns {', '.join(MOCAP_COLUMNS)} (any order)",
                                     ",".join(cells))
            header_line = line
            continue
        rows.append([_number(path, line, name, cells[header[name]] if header[name] < len(cells) else None, len(cells))
                     for name in MOCAP_COLUMNS])
        lines.append(line)
    if header is None:
        raise MocapError(path, "line 1", f"a header row naming the columns {', '.join(MOCAP_COLUMNS)}", "an empty file")
    if len(rows) < 2:
        raise MocapError(path, f"line {lines[-1] if lines else header_line}",
                         "at least 2 rows of samples after the header", f"{len(rows)} row{'s' * (len(rows) != 1)}")
    return lines, np.array(rows)


def load_mocap_csv(path: Path | str, config: MotionConfig = _DEFAULTS, hold_s: float = 0.0) -> MocapSpec:
    """Read, check and resample a motion capture CSV (the module's docstring has the format).

    ``config`` is accepted for symmetry with load_trial_spec (a recording brings its own
    tremor); ``hold_s``: the object stays at the first row this long after the robot starts.
    """
    path = Path(path)
    if hold_s < 0:
        raise ValueError(f"hold_s must be >= 0, got {hold_s}")
    lines, rows = _read_rows(path)
    t, p, q = rows[:, 0], rows[:, 1:4], rows[:, 4:8]
    if t[0] < 0:
        raise MocapError(path, f"line {lines[0]}, column 't'", "a time >= 0 (seconds from the trial's start)", float(t[0]))
    for k in range(1, len(t)):
        if t[k] <= t[k - 1]:
            raise MocapError(path, f"line {lines[k]}, column 't'",
                             f"a time greater than the previous row's ({t[k - 1]:g})", float(t[k]))
    for k, point in enumerate(p):
        for axis, name in enumerate("xyz"):
            if not WORKSPACE_MIN[axis] <= point[axis] <= WORKSPACE_MAX[axis]:
                raise MocapError(path, f"line {lines[k]}, column '{name}'",
                                 f"a value in {WORKSPACE_MIN[axis]:g}..{WORKSPACE_MAX[axis]:g} m (the handover workspace)",
                                 float(point[axis]))
    norms = np.linalg.norm(q, axis=1)
    for k, n in enumerate(norms):
        if n < 1e-9:
            raise MocapError(path, f"line {lines[k]}, columns 'qx', 'qy', 'qz', 'qw'", "a quaternion of non-zero length",
                             q[k].tolist())
    orientations = Rotation.from_quat(q / norms[:, None])

    grid = np.arange(t[0], t[-1], 1.0 / MOCAP_RESAMPLE_HZ)
    grid = np.append(grid[grid < t[-1] - 0.5 / MOCAP_RESAMPLE_HZ], t[-1])
    positions = CubicSpline(t, p)(grid)  # two rows: a straight line
    relative = Slerp(t, orientations)(grid) * orientations[0].inv()  # R(t) R(0)^T
    rotvecs = relative.as_rotvec()

    dt = np.diff(grid)
    speed = np.linalg.norm(np.diff(positions, axis=0), axis=1) / dt
    k = int(np.argmax(speed))
    if speed[k] > MOCAP_MAX_SPEED_MPS:
        at = float(grid[k + 1])
        line = lines[min(int(np.searchsorted(t, at)), len(t) - 1)]
        raise MocapError(path, f"line {line}, columns 'x', 'y', 'z'",
                         f"a path no faster than {MOCAP_MAX_SPEED_MPS:g} m/s (twice a person's {HUMAN_MAX_SPEED_MPS:g} m/s; "
                         "a marker that jumped?)", got_text=f"{speed[k]:.2f} m/s at t = {at:.3f} s")
    turning = np.linalg.norm((relative[1:] * relative[:-1].inv()).as_rotvec(), axis=1) / dt
    active = np.flatnonzero((speed > MOCAP_MOVING_MPS) | (turning > MOCAP_MOVING_RADPS))
    moving_s = (float(grid[active[0]]), float(grid[active[-1] + 1])) if len(active) else (float(grid[0]), float(grid[-1]))
    return MocapSpec(name=path.stem, path=str(path), t=grid, positions=positions, rotvecs=rotvecs,
                     hold_s=float(hold_s), moving_s=moving_s)


def load_motion_spec(path: Path | str, config: MotionConfig = _DEFAULTS) -> TrialSpec | MocapSpec:
    """A user motion from a file: a TOML trial spec (.toml) or a motion capture CSV (.csv).
    Either has ``.name`` and ``.motion(rng)``."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".toml":
        return load_trial_spec(path, config)
    if suffix == ".csv":
        return load_mocap_csv(path, config)
    raise SpecError(path, "<file>", "a .toml trial spec or a .csv motion capture", path.suffix or "no suffix")
