"""Perception node: ``camera/cloud`` in, ``perception/track`` out, over Zenoh.

The work is the pure :func:`perception_step` (message in, message out, no transport), which
lock-step code can call directly; :class:`PerceptionNode` only wires it to a session: a
subscriber decodes clouds (bad payloads are counted by its :class:`Decoder` and dropped),
a worker thread runs the step, so Zenoh's callback thread never does the heavy work, and
the track is published with the cloud's ``capture_time_s`` carried forward.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time

import numpy as np

from app.messages import Array, CameraCloud, Codec, Decoder, Header, PerceptionTrack, topics
from app.transport import TransportConfig, declare_liveliness, open_session
from perception.pipeline import Perception, PerceptionConfig

_log = logging.getLogger(__name__)

NODE_NAME = "perception"

#: Tracker status -> wire status; the wire has no "init" (no track yet), which reads as lost.
STATUS_MAP = {"init": "lost", "tracking": "tracking", "predicting": "predicting", "lost": "lost"}


def _vec3(v) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float).reshape(3)
    return float(a[0]), float(a[1]), float(a[2])


def perception_step(perception: Perception, cloud: CameraCloud, seq: int, source: str = NODE_NAME) -> PerceptionTrack:
    """One cloud message through ``perception.step`` into one track message.

    The header keeps the cloud's ``capture_time_s`` (so each downstream stage measures its
    latency from the camera frame); ``seq`` is this node's output sequence number.
    """
    points = cloud.points_m.to_numpy()
    labels = cloud.labels.to_numpy()
    capture_time = cloud.header.capture_time_s
    track = perception.step(points, labels, capture_time)
    return PerceptionTrack(
        header=Header(source=source, seq=seq, capture_time_s=capture_time),
        object_points_m=Array.from_numpy(np.asarray(track.object_points, dtype=np.float32).reshape(-1, 3)),
        hand_points_m=Array.from_numpy(np.asarray(track.hand_points, dtype=np.float32).reshape(-1, 3)),
        position_m=_vec3(track.position),
        velocity_mps=_vec3(track.velocity),
        covariance=Array.from_numpy(np.asarray(track.covariance, dtype=np.float64)),
        status=STATUS_MAP[track.status],
    )


class PerceptionNode:
    """Runs :func:`perception_step` on every cloud of ``handover/<namespace>/camera/cloud``
    and publishes on ``.../perception/track``; announces itself by a liveliness token.

    ``queue_size`` bounds the clouds waiting for the worker; when it is full the oldest is
    dropped (counted in ``overflow``), so a slow step never builds unbounded latency.
    ``step_times_s`` maps the input cloud's ``header.seq`` to its step duration (seconds),
    for the most recent ``keep_step_times`` clouds.
    """

    def __init__(self, session, namespace: str, config: PerceptionConfig = PerceptionConfig(), *,
                 queue_size: int = 4, keep_step_times: int = 100_000):
        self.session = session
        self.namespace = namespace
        self.perception = Perception(config)
        self.decoder = Decoder(CameraCloud)
        self.codec = Codec()
        self.seq = 0
        self.overflow = 0
        self.errors = 0  # clouds whose step raised (logged, dropped)
        self.step_times_s: dict[int, float] = {}
        self._keep = keep_step_times
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._publisher = session.declare_publisher(topics.key(namespace, topics.PERCEPTION_TRACK))
        self._worker = threading.Thread(target=self._run, name="perception-step", daemon=True)
        self._worker.start()
        self._subscriber = session.declare_subscriber(topics.key(namespace, topics.CAMERA_CLOUD), self._on_cloud)
        self._token = declare_liveliness(session, namespace, NODE_NAME)
        self._closed = False

    @property
    def published(self) -> int:
        return self.seq

    def _on_cloud(self, sample) -> None:  # Zenoh callback thread: decode and hand over only
        msg = self.decoder.decode(sample.payload)
        if msg is None:
            return
        while True:
            try:
                self._queue.put_nowait(msg)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    with self._lock:
                        self.overflow += 1
                except queue.Empty:
                    pass

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                cloud = self._queue.get(timeout=0.05)
            except queue.Empty:
                continue
            t0 = time.perf_counter()
            try:
                track = perception_step(self.perception, cloud, self.seq)
            except Exception:  # a well-formed but unusable cloud must not kill the node
                self.errors += 1
                _log.exception("perception step failed on cloud seq %d", cloud.header.seq)
                continue
            dt = time.perf_counter() - t0
            self._publisher.put(self.codec.encode(track))
            self.seq += 1
            with self._lock:
                self.step_times_s[cloud.header.seq] = dt
                if len(self.step_times_s) > self._keep:
                    self.step_times_s.pop(next(iter(self.step_times_s)))

    def stats(self) -> dict:
        """Counters and step times so far (plain types, picklable)."""
        with self._lock:
            return {"published": self.seq, "decoder": dict(self.decoder.counters), "overflow": self.overflow,
                    "errors": self.errors, "step_times_s": dict(self.step_times_s)}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for undeclare in (self._subscriber.undeclare, self._token.undeclare):
            try:
                undeclare()
            except Exception:  # the session may already be closed
                pass
        self._stop.set()
        self._worker.join(timeout=5.0)
        try:
            self._publisher.undeclare()
        except Exception:
            pass


def run_perception_node(transport: TransportConfig = TransportConfig(), config: PerceptionConfig = PerceptionConfig(),
                        *, duration_s: float | None = None, stop_event=None, ready_event=None,
                        result_queue=None) -> dict:
    """Blocking entry point of a perception process: open the session, run the node until
    ``stop_event`` is set, SIGINT/SIGTERM arrives or ``duration_s`` passes, then close.

    ``ready_event`` (e.g. a ``multiprocessing.Event``) is set once the node is subscribed;
    the final :meth:`PerceptionNode.stats` are returned and, if given, put on ``result_queue``.
    """
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    session = open_session(transport)
    stats: dict = {}
    try:
        node = PerceptionNode(session, transport.namespace, config)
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
            node.close()
            stats = node.stats()
    finally:
        session.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if result_queue is not None:
        result_queue.put(stats)
    return stats
