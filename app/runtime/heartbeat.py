"""Node heartbeats over Zenoh, and the monitor that reads them with the liveliness tokens.

A node announces itself two ways. Its liveliness token (:func:`app.runtime.transport.declare_liveliness`,
``handover/<ns>/node/<node>``) lives as long as its Zenoh session: it vanishes when the
process dies or its session closes, but stays while a hung process keeps its session open.
Its heartbeat (:class:`HeartbeatPublisher`, ``handover/<ns>/heartbeat/<node>``) is a
:class:`app.runtime.messages.Heartbeat` every ``period_s``: it stops when the process freezes
(stopped, blocked while holding the GIL) or when the node stops beating, token or not.

:class:`HeartbeatMonitor` combines both per node into :func:`node_status`: ``alive`` (a
heartbeat within the timeout), ``stale`` (none within it, or none yet) or ``gone`` (the token
vanished). Beats are timed by the monitor's own monotonic clock at receipt, never by the
sender's clock, so clocks of other machines do not matter.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import socket
import threading
import time
from typing import Literal

import zenoh

from app.runtime import messages
from app.runtime.messages import Codec, Decoder, Header, topics

_log = logging.getLogger(__name__)

Status = Literal["alive", "stale", "gone"]
TokenState = Literal["unseen", "present", "vanished"]


def node_status(last_beat_s: float | None, token: TokenState, now_s: float, timeout_s: float) -> Status:
    """``gone`` once the node's liveliness token vanished (until it is declared again);
    otherwise ``alive`` if the last heartbeat arrived within ``timeout_s`` of ``now_s``
    (same clock), else ``stale``: a node never heard from is stale, not alive."""
    if token == "vanished":
        return "gone"
    if last_beat_s is not None and now_s - last_beat_s <= timeout_s:
        return "alive"
    return "stale"


class HeartbeatPublisher:
    """A daemon thread that publishes this process's :class:`app.runtime.messages.Heartbeat` on
    ``handover/<namespace>/heartbeat/<node>`` every ``period_s`` (the first at once) until
    :meth:`close`. ``uptime_s`` counts from construction, i.e. from the node's start."""

    def __init__(self, session: zenoh.Session, namespace: str, node: str, period_s: float = 0.2):
        if not period_s > 0:
            raise ValueError(f"heartbeat period_s must be > 0, got {period_s!r}")
        self.node = node
        self.period_s = period_s
        self.beats = 0
        self._host = socket.gethostname()
        self._started_s = time.monotonic()
        self._codec = Codec()
        self._publisher = session.declare_publisher(topics.heartbeat_key(namespace, node))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"heartbeat-{node}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            beat = messages.Heartbeat(
                header=Header(source=self.node, seq=self.beats, capture_time_s=time.time()),
                node=self.node, host=self._host, pid=os.getpid(),
                uptime_s=time.monotonic() - self._started_s, period_s=self.period_s,
            )
            try:
                self._publisher.put(self._codec.encode(beat))
            except zenoh.ZError:  # the session closed under us: nothing left to beat on
                return
            self.beats += 1
            if self._stop.wait(self.period_s):
                return

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=5.0)
        try:
            self._publisher.undeclare()
        except zenoh.ZError:  # the session may already be closed
            pass

    def __enter__(self) -> HeartbeatPublisher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclasses.dataclass(frozen=True)
class NodeSeen:
    """What a monitor has seen of one node: its last heartbeat, when that arrived
    (``time.monotonic()`` of the monitor) and its liveliness token."""

    beat: messages.Heartbeat | None = None
    beat_at_s: float | None = None
    token: TokenState = "unseen"


class HeartbeatMonitor:
    """Subscribes to every heartbeat (``handover/<ns>/heartbeat/*``) and every liveliness token
    (``handover/<ns>/node/*``, history included, so nodes up before the monitor count) of a
    namespace and answers per node :func:`node_status` with ``timeout_s``. Bad heartbeat
    payloads are dropped and counted by ``decoder``."""

    def __init__(self, session: zenoh.Session, namespace: str, timeout_s: float = 0.5):
        if not timeout_s > 0:
            raise ValueError(f"heartbeat monitor timeout_s must be > 0, got {timeout_s!r}")
        self.timeout_s = timeout_s
        self.decoder = Decoder(messages.Heartbeat)
        self._seen: dict[str, NodeSeen] = {}
        self._lock = threading.Lock()
        self._beats = session.declare_subscriber(topics.key(namespace, topics.HEARTBEAT) + "/*", self._on_beat)
        self._tokens = session.liveliness().declare_subscriber(
            topics.key(namespace, topics.NODE) + "/*", self._on_token, history=True
        )

    def _on_beat(self, sample) -> None:  # Zenoh callback thread
        beat = self.decoder.decode(sample.payload)
        if beat is None:
            return
        now = time.monotonic()
        with self._lock:
            self._seen[beat.node] = dataclasses.replace(self._seen.get(beat.node, NodeSeen()), beat=beat, beat_at_s=now)

    def _on_token(self, sample) -> None:  # Zenoh callback thread
        node = str(sample.key_expr).rsplit("/", 1)[-1]
        token: TokenState = "present" if sample.kind == zenoh.SampleKind.PUT else "vanished"
        if token == "vanished":
            _log.info("liveliness token of node %s vanished", node)
        with self._lock:
            self._seen[node] = dataclasses.replace(self._seen.get(node, NodeSeen()), token=token)

    def seen(self, node: str) -> NodeSeen:
        with self._lock:
            return self._seen.get(node, NodeSeen())

    def status(self, node: str, now_s: float | None = None) -> Status:
        seen = self.seen(node)
        now = time.monotonic() if now_s is None else now_s
        return node_status(seen.beat_at_s, seen.token, now, self.timeout_s)

    def statuses(self, now_s: float | None = None) -> dict[str, Status]:
        """Every node seen so far, by heartbeat or by token."""
        with self._lock:
            names = list(self._seen)
        return {name: self.status(name, now_s) for name in names}

    def close(self) -> None:
        for subscriber in (self._beats, self._tokens):
            try:
                subscriber.undeclare()
            except zenoh.ZError:  # the session may already be closed
                pass
