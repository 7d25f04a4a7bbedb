"""Session MCAP recorder node: every pipeline topic in, one MCAP file out (app/recording/mcap_io.py).

Zenoh's callback threads only stamp the receive time and queue the payload (raw inputs of the
node runtime, app/runtime/node.py); the worker thread owns the writer, so the file is written
in receive order. The queue is unbounded and drained on close: the recording is the record of
the session and drops nothing (writing is compression and a buffered write, far below the
streams' rate). The file is ``--out`` or, if that exists
(a supervisor restarting a killed recorder), the next free ``stem.N.mcap`` beside it.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

from app.recording.mcap_io import McapConfig, SessionMcapWriter, next_free_path
from app.runtime.node import Event, Node, run_node
from app.runtime.transport import TransportConfig

_log = logging.getLogger(__name__)

NODE_NAME = "mcap"


class McapNode(Node):
    """Writes every message of the graph's topics, as received, into the MCAP file at ``out``."""

    name = NODE_NAME
    drain_on_close = True
    join_timeout_s = None

    def __init__(self, session, namespace: str, out: str | Path, config: McapConfig = McapConfig()):
        # between messages, a tick ends a chunk that is old enough
        super().__init__(session, namespace, queue_size=None, tick_s=config.flush_interval_s / 4)
        self.path = next_free_path(Path(out))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = SessionMcapWriter(self.path, config, namespace=namespace)
        self._stats_lock = threading.Lock()
        for topic in self.decl.subscribes:
            self.subscribe(topic, raw=True)
        self.start()
        _log.info("recording %s to %s", ", ".join(self.decl.subscribes), self.path)

    def step(self, event: Event) -> None:
        with self._stats_lock:
            if event.is_tick:
                self.writer.flush_if_due()
            else:  # a write that fails loses its message (counted in errors), not the recording
                self.writer.write(event.topic, event.message, event.received_ns)

    def teardown(self) -> None:
        with self._stats_lock:
            self.writer.close()

    def stats(self) -> dict:
        """Counters so far (plain types, picklable)."""
        with self._stats_lock:
            w = self.writer
            return {"path": str(self.path), "written": dict(w.written), "messages": sum(w.written.values()),
                    "unstamped": w.unstamped, "viewer_errors": w.viewer_errors, "flushes": w.flushes,
                    "errors": self.errors}


def run_mcap_node(out: str | Path, transport: TransportConfig = TransportConfig(), config: McapConfig = McapConfig(),
                  **run) -> dict:
    """Blocking entry point of an MCAP recorder process (:func:`app.runtime.node.run_node`:
    liveliness token ``node/mcap`` once subscribed); returns the final :meth:`McapNode.stats`."""
    return run_node(NODE_NAME, lambda session, namespace: McapNode(session, namespace, out, config), transport, **run)
