"""The browser bench's plumbing (the bench itself is `handover bench pipeline --browsers 2`)."""

from __future__ import annotations

import os
import time

import psutil
import pytest

from app.bench.browsers import (
    LATENCY,
    bench_pipeline_browsers,
    busy_loops,
    headless_chromium,
    listening_endpoint,
    watched_by_streams,
)
from app.bench.stages import bench_pipeline_stages
from app.runtime.priority import autogroup_nice
from app.runtime.transport import TransportConfig, free_loopback_port, open_session


def test_listening_endpoint_is_where_the_peers_joined():
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    hub = open_session(TransportConfig(listen=(endpoint,)))
    peers = [open_session(TransportConfig(listen=(), connect=(endpoint,))) for _ in range(2)]
    try:
        deadline = time.monotonic() + 10
        while len(list(hub.info.links())) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert listening_endpoint(hub) == endpoint
    finally:
        for s in (*peers, hub):
            s.close()


def test_no_links_is_a_clear_error():
    session = open_session(TransportConfig())
    try:
        with pytest.raises(RuntimeError, match="one local endpoint, got \\[\\]"):
            listening_endpoint(session)
    finally:
        session.close()


def test_bad_counts_are_refused():
    with pytest.raises(ValueError, match="browsers and rounds must be >= 1"):
        bench_pipeline_browsers(browsers=0)


@pytest.mark.slow
def test_websocket_viewers_receive_the_dashboard_stream():
    record: dict = {}
    result = bench_pipeline_stages(frames=60, watchers=lambda s, ns: watched_by_streams(s, ns, 2, record))
    assert result[LATENCY]["n"] > 30  # the pipeline ran while watched
    assert record["viewer_kbps"] > 10.0  # each viewer got the live scene, not just the first push
    assert 0.0 < record["watch_cpu_cores"] < 2.0


@pytest.mark.slow
@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux scheduling classes")
def test_busy_loops_spin_at_the_idle_priority_and_stop():
    record: dict = {}
    with busy_loops(2, record) as pids:
        loops = [psutil.Process(pid) for pid in pids]
        assert len(loops) == 2
        assert {os.sched_getscheduler(p.pid) for p in loops} == {os.SCHED_IDLE}
        assert {autogroup_nice(p.pid) for p in loops} <= {None, 19}
        time.sleep(0.5)
    assert record["watch_cpu_cores"] > 0.2  # they spun, on however few cores the machine spares
    assert not any(p.is_running() and p.status() != psutil.STATUS_ZOMBIE for p in loops)


def _scheduling_classes(driver) -> list[int]:
    """The scheduling class of every live thread the driver started (processes and threads come
    and go: one listed as a child may have exited before its threads are read)."""
    classes = []
    for process in psutil.Process(driver.service.process.pid).children(recursive=True):
        try:
            threads = process.threads()
        except psutil.NoSuchProcess:
            continue
        for thread in threads:
            try:
                classes.append(os.sched_getscheduler(thread.id))
            except ProcessLookupError:
                pass
    return classes


@pytest.mark.slow
@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux scheduling classes")
def test_idle_browsers_keep_every_thread_in_the_idle_class():
    """Chromium run as root sets its compositor and IO threads to nice -8 itself (so nice 19 on
    its processes never held): the idle class must hold for every thread it starts, in a
    session of its own at nice 19."""
    with headless_chromium(priority="idle") as driver:
        driver.get("data:text/html,<canvas></canvas>")
        classes = _scheduling_classes(driver)
        assert len(classes) > 10  # browser, GPU and renderer processes with their threads
        assert set(classes) == {os.SCHED_IDLE}
        session = autogroup_nice(driver.service.process.pid)
        assert session in (None, 19)  # None: a kernel without autogroups
    with headless_chromium(priority="normal") as driver:
        driver.get("data:text/html,<canvas></canvas>")
        assert os.SCHED_IDLE not in _scheduling_classes(driver)


def test_an_unknown_browser_priority_is_refused():
    with pytest.raises(ValueError, match="browser priority must be one of"):
        with headless_chromium(priority="low"):
            pass
