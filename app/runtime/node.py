"""What every node process shares: the session, liveliness, heartbeat, signals and shutdown.

A node object is built on an open session (``make_node(session, namespace)``) and has
``close()`` and ``stats()``; :func:`run_node` runs it until SIGINT/SIGTERM, a stop event or a
duration, announcing it with a liveliness token and a heartbeat while it runs. The work of
every node is a pure step function in its own module; this shell only keeps it alive.

:class:`Inbox` is the hand-over from Zenoh's callback thread to a node's worker thread: a
bounded queue that drops the oldest message when full (counted), so a slow step never
builds up latency and a callback never blocks.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from typing import Callable, Protocol

from app.runtime.heartbeat import HeartbeatPublisher
from app.runtime.messages import Decoder, Message
from app.runtime.supervisor import exit_with_supervisor
from app.runtime.transport import TransportConfig, declare_liveliness, open_session

_log = logging.getLogger(__name__)


class Node(Protocol):
    def close(self) -> None: ...

    def stats(self) -> dict: ...


class Inbox:
    """Decoded messages of one type from a subscriber callback, for a worker thread."""

    def __init__(self, message_type: type[Message], size: int = 4):
        self.decoder = Decoder(message_type)
        self.overflow = 0
        self._queue: queue.Queue = queue.Queue(maxsize=size)

    def on_sample(self, sample) -> None:  # Zenoh callback thread: decode and hand over only
        msg = self.decoder.decode(sample.payload)
        if msg is not None:
            self.put(msg)

    def put(self, msg) -> None:
        while True:
            try:
                self._queue.put_nowait(msg)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.overflow += 1
                except queue.Empty:
                    pass

    def get(self, timeout_s: float):
        """The oldest waiting message, or ``None`` after ``timeout_s``."""
        try:
            return self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def get_nowait(self):
        return self.get(0.0) if not self._queue.empty() else None

    def counters(self) -> dict:
        return {"decoder": dict(self.decoder.counters), "overflow": self.overflow}


def undeclare_all(*entities) -> None:
    """Undeclare subscribers, publishers and tokens; the session may already be closed."""
    for entity in entities:
        try:
            entity.undeclare()
        except Exception:
            pass


def run_node(name: str, make_node: Callable[[object, str], Node], transport: TransportConfig = TransportConfig(),
             *, duration_s: float | None = None, stop_event=None, ready_event=None, result_queue=None,
             heartbeat_period_s: float = 0.2) -> dict:
    """Blocking entry point of a node process: open the session, build the node, announce it
    (liveliness token ``node/<name>`` and heartbeat), run until ``stop_event`` is set,
    SIGINT/SIGTERM arrives or ``duration_s`` passes, then close everything.

    ``ready_event`` (e.g. a ``multiprocessing.Event``) is set once the node is built; the final
    ``stats()`` are returned and, if given, put on ``result_queue``. A node run by the
    supervisor also stops when the supervisor dies.
    """
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
        exit_with_supervisor()
    session = open_session(transport)
    stats: dict = {}
    try:
        node = make_node(session, transport.namespace)
        token = declare_liveliness(session, transport.namespace, name)
        beat = HeartbeatPublisher(session, transport.namespace, name, heartbeat_period_s)
        try:
            if ready_event is not None:
                ready_event.set()
            deadline = None if duration_s is None else time.monotonic() + duration_s
            while not stop.is_set():
                if stop_event is not None and stop_event.is_set():
                    break
                if deadline is not None and time.monotonic() >= deadline:
                    break
                stop.wait(0.05)
        finally:
            beat.close()
            undeclare_all(token)
            node.close()
            stats = node.stats()
    finally:
        session.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if result_queue is not None:
        result_queue.put(stats)
    return stats
