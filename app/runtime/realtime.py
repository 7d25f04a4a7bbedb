"""Trials through the live pipeline: ``handover trials --mode realtime``.

The perception, policy and safety nodes run as supervised processes (app/runtime/supervisor.py)
connected over Zenoh on loopback; the simulator node runs in this process, plays each trial
in wall-clock time and judges it. Only the simulator's side differs from ``handover run``:
it works through a given list of trials and returns their results.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Callable, Iterable, Iterator

from app.nodes.sim_node import SimNode, SimNodeConfig
from app.policies import PRIVILEGED_POLICIES
from app.runtime.graph import pipeline_specs
from app.runtime.heartbeat import HeartbeatMonitor
from app.runtime.supervisor import Supervisor, SupervisorConfig
from app.runtime.transport import TransportConfig, free_loopback_port, open_session
from core.interface import Policy
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialResult

_log = logging.getLogger(__name__)

def wait_alive(monitor: HeartbeatMonitor, names: Iterable[str], timeout_s: float) -> None:
    names = list(names)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        statuses = monitor.statuses()
        if all(statuses.get(n) == "alive" for n in names):
            return
        time.sleep(0.05)
    raise RuntimeError(f"nodes not alive after {timeout_s:.0f} s: "
                       f"{ {n: monitor.statuses().get(n, 'unseen') for n in names} }")


@contextlib.contextmanager
def live_pipeline(policy: str, *, namespace: str | None = None, config_file: Path | None = None,
                  supervisor: SupervisorConfig = SupervisorConfig(), startup_timeout_s: float = 60.0) -> Iterator[tuple]:
    """The pipeline nodes running and alive: yields ``(session, namespace)`` for the simulator."""
    namespace = namespace or f"rt{uuid.uuid4().hex[:8]}"
    port = free_loopback_port()
    transport = TransportConfig(listen=(f"tcp/127.0.0.1:{port}",), namespace=namespace)
    session_dir = Path(tempfile.mkdtemp(prefix=f"handover-{namespace}-"))  # the safety node's e-stop latch
    specs = pipeline_specs(policy, f"tcp/127.0.0.1:{port}", namespace, config_file, session_dir / "estop_latch.json")
    session = open_session(transport)
    monitor = HeartbeatMonitor(session, namespace, timeout_s=supervisor.stale_after_s)
    stop = threading.Event()
    status: list[int] = []
    thread = threading.Thread(target=lambda: status.append(Supervisor(specs, supervisor, monitor).run(stop)),
                              name="supervisor", daemon=True)
    thread.start()
    try:
        wait_alive(monitor, [s.name for s in specs], startup_timeout_s)
        yield session, namespace
    finally:
        stop.set()
        thread.join(timeout=supervisor.stop_timeout_s * 2 + 5)
        monitor.close()
        session.close()
        shutil.rmtree(session_dir, ignore_errors=True)
    if status and status[0] != 0:
        raise RuntimeError("a pipeline node kept failing; see the log above")


def run_realtime_trials(keys: list[TrialKey], policy: str, make_policy: Callable[[], Policy],
                        trial_config: TrialConfig = TrialConfig(), *, config_file: Path | None = None,
                        on_result: Callable[[TrialResult], None] | None = None,
                        sim_config: SimNodeConfig = SimNodeConfig()) -> tuple[list[TrialResult], dict]:
    """Each trial through the live pipeline, one after another; returns the results and the
    simulator node's stats (latencies per stage, overruns)."""
    with live_pipeline(policy, config_file=config_file) as (session, namespace):
        sim = SimNode(session, namespace, trial_config, policy_name=policy, session_uid=uuid.uuid4().hex[:12],
                      privileged_policy=make_policy if policy in PRIVILEGED_POLICIES else None, config=sim_config)
        try:
            results = sim.run_trials(keys, on_result=on_result)
        finally:
            sim.close()
        return results, sim.stats()
