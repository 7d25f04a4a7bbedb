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


def lower_own_priority(nice: int) -> bool:
    """Raise this process's nice value by ``nice`` and, when the process leads its own
    session (the supervisor starts every node so), that session's autogroup's too: with
    autogroups on, a nice value alone only ranks the tasks of one session, so a node in a
    session of its own would still get a full share against the others. True if the
    autogroup was lowered. Another session's autogroup (a process sharing its parent's) is
    left alone, since that would lower the parent as well."""
    os.nice(nice)
    if os.getsid(0) != os.getpid():
        return False
    try:
        current = int(AUTOGROUP.read_text().split()[-1])
        AUTOGROUP.write_text(f"{min(LOWEST_NICE, current + nice)}\n")
    except (OSError, ValueError, IndexError):  # a kernel without autogroups
        return False
    return True


def autogroup_nice(pid: int) -> int | None:
    """The nice value of ``pid``'s session (None without autogroups)."""
    try:
        return int(Path(f"/proc/{pid}/autogroup").read_text().split()[-1])
    except (OSError, ValueError, IndexError):
        return None
