"""Perception node: ``camera/cloud`` in, ``perception/track`` out, over Zenoh.

The work is the pure :func:`perception_step` (message in, message out, no transport), which
lock-step code can call directly; :class:`PerceptionNode` is that step on the node runtime
(app/runtime/node.py: bad payloads are counted and dropped, the step runs on the runtime's
worker thread, never on Zenoh's callback thread), and publishes each track with the cloud's
``capture_time_s`` and ``trial_uid`` carried forward.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import zlib

import numpy as np

from app.runtime.messages import Array, CameraCloud, Header, PerceptionTrack, topics
from app.runtime.node import Event, Node, run_node
from app.runtime.transport import TransportConfig
from perception.pipeline import Perception, PerceptionConfig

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


class PerceptionNode(Node):
    """Runs :func:`perception_step` on every cloud of ``handover/<namespace>/camera/cloud``
    and publishes on ``.../perception/track``; a new ``trial_uid`` starts a new track.

    Clouds wait in the node's event queue of ``queue_size``; when it is full the oldest is
    dropped (counted), so a slow step never builds unbounded latency. ``step_times_s`` maps the
    input cloud's ``header.seq`` to its step duration (seconds), for the most recent
    ``keep_step_times`` clouds.
    """

    name = NODE_NAME

    def __init__(self, session, namespace: str, config: PerceptionConfig = PerceptionConfig(), *,
                 queue_size: int = 4, keep_step_times: int = 100_000):
        super().__init__(session, namespace, queue_size=queue_size)
        self.config = config
        self.perception = Perception(config)
        self.trial_uid = ""
        self.seq = 0
        self.step_times_s: dict[int, float] = {}
        self._keep = keep_step_times
        self._lock = threading.Lock()
        self.tracks = self.publisher(topics.PERCEPTION_TRACK)
        self.inbox = self.subscribe(topics.CAMERA_CLOUD)
        self.start()

    @property
    def published(self) -> int:
        return self.seq

    def step(self, event: Event) -> None:
        cloud: CameraCloud = event.message
        if cloud.trial_uid != self.trial_uid:  # another trial: the old track means nothing
            self.trial_uid = cloud.trial_uid
            self.perception = Perception(dataclasses.replace(self.config, seed=zlib.crc32(cloud.trial_uid.encode())))
        t0 = time.perf_counter()
        track = perception_step(self.perception, cloud, self.seq)  # a cloud it cannot use: counted in errors
        dt = time.perf_counter() - t0
        self.tracks.put(track)
        self.seq += 1
        with self._lock:
            self.step_times_s[cloud.header.seq] = dt
            if len(self.step_times_s) > self._keep:
                self.step_times_s.pop(next(iter(self.step_times_s)))

    def stats(self) -> dict:
        """Counters and step times so far (plain types, picklable)."""
        with self._lock:
            step_times = dict(self.step_times_s)
        counters = self.inbox.counters()
        return {"published": self.seq, "decoder": counters["decoder"], "overflow": counters["overflow"],
                "errors": self.errors, "step_times_s": step_times}


def run_perception_node(transport: TransportConfig = TransportConfig(), config: PerceptionConfig = PerceptionConfig(),
                        **run) -> dict:
    """A perception process (see :func:`app.runtime.node.run_node` for ``run``'s keywords)."""
    return run_node(NODE_NAME, lambda session, namespace: PerceptionNode(session, namespace, config), transport, **run)
