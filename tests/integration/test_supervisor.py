"""Supervisor: the restart and hang rules, then real child processes (tests/heartbeat_child.py)
heartbeating over real Zenoh sessions on loopback, killed, hung, crashing, and a supervisor
process stopped by SIGINT or killed outright."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from app.runtime.heartbeat import HeartbeatMonitor
from app.runtime.supervisor import NodeSpec, Supervisor, SupervisorConfig, describe_exit, hang_reason, restart_delay
from app.runtime.transport import TransportConfig, free_loopback_port, open_session

NS = "pytest-supervisor"
CHILD = str(Path(__file__).resolve().parent / "heartbeat_child.py")
TIMEOUT_S = 30.0  # generous: children import numpy and zenoh on a shared, busy machine
FAST = SupervisorConfig(stale_after_s=0.3, hung_after_s=1.5, startup_timeout_s=TIMEOUT_S,
                        backoff_initial_s=0.05, backoff_max_s=0.2, stop_timeout_s=2.0)


# --- the rules -------------------------------------------------------------------------------

def test_restart_delay_doubles_within_the_window_then_gives_up():
    config = SupervisorConfig(max_restarts=3, restart_window_s=60.0, backoff_initial_s=0.5, backoff_max_s=1.5)
    assert restart_delay([], 100.0, config) == 0.5
    assert restart_delay([90.0], 100.0, config) == 1.0
    assert restart_delay([90.0, 95.0], 100.0, config) == 1.5  # capped
    assert restart_delay([90.0, 95.0, 99.0], 100.0, config) is None
    assert restart_delay([10.0, 20.0, 99.0], 100.0, config) == 1.0  # the old ones left the window
    assert restart_delay([], 0.0, SupervisorConfig(max_restarts=0)) is None


def test_hang_reason():
    config = SupervisorConfig(hung_after_s=2.0, startup_timeout_s=10.0)
    assert hang_reason(now_s=105.0, started_s=100.0, last_beat_s=None, config=config) is None  # still starting
    assert "within 10 s of its start" in hang_reason(now_s=111.0, started_s=100.0, last_beat_s=None, config=config)
    assert hang_reason(now_s=111.0, started_s=100.0, last_beat_s=110.0, config=config) is None
    assert "no heartbeat for 3.0 s" in hang_reason(now_s=113.0, started_s=100.0, last_beat_s=110.0, config=config)


def test_describe_exit():
    assert describe_exit(3) == "exited with status 3"
    assert describe_exit(-9) == "killed by SIGKILL"


@pytest.mark.parametrize("kwargs, match", [
    ({"max_restarts": -1}, "max_restarts"),
    ({"node_math_threads": 0}, "node_math_threads must be an integer >= 1"),
    ({"hung_after_s": 0.0}, "hung_after_s"),
    ({"stale_after_s": 1.0, "hung_after_s": 0.5}, "must be >= stale_after_s"),
    ({"backoff_initial_s": 2.0, "backoff_max_s": 1.0}, "backoff_max_s"),
])
def test_bad_config_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SupervisorConfig(**kwargs)


def test_bad_specs_are_refused():
    with pytest.raises(ValueError, match="argv"):
        NodeSpec("camera", "python -m camera")
    with pytest.raises(ValueError, match="node name"):
        NodeSpec("cam/era", ("python",))
    with pytest.raises(ValueError, match="unique"):
        Supervisor([NodeSpec("a", ("true",)), NodeSpec("a", ("true",))], FAST, monitor=None)


# --- real processes --------------------------------------------------------------------------

def child_argv(name: str, endpoint: str, *extra: str) -> tuple[str, ...]:
    return (sys.executable, CHILD, "--name", name, "--connect", endpoint, "--namespace", NS, *extra)


def running(pid: int) -> bool:
    """Alive and not a zombie (an orphan's zombie lingers where nobody reaps it)."""
    try:
        os.kill(pid, 0)
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (ProcessLookupError, FileNotFoundError):
        return False


def wait_for(condition, what: str, timeout_s: float = TIMEOUT_S):
    deadline = time.monotonic() + timeout_s
    while not (value := condition()):
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)
    return value


def beating_pid(supervisor: Supervisor, monitor: HeartbeatMonitor, name: str) -> int | None:
    """The node's current pid once that very process heartbeats."""
    pid = supervisor.pids()[name]
    seen = monitor.seen(name)
    if pid is not None and seen.beat is not None and seen.beat.pid == pid and monitor.status(name) == "alive":
        return pid
    return None


def started_pids(caplog, name: str) -> list[int]:
    return [r.args[1] for r in caplog.records if r.msg.startswith("started %s") and r.args[0] == name]


@contextlib.contextmanager
def supervising(specs, config: SupervisorConfig, endpoint: str):
    """A supervisor running in a thread of this process, with its own listening session."""
    session = open_session(TransportConfig(listen=(endpoint,), namespace=NS))
    monitor = HeartbeatMonitor(session, NS, timeout_s=config.stale_after_s)
    supervisor = Supervisor(specs, config, monitor)
    stop = threading.Event()
    result = {}
    thread = threading.Thread(target=lambda: result.update(rc=supervisor.run(stop)))
    thread.start()
    try:
        yield supervisor, monitor
    finally:
        stop.set()
        thread.join(timeout=TIMEOUT_S)
        monitor.close()
        session.close()
    assert not thread.is_alive()
    assert result["rc"] == 0


@pytest.fixture
def endpoint():
    return f"tcp/127.0.0.1:{free_loopback_port()}"


@pytest.fixture(autouse=True)
def supervisor_logs(caplog):
    caplog.set_level(logging.INFO, logger="app.runtime.supervisor")
    return caplog


def test_a_killed_node_is_restarted(endpoint, caplog):
    with supervising([NodeSpec("camera", child_argv("camera", endpoint))], FAST, endpoint) as (supervisor, monitor):
        first = wait_for(lambda: beating_pid(supervisor, monitor, "camera"), "the camera's heartbeat")
        os.kill(first, signal.SIGKILL)
        second = wait_for(lambda: (pid := beating_pid(supervisor, monitor, "camera")) != first and pid,
                          "the restarted camera's heartbeat")
        assert not running(first)
        assert supervisor.starts() == {"camera": 2}
    assert started_pids(caplog, "camera") == [first, second]
    assert f"camera (pid {first}) killed by SIGKILL" in caplog.text
    assert "restarting camera in 0.05 s (restart 1 of 3" in caplog.text
    assert not running(second)


def test_a_hung_node_is_killed_and_restarted(endpoint, caplog):
    spec = NodeSpec("policy", child_argv("policy", endpoint, "--hang-after-s", "1.0"))
    with supervising([spec], FAST, endpoint) as (supervisor, monitor):
        first = wait_for(lambda: beating_pid(supervisor, monitor, "policy"), "the policy's heartbeat")
        wait_for(lambda: monitor.status("policy") == "stale", "the policy to stop heartbeating")
        assert running(first)  # hung, not dead: only the heartbeat tells
        second = wait_for(lambda: (pid := beating_pid(supervisor, monitor, "policy")) != first and pid,
                          "the restarted policy's heartbeat")
        assert not running(first)
    assert f"policy (pid {first}) hung (no heartbeat for" in caplog.text
    assert "liveliness token present), killed with SIGKILL" in caplog.text
    assert started_pids(caplog, "policy")[:2] == [first, second]


def test_gives_up_after_the_restart_limit_and_stops_the_rest(endpoint, caplog):
    config = SupervisorConfig(**{**FAST.__dict__, "max_restarts": 2})
    specs = [NodeSpec("crasher", (sys.executable, "-c", "import sys; sys.exit(3)")),
             NodeSpec("camera", child_argv("camera", endpoint))]
    session = open_session(TransportConfig(listen=(endpoint,), namespace=NS))
    try:
        monitor = HeartbeatMonitor(session, NS)
        supervisor = Supervisor(specs, config, monitor)
        assert supervisor.run(threading.Event()) == 1
        monitor.close()
    finally:
        session.close()
    assert supervisor.starts() == {"crasher": 3, "camera": 1}
    assert caplog.text.count(") exited with status 3") == 3
    assert "giving up: crasher died again after 2 restarts within 60 s" in caplog.text
    assert "restarting crasher in 0.05 s" in caplog.text and "restarting crasher in 0.10 s" in caplog.text
    [camera] = started_pids(caplog, "camera")
    assert not running(camera)
    assert supervisor.pids() == {"crasher": None, "camera": None}


SUPERVISOR_MAIN = """
import json, logging, sys
from app.runtime.supervisor import NodeSpec, SupervisorConfig, run_supervised
from app.runtime.transport import TransportConfig
logging.basicConfig(level=logging.INFO, format="%(name)s %(message)s")
specs = [NodeSpec(name, tuple(argv)) for name, argv in json.loads(sys.argv[1])]
config = SupervisorConfig(stale_after_s=0.3, hung_after_s=5.0, startup_timeout_s=30.0, stop_timeout_s=1.0)
sys.exit(run_supervised(specs, config, TransportConfig(listen=(sys.argv[2],), namespace=sys.argv[3])))
"""


@contextlib.contextmanager
def supervisor_process(endpoint: str):
    """A supervisor process with two heartbeating nodes, one of which ignores SIGTERM; yields
    the process and the nodes' pids, read from their heartbeats by a session of this test."""
    names = ("camera", "robot")
    specs = [("camera", child_argv("camera", endpoint)), ("robot", child_argv("robot", endpoint, "--ignore-sigterm"))]
    proc = subprocess.Popen([sys.executable, "-c", SUPERVISOR_MAIN, json.dumps(specs), endpoint, NS],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    session = open_session(TransportConfig(listen=(), connect=(endpoint,), namespace=NS))
    monitor = HeartbeatMonitor(session, NS, timeout_s=0.3)
    pids: list[int] = []
    try:
        wait_for(lambda: all(monitor.status(n) == "alive" for n in names), "both nodes' heartbeats")
        pids = [monitor.seen(n).beat.pid for n in names]
        assert all(running(pid) for pid in pids)
        yield proc, pids
    finally:
        monitor.close()
        session.close()
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=TIMEOUT_S)
        for pid in pids:  # never leave a child behind, whatever failed
            if running(pid):
                os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize("threads", [1, 2])
def test_nodes_start_with_the_configured_math_threads(endpoint, tmp_path, threads):
    report = tmp_path / "threads.json"
    spec = NodeSpec("policy", child_argv("policy", endpoint, "--report-threads", str(report)))
    config = SupervisorConfig(**{**FAST.__dict__, "node_math_threads": threads})
    with supervising([spec], config, endpoint) as (supervisor, monitor):
        wait_for(report.exists, "the node's thread report")
    assert json.loads(report.read_text()) == {"torch": threads, "OMP_NUM_THREADS": str(threads)}


def test_sigint_to_the_supervisor_stops_every_node(endpoint):
    with supervisor_process(endpoint) as (proc, pids):
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15.0)
        assert proc.returncode == 0, out
        assert not any(running(pid) for pid in pids)
        assert "stop requested" in out
        assert "camera (pid %d) stopped: exited with status 0" % pids[0] in out
        assert "robot (pid %d) still running 1 s after SIGTERM: SIGKILL" % pids[1] in out


def test_nodes_of_a_killed_supervisor_exit_by_themselves(endpoint):
    with supervisor_process(endpoint) as (proc, pids):
        proc.kill()  # no shutdown runs: the nodes see their stdin close
        proc.wait(timeout=TIMEOUT_S)
        wait_for(lambda: not any(running(pid) for pid in pids), "the orphaned nodes to exit", timeout_s=10.0)
