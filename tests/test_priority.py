"""The lowest priority for a child and all it starts (app/priority.py), checked in a child."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from app.priority import LOWEST_NICE, autogroup_nice, idle_session, lower_own_priority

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


LOWERED = ("import os, sys, time; from app.priority import lower_own_priority; "
           "print(os.getpid(), lower_own_priority(10), flush=True); time.sleep(30)")


@pytest.mark.parametrize("own_session", [True, False])
def test_a_node_lowers_its_own_sessions_priority_and_never_its_parents(own_session):
    before = autogroup_nice(os.getpid())
    child = subprocess.Popen([sys.executable, "-c", LOWERED], stdout=subprocess.PIPE, text=True,
                             start_new_session=own_session)
    try:
        pid, lowered = child.stdout.readline().split()
        pid = int(pid)
        assert os.getpriority(os.PRIO_PROCESS, pid) == os.getpriority(os.PRIO_PROCESS, 0) + 10
        assert autogroup_nice(os.getpid()) == before  # this test's session keeps its priority
        if before is not None and own_session:  # autogroups: the node's session yields too
            assert lowered == "True" and autogroup_nice(pid) == 10
        else:
            assert lowered == "False"
    finally:
        child.kill()
        child.wait()
