"""Validation of policy actions and joint targets at the safety boundary.

A policy action is a 6-d delta pose ``[dx, dy, dz, rx, ry, rz]`` in the hand frame
(metres, radians) plus a ``close`` flag; ``T_ee_goal`` (4x4) and ``header`` may ride along.
Anything else is rejected with one reason from :data:`REASONS`; the caller then holds the
robot's pose (:func:`action_or_hold`) and a :class:`ValidationCounters` counts the reason.

The validator accepts a mapping, a msgspec struct (``app.runtime.messages.PolicyAction``), a
dataclass (``core.interface.Action``, whose delta field is named ``delta``) or any
object with those attributes. It never raises on bad input.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from safety.limits import N_JOINTS, PANDA_LIMITS, JointMargins, PandaLimits

#: Every reason a validator can return.
REASONS = ("not_an_action", "missing_field", "unknown_field", "wrong_type", "wrong_length",
           "non_finite", "out_of_bounds", "bad_goal")

#: The zero delta that holds the current pose.
HOLD_DELTA = np.zeros(6)
HOLD_DELTA.setflags(write=False)


@dataclass(frozen=True)
class ActionBounds:
    """Per-step bounds on a policy action (the policy's own action bounds).

    ``max_rotation_rad`` bounds each rotation component (|rx|, |ry|, |rz|); ``tolerance``
    absorbs float rounding of a policy that clips exactly at the bound.
    """

    max_translation_m: float = 0.06
    max_rotation_rad: float = math.radians(30.0)
    tolerance: float = 1e-9
    delta_fields: tuple[str, ...] = ("delta_pose", "delta")  # exactly one must be present
    required_fields: tuple[str, ...] = ("close",)
    optional_fields: tuple[str, ...] = ("T_ee_goal", "header", "duration_s", "move", "phase", "state_seq",
                                        "trial_uid", "grasp_score", "grasp_threshold")


DEFAULT_BOUNDS = ActionBounds()


class ValidationCounters:
    """Counts of accepted and rejected inputs, rejections per reason."""

    def __init__(self):
        self.accepted = 0
        self.rejected: Counter[str] = Counter()

    def record(self, ok: bool, reason: str | None) -> None:
        if ok:
            self.accepted += 1
        else:
            self.rejected[reason or "unknown"] += 1

    @property
    def total_rejected(self) -> int:
        return sum(self.rejected.values())

    def as_dict(self) -> dict[str, int]:
        return {"accepted": self.accepted, **dict(self.rejected)}


def _fields_of(raw) -> dict | None:
    if isinstance(raw, Mapping):
        return dict(raw)
    names = getattr(type(raw), "__struct_fields__", None)  # msgspec.Struct
    if names is not None:
        return {n: getattr(raw, n) for n in names}
    if dataclasses.is_dataclass(raw) and not isinstance(raw, type):
        return {f.name: getattr(raw, f.name) for f in dataclasses.fields(raw)}
    if hasattr(raw, "__dict__") and not isinstance(raw, type):
        return {k: v for k, v in vars(raw).items() if not k.startswith("_")}
    return None


def _numbers(value, n: int) -> tuple[np.ndarray | None, str | None]:
    """``value`` as ``n`` float64 values, or the reason it is not."""
    if isinstance(value, (str, bytes, Mapping)) or value is None:
        return None, "wrong_type"
    try:
        items = list(value)
    except TypeError:
        return None, "wrong_type"
    if len(items) != n:
        return None, "wrong_length"
    out = np.empty(n)
    for i, x in enumerate(items):
        if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
            return None, "wrong_type"
        out[i] = float(x)
    if not np.all(np.isfinite(out)):
        return None, "non_finite"
    return out, None


def _goal_matrix(value):
    """A 4x4 goal from an ndarray, nested lists or an ``Array``-like (dtype, shape, data)."""
    if all(hasattr(value, a) for a in ("dtype", "shape", "data")) and isinstance(value.data, bytes):
        return np.frombuffer(value.data, dtype=np.dtype(value.dtype).newbyteorder("<")).reshape(value.shape)
    return np.asarray(value, dtype=np.float64)


def validate_action(raw, bounds: ActionBounds = DEFAULT_BOUNDS) -> tuple[bool, str | None]:
    """``(True, None)`` for a well-formed, finite, in-bounds action, else ``(False, reason)``."""
    fields = _fields_of(raw)
    if fields is None:
        return False, "not_an_action"
    present = [f for f in bounds.delta_fields if f in fields]
    if len(present) > 1:
        return False, "unknown_field"
    if not present or any(f not in fields for f in bounds.required_fields):
        return False, "missing_field"
    known = set(bounds.delta_fields) | set(bounds.required_fields) | set(bounds.optional_fields)
    if any(k not in known for k in fields):
        return False, "unknown_field"
    delta, reason = _numbers(fields[present[0]], 6)
    if reason:
        return False, reason
    close = fields["close"]
    if not isinstance(close, (bool, np.bool_)):
        return False, "wrong_type"
    tol = bounds.tolerance
    if np.any(np.abs(delta[:3]) > bounds.max_translation_m + tol) or np.any(
            np.abs(delta[3:]) > bounds.max_rotation_rad + tol):
        return False, "out_of_bounds"
    goal = fields.get("T_ee_goal")
    if goal is not None:
        try:
            g = _goal_matrix(goal)
        except (TypeError, ValueError):
            return False, "bad_goal"
        if g.shape != (4, 4) or not np.all(np.isfinite(g)):
            return False, "bad_goal"
    return True, None


def action_or_hold(raw, counters: ValidationCounters | None = None,
                   bounds: ActionBounds = DEFAULT_BOUNDS,
                   last_close: bool = False) -> tuple[np.ndarray, bool, str | None]:
    """The action's ``(delta, close, None)`` if valid, else the hold action
    ``(zeros(6), last_close, reason)``: the robot keeps its pose and gripper state."""
    ok, reason = validate_action(raw, bounds)
    if counters is not None:
        counters.record(ok, reason)
    if not ok:
        return HOLD_DELTA.copy(), bool(last_close), reason
    fields = _fields_of(raw)
    name = next(f for f in bounds.delta_fields if f in fields)
    return np.asarray(list(fields[name]), dtype=np.float64), bool(fields["close"]), None


def validate_joint_target(q, limits: PandaLimits = PANDA_LIMITS,
                          margins: JointMargins | None = None) -> tuple[bool, str | None]:
    """Check a joint target: 7 finite numbers inside the hard limits (or inside ``margins``)."""
    a, reason = _numbers(q, N_JOINTS)
    if reason:
        return False, reason
    m = margins or JointMargins(0.0)
    if np.any(a < m.lower(limits)) or np.any(a > m.upper(limits)):
        return False, "out_of_bounds"
    return True, None
