"""Lower CPU priority that holds under Linux's autogroup scheduling.

With autogroups on (``/proc/sys/kernel/sched_autogroup_enabled``, the default of desktop
and many server kernels) the scheduler first shares the CPU fairly between sessions, and a
nice value or scheduling class only counts among the tasks of one session. The supervisor
starts every node in a session of its own, so a dashboard at nice 10 still got a full
session's share against each pipeline node; and the session's own nice value must be lowered
too (``/proc/self/autogroup``), which only a process that leads its session may do without
lowering its siblings.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

AUTOGROUP = Path("/proc/self/autogroup")


def lower_priority(nice: int) -> None:
    """This process's nice value +``nice`` (its threads started later inherit it), and its
    session's to the same value when it leads one."""
    os.nice(nice)
    if os.getsid(0) == os.getpid():
        with contextlib.suppress(OSError):  # a kernel without autogroups
            AUTOGROUP.write_text(f"{os.getpriority(os.PRIO_PROCESS, 0)}\n")


def idle_session() -> None:
    """For a child started in a session of its own, before it runs: the lowest priority
    there is, for it and everything it starts (the SCHED_IDLE class, in which a thread's own
    nice has no effect, in a session at nice 19)."""
    lower_priority(19)
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


def autogroup_nice(pid: int) -> int | None:
    """The nice value of ``pid``'s session (None without autogroups)."""
    try:
        return int(Path(f"/proc/{pid}/autogroup").read_text().split()[-1])
    except (OSError, ValueError, IndexError):
        return None
