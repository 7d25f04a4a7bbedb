"""Latched emergency stop: once engaged it stays engaged until an explicit reset.

Engaging while engaged keeps the first reason (the cause, not the echo). A reset needs
the explicit reset command (:data:`RESET_COMMAND`, e.g. from a ``control/session``
message); anything else leaves the latch engaged. Thread-safe.

With a ``state_file`` the latch survives its process: every engage and reset is written there
atomically as it happens (under the latch's lock), and a latch built on an existing file starts
as the file says. A safety node the supervisor restarts after a crash therefore comes back
engaged if the e-stop was engaged, and a reset still needs the explicit command.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

RESET_COMMAND = "estop_reset"


class EStopLatch:
    def __init__(self, reset_command: str = RESET_COMMAND, state_file: Path | None = None):
        self._reset_command = reset_command
        self._lock = threading.Lock()
        self._engaged = False
        self._reason: str | None = None
        self._engaged_at: float | None = None
        self.engage_count = 0
        self._state_file = None if state_file is None else Path(state_file)
        if self._state_file is not None and self._state_file.exists():
            stored = json.loads(self._state_file.read_text())
            if stored.get("engaged"):
                self._engaged, self._reason, self._engaged_at = True, str(stored.get("reason") or "estop"), stored.get("t")

    def _store(self) -> None:
        if self._state_file is None:
            return
        self._state_file.parent.mkdir(parents=True, exist_ok=True)
        tmp = self._state_file.with_name(f".{self._state_file.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"engaged": self._engaged, "reason": self._reason, "t": self._engaged_at}))
        tmp.replace(self._state_file)

    def engage(self, reason: str, t: float | None = None) -> None:
        with self._lock:
            self.engage_count += 1
            if not self._engaged:
                self._engaged = True
                self._reason = str(reason) or "estop"
                self._engaged_at = t
                self._store()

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
            self._store()
            return True
