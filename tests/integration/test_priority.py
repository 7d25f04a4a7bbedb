"""The lowest priority for a child and all it starts (app/runtime/priority.py), checked in a child."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from app.runtime.priority import LOWEST_NICE, autogroup_nice, idle_session

CHILD = "import os, time; print(os.getpid(), flush=True); time.sleep(30)"


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux scheduling classes")
def test_an_idle_session_is_the_lowest_priority_there_is():
    before = autogroup_nice(os.getpid())
    child = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, text=True,
                             start_new_session=True, preexec_fn=idle_session)
    try:
        pid = int(child.stdout.readline())
        assert os.sched_getscheduler(pid) == os.SCHED_IDLE
        assert os.getpriority(os.PRIO_PROCESS, pid) == LOWEST_NICE
        if before is not None:  # a kernel with autogroups: the child's session, not this one's
            assert autogroup_nice(pid) == LOWEST_NICE and autogroup_nice(os.getpid()) == before
    finally:
        child.kill()
        child.wait()
