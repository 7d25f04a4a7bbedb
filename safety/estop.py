"""Latched emergency stop: once engaged it stays engaged until an explicit reset.

Engaging while engaged keeps the first reason (the cause, not the echo). A reset needs
the explicit reset command (:data:`RESET_COMMAND`, e.g. from a ``control/session``
message); anything else leaves the latch engaged. Thread-safe.
"""

from __future__ import annotations

import threading

RESET_COMMAND = "estop_reset"


class EStopLatch:
    def __init__(self, reset_command: str = RESET_COMMAND):
        self._reset_command = reset_command
        self._lock = threading.Lock()
        self._engaged = False
        self._reason: str | None = None
        self._engaged_at: float | None = None
        self.engage_count = 0

    def engage(self, reason: str, t: float | None = None) -> None:
        with self._lock:
            self.engage_count += 1
            if not self._engaged:
                self._engaged = True
                self._reason = str(reason) or "estop"
                self._engaged_at = t

    @property
    def is_engaged(self) -> bool:
        return self._engaged

    @property
    def reason(self) -> str | None:
        return self._reason

    @property
    def engaged_at(self) -> float | None:
        return self._engaged_at

    def reset(self, command: str) -> bool:
        """Release the latch only for the exact reset command; True when released."""
        with self._lock:
            if not self._engaged or command != self._reset_command:
                return False
            self._engaged, self._reason, self._engaged_at = False, None, None
            return True
