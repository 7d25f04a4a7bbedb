"""Perception node: ``camera/cloud`` in, ``perception/track`` out, over Zenoh.

The work is the pure :func:`perception_step` (message in, message out, no transport), which
lock-step code can call directly; :class:`PerceptionNode` only wires it to a session: a
subscriber decodes clouds (bad payloads are counted by its :class:`Decoder` and dropped),
a worker thread runs the step, so Zenoh's callback thread never does the heavy work, and
the track is published with the cloud's ``capture_time_s`` and ``trial_uid`` carried forward.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
import zlib

import numpy as np

from app.runtime.messages import Array, CameraCloud, Codec, Header, PerceptionTrack, topics
from app.runtime.node import Inbox, run_node, undeclare_all
from app.runtime.transport import TransportConfig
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
        trial_uid=cloud.trial_uid,
    )


class PerceptionNode:
    """Runs :func:`perception_step` on every cloud of ``handover/<namespace>/camera/cloud``
    and publishes on ``.../perception/track``; a new ``trial_uid`` starts a new track.

    Clouds wait in an :class:`Inbox` of ``queue_size``; when it is full the oldest is dropped
    (counted), so a slow step never builds unbounded latency. ``step_times_s`` maps the input
    cloud's ``header.seq`` to its step duration (seconds), for the most recent
    ``keep_step_times`` clouds.
    """

    def __init__(self, session, namespace: str, config: PerceptionConfig = PerceptionConfig(), *,
                 queue_size: int = 4, keep_step_times: int = 100_000):
        self.config = config
        self.perception = Perception(config)
        self.trial_uid = ""
        self.inbox = Inbox(CameraCloud, queue_size)
        self.codec = Codec()
        self.seq = 0
        self.errors = 0  # clouds whose step raised (logged, dropped)
        self.step_times_s: dict[int, float] = {}
        self._keep = keep_step_times
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._publisher = session.declare_publisher(topics.key(namespace, topics.PERCEPTION_TRACK))
        self._worker = threading.Thread(target=self._run, name="perception-step", daemon=True)
        self._worker.start()
        self._subscriber = session.declare_subscriber(topics.key(namespace, topics.CAMERA_CLOUD), self.inbox.on_sample)
        self._closed = False

    @property
    def published(self) -> int:
        return self.seq

    def _run(self) -> None:
        while not self._stop.is_set():
            cloud = self.inbox.get(0.05)
            if cloud is None:
                continue
            if cloud.trial_uid != self.trial_uid:  # another trial: the old track means nothing
                self.trial_uid = cloud.trial_uid
                self.perception = Perception(dataclasses.replace(self.config, seed=zlib.crc32(cloud.trial_uid.encode())))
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
            return {"published": self.seq, "decoder": dict(self.inbox.decoder.counters),
                    "overflow": self.inbox.overflow, "errors": self.errors, "step_times_s": dict(self.step_times_s)}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        undeclare_all(self._subscriber)
        self._stop.set()
        self._worker.join(timeout=5.0)
        undeclare_all(self._publisher)


def run_perception_node(transport: TransportConfig = TransportConfig(), config: PerceptionConfig = PerceptionConfig(),
                        **run) -> dict:
    """A perception process (see :func:`app.runtime.node.run_node` for ``run``'s keywords)."""
    return run_node(NODE_NAME, lambda session, namespace: PerceptionNode(session, namespace, config), transport, **run)
