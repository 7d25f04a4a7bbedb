"""Session MCAP recorder node: every pipeline topic in, one MCAP file out (app/recording/mcap_io.py).

Zenoh's callback threads only stamp the receive time and queue the payload; a worker thread
owns the writer, so the file is written in receive order. The queue is unbounded: the
recording is the record of the session and drops nothing (writing is compression and a
buffered write, far below the streams' rate). The file is ``--out`` or, if that exists
(a supervisor restarting a killed recorder), the next free ``stem.N.mcap`` beside it.
"""

from __future__ import annotations

import functools
import logging
import queue
import threading
import time
from pathlib import Path

from app.recording.mcap_io import RECORDED_TOPICS, McapConfig, SessionMcapWriter, next_free_path
from app.runtime.messages import topics
from app.runtime.node import run_node, undeclare_all
from app.runtime.transport import TransportConfig

_log = logging.getLogger(__name__)

NODE_NAME = "mcap"

_STOP = object()


class McapNode:
    def __init__(self, session, namespace: str, out: str | Path, config: McapConfig = McapConfig()):
        self.path = next_free_path(Path(out))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = SessionMcapWriter(self.path, config, namespace=namespace)
        self.errors = 0  # messages the writer failed on (logged, lost)
        self._stats_lock = threading.Lock()
        self._queue: queue.Queue = queue.Queue()
        self._idle_s = config.flush_interval_s / 4
        self._worker = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._worker.start()
        self._subscribers = [session.declare_subscriber(topics.key(namespace, topic),
                                                        functools.partial(self._on_sample, topic))
                             for topic in RECORDED_TOPICS]
        self._closed = False
        _log.info("recording %s to %s", ", ".join(RECORDED_TOPICS), self.path)

    def _on_sample(self, topic: str, sample) -> None:  # Zenoh callback thread
        self._queue.put((topic, sample.payload.to_bytes(), time.time_ns()))

    def _run(self) -> None:
        try:
            while True:
                try:
                    item = self._queue.get(timeout=self._idle_s)
                except queue.Empty:
                    with self._stats_lock:
                        self.writer.flush_if_due()
                    continue
                if item is _STOP:
                    return
                try:
                    with self._stats_lock:
                        self.writer.write(*item)
                except Exception:  # a bad write must not end the recording; the message is lost
                    self.errors += 1
                    _log.exception("writing a %s message to %s failed", item[0], self.path)
        finally:
            with self._stats_lock:
                self.writer.close()

    def stats(self) -> dict:
        """Counters so far (plain types, picklable)."""
        with self._stats_lock:
            w = self.writer
            return {"path": str(self.path), "written": dict(w.written), "messages": sum(w.written.values()),
                    "unstamped": w.unstamped, "viewer_errors": w.viewer_errors, "flushes": w.flushes,
                    "errors": self.errors}

    def close(self) -> None:
        """Stop listening, write what is queued, then the file's summary and footer."""
        if self._closed:
            return
        self._closed = True
        undeclare_all(*self._subscribers)
        self._queue.put(_STOP)
        self._worker.join()


def run_mcap_node(out: str | Path, transport: TransportConfig = TransportConfig(), config: McapConfig = McapConfig(),
                  **run) -> dict:
    """Blocking entry point of an MCAP recorder process (:func:`app.runtime.node.run_node`:
    liveliness token ``node/mcap`` once subscribed); returns the final :meth:`McapNode.stats`."""
    return run_node(NODE_NAME, lambda session, namespace: McapNode(session, namespace, out, config), transport, **run)
