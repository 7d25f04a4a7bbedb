"""Input watchdogs: stale or lost inputs stop the robot; fresh inputs let it resume.

Each input has a deadline and an action when stale: ``halt`` (smooth stop with the
HRI profile) or ``protective_stop`` (fastest jerk-limited stop). Defaults:
- ``perception`` 0.15 s -> protective_stop: without a fresh hand track the separation
  monitor is blind.
- ``command`` 0.10 s -> halt: no new target, nothing unseen is approaching; stop smoothly.
- ``heartbeat`` 0.50 s -> protective_stop: a node may be dead.
An input whose liveliness was lost (:meth:`Watchdog.lose`) is stale. An input never fed is
``missing``: the pipeline is still starting and nothing has let the robot move yet, so it
waits at rest with ``on_missing`` (default ``halt``: waiting for the first camera frame is no
fault and no protective stop). A timestamp more than ``max_clock_skew_s`` in the future also counts as stale (a wrong clock
must not keep an input fresh forever). ``check`` returns ``ok`` only when every input is
fresh; the worst action of the stale ones wins. Times are seconds on one clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

OK, HALT, PROTECTIVE_STOP = "ok", "halt", "protective_stop"
_SEVERITY = {OK: 0, HALT: 1, PROTECTIVE_STOP: 2}


@dataclass(frozen=True)
class InputSpec:
    deadline_s: float
    on_stale: str = HALT
    on_missing: str = HALT  # never fed yet: wait at rest

    def __post_init__(self):
        if not (math.isfinite(self.deadline_s) and self.deadline_s > 0):
            raise ValueError("deadline_s must be positive and finite")
        if self.on_stale not in (HALT, PROTECTIVE_STOP) or self.on_missing not in (HALT, PROTECTIVE_STOP):
            raise ValueError("on_stale and on_missing must be 'halt' or 'protective_stop'")


def _default_inputs() -> dict[str, InputSpec]:
    return {"perception": InputSpec(0.15, PROTECTIVE_STOP),
            "command": InputSpec(0.10, HALT),
            "heartbeat": InputSpec(0.50, PROTECTIVE_STOP)}


@dataclass(frozen=True)
class WatchdogConfig:
    inputs: dict[str, InputSpec] = field(default_factory=_default_inputs)
    max_clock_skew_s: float = 0.05


@dataclass(frozen=True)
class WatchdogStatus:
    state: str  # "ok", "halt" or "protective_stop"
    reasons: tuple[str, ...]  # e.g. ("perception_stale", "heartbeat_lost")

    @property
    def ok(self) -> bool:
        return self.state == OK


class Watchdog:
    def __init__(self, config: WatchdogConfig = WatchdogConfig()):
        self.config = config
        self._last: dict[str, float | None] = {name: None for name in config.inputs}
        self._lost: set[str] = set()

    def feed(self, name: str, t: float) -> bool:
        """Mark ``name`` fresh at time ``t``; clears a lost liveliness. Unknown names raise
        ``KeyError``; a non-finite ``t`` is ignored (returns False). Time never goes back."""
        if name not in self._last:
            raise KeyError(name)
        t = float(t)
        if not math.isfinite(t):
            return False
        prev = self._last[name]
        self._last[name] = t if prev is None else max(prev, t)
        self._lost.discard(name)
        return True

    def lose(self, name: str) -> None:
        """A node's liveliness token is gone: stale until it is fed again."""
        if name not in self._last:
            raise KeyError(name)
        self._lost.add(name)

    def check(self, t: float) -> WatchdogStatus:
        state, reasons = OK, []
        for name, spec in self.config.inputs.items():
            last, action = self._last[name], spec.on_stale
            if name in self._lost:
                why = f"{name}_lost"
            elif last is None:
                why, action = f"{name}_missing", spec.on_missing
            elif not math.isfinite(t) or t - last > spec.deadline_s:
                why = f"{name}_stale"
            elif last - t > self.config.max_clock_skew_s:
                why = f"{name}_clock_skew"
            else:
                continue
            reasons.append(why)
            if _SEVERITY[action] > _SEVERITY[state]:
                state = action
        return WatchdogStatus(state, tuple(reasons))
