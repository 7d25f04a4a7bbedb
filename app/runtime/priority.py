"""The lowest CPU priority there is, for a child process and everything it starts.

With autogroups on (``/proc/sys/kernel/sched_autogroup_enabled``, the default of desktop
and many server kernels) the scheduler first shares the CPU fairly between sessions, and a
nice value or scheduling class only counts among the tasks of one session: the child gets a
session of its own (``start_new_session``) whose nice value is lowered too
(``/proc/self/autogroup``).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

AUTOGROUP = Path("/proc/self/autogroup")
LOWEST_NICE = 19


def idle_session() -> None:
    """``preexec_fn`` of a child started with ``start_new_session``: nice 19 for it and its
    session, in the SCHED_IDLE class (in which a thread's own nice has no effect), all of
    which what it starts inherits."""
    os.nice(LOWEST_NICE)
    with contextlib.suppress(OSError):  # a kernel without autogroups
        AUTOGROUP.write_text(f"{LOWEST_NICE}\n")
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


def enter_idle_session() -> None:
    """This process, already running, into a session of its own at the lowest priority, as
    :func:`idle_session` puts a child started with ``start_new_session``."""
    os.setsid()
    idle_session()


def autogroup_nice(pid: int) -> int | None:
    """The nice value of ``pid``'s session (None without autogroups)."""
    try:
        return int(Path(f"/proc/{pid}/autogroup").read_text().split()[-1])
    except (OSError, ValueError, IndexError):
        return None
