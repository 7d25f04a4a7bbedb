"""``handover replay``: a recorded session's raw streams republished over Zenoh in their
recorded timing, so a perception or policy node, the dashboard or a recorder can be fed
from a file as from a live session.

Each message goes out on ``handover/<namespace>/<topic>`` with the exact payload recorded,
at its receive time's offset from the first message divided by ``speed``. The schedule is
kept against a monotonic clock from the start (a late message does not delay the ones
after it); trial events block rather than drop under congestion, as in the live sim node.
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path
from typing import Callable, Iterable, Sequence

import zenoh

from app.recording.mcap_io import RecordedMessage, RecordingReader
from app.runtime.heartbeat import HeartbeatMonitor
from app.runtime.messages import topics
from app.runtime.node import undeclare_all
from app.runtime.transport import TransportConfig, open_session


def check_replay_topics(names: Sequence[str]) -> tuple[str, ...]:
    unknown = [n for n in names if n not in topics.TYPES]
    if unknown:
        raise ValueError(f"unknown topic {', '.join(map(repr, unknown))}; recorded topics are: "
                         f"{', '.join(topics.TYPES)}")
    return tuple(names)


def replay_messages(messages: Iterable[RecordedMessage], publish: Callable[[str, bytes], None], *,
                    speed: float = 1.0, clock: Callable[[], float] = time.monotonic,
                    sleep: Callable[[float], None] = time.sleep, stop: Callable[[], bool] = lambda: False,
                    max_lag_s: float = 0.5) -> Counter:
    """Publish each message (``publish(topic, payload)``) at ``(log_time - first log_time) /
    speed`` after the first; returns the count per topic. ``stop()`` ends it early. A replay
    held up by more than ``max_lag_s`` (its process paused, e.g. with SIGSTOP while a
    screenshot is taken) goes on from there at the recorded spacing instead of catching up in
    a burst."""
    if not speed > 0:
        raise ValueError(f"replay speed must be > 0, got {speed!r}")
    sent: Counter = Counter()
    first_ns = start_s = None
    for msg in messages:
        if first_ns is None:
            first_ns, start_s = msg.log_time_ns, clock()
        due_s = start_s + (msg.log_time_ns - first_ns) / 1e9 / speed
        if (lag_s := clock() - due_s) > max_lag_s:
            start_s += lag_s
            due_s += lag_s
        while not stop() and (wait_s := due_s - clock()) > 0:
            sleep(min(wait_s, 0.1))  # short naps so a stop is seen soon
        if stop():
            break
        publish(msg.topic, msg.payload)
        sent[msg.topic] += 1
    return sent


def wait_for_nodes(session, namespace: str, nodes: Sequence[str], timeout_s: float) -> None:
    """Block until every node in ``nodes`` is alive (heartbeat and token), or raise TimeoutError."""
    monitor = HeartbeatMonitor(session, namespace)
    try:
        deadline = time.monotonic() + timeout_s
        while (missing := [n for n in nodes if monitor.status(n) != "alive"]):
            if time.monotonic() >= deadline:
                raise TimeoutError(f"nodes {', '.join(missing)} did not come up within {timeout_s:g} s")
            time.sleep(0.05)
    finally:
        monitor.close()


def run_replay(path: str | Path, transport: TransportConfig = TransportConfig(), *, speed: float = 1.0,
               only: Sequence[str] = (), wait_for: Sequence[str] = (), wait_timeout_s: float = 30.0,
               stop: Callable[[], bool] = lambda: False) -> dict:
    """Replay the raw streams of ``path`` (only the topics in ``only``, if any) once the nodes
    in ``wait_for`` are alive; returns what was sent and whether the file was complete."""
    reader = RecordingReader(path)
    wanted = check_replay_topics(only) or None
    session = open_session(transport)
    publishers: dict = {}

    def publish(topic: str, payload: bytes) -> None:
        if topic not in publishers:
            congestion = zenoh.CongestionControl.BLOCK if topic == topics.TRIAL_EVENT else zenoh.CongestionControl.DROP
            publishers[topic] = session.declare_publisher(topics.key(transport.namespace, topic),
                                                          congestion_control=congestion)
        publishers[topic].put(payload)

    try:
        wait_for_nodes(session, transport.namespace, wait_for, wait_timeout_s)
        sent = replay_messages(reader.messages(wanted), publish, speed=speed, stop=stop)
    finally:
        undeclare_all(*publishers.values())
        session.close()
    return {"sent": dict(sent), "messages": sum(sent.values()), "complete": reader.complete,
            "recorded_namespace": reader.metadata.get("namespace")}
