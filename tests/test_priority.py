"""Lower priority that holds under autogroups (app/priority.py), checked in child processes."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from app.priority import autogroup_nice

HAS_AUTOGROUP = autogroup_nice(os.getpid()) is not None
CHILD = "import os, sys, time; from app.priority import {fn}; {call}; print(os.getpid(), flush=True); time.sleep(30)"


def _child(call: str, fn: str, new_session: bool):
    child = subprocess.Popen([sys.executable, "-c", CHILD.format(fn=fn, call=call)], stdout=subprocess.PIPE, text=True,
                             start_new_session=new_session)
    pid = int(child.stdout.readline())
    return child, pid


@pytest.mark.skipif(not HAS_AUTOGROUP, reason="a kernel without autogroups")
def test_a_session_leader_lowers_its_session_too():
    child, pid = _child("lower_priority(10)", "lower_priority", new_session=True)
    try:
        assert os.getpriority(os.PRIO_PROCESS, pid) == os.getpriority(os.PRIO_PROCESS, 0) + 10
        assert autogroup_nice(pid) == os.getpriority(os.PRIO_PROCESS, pid)
    finally:
        child.kill()
        child.wait()


@pytest.mark.skipif(not HAS_AUTOGROUP, reason="a kernel without autogroups")
def test_a_process_in_its_parents_session_leaves_the_session_alone():
    before = autogroup_nice(os.getpid())
    child, pid = _child("lower_priority(10)", "lower_priority", new_session=False)
    try:
        assert os.getpriority(os.PRIO_PROCESS, pid) == os.getpriority(os.PRIO_PROCESS, 0) + 10
        assert autogroup_nice(os.getpid()) == before  # this test's own session is untouched
    finally:
        child.kill()
        child.wait()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux scheduling classes")
def test_an_idle_session_is_the_lowest_priority_there_is():
    child, pid = _child("idle_session()", "idle_session", new_session=True)
    try:
        assert os.sched_getscheduler(pid) == os.SCHED_IDLE
        assert os.getpriority(os.PRIO_PROCESS, pid) == 19
        if HAS_AUTOGROUP:
            assert autogroup_nice(pid) == 19
    finally:
        child.kill()
        child.wait()
