"""Viewer channels of a session MCAP file: clouds, tracks and frames as Foxglove's well-known
JSON schemas, so Foxglove (app or web) and Lichtblick show a recording in their 3D panel.

The raw msgpack channels are what a replay needs; viewers cannot decode them, so the recorder
adds, beside them, ``viewer/camera/cloud`` and ``viewer/perception/track``
(``foxglove.PointCloud`` in the ``world`` frame, the robot base) and ``viewer/tf``
(``foxglove.FrameTransform``: ``world`` to ``ee`` from each robot state, ``world`` to
``camera`` from each cloud). The structs below mirror the fields of Foxglove's schemas of the
same name; their JSON Schema is generated from them (msgspec), with its ``$ref``\\ s inlined,
because a viewer resolves one self-contained schema per channel. ``bytes`` travel as base64,
which the schema marks with ``contentEncoding``, as Foxglove expects of JSON point data.
"""

from __future__ import annotations

import json
import math

import msgspec
import numpy as np
from scipy.spatial.transform import Rotation

from app.runtime.messages import CameraCloud, Message, PerceptionTrack, RobotState

WORLD_FRAME = "world"
CLOUD_TOPIC = "viewer/camera/cloud"
TRACK_TOPIC = "viewer/perception/track"
TF_TOPIC = "viewer/tf"

# foxglove.NumericType values
_UINT8, _FLOAT32 = 1, 7

#: ``part`` of a point in ``viewer/perception/track``
TRACK_PARTS = {"object": 0, "hand": 1, "estimate": 2}


class Time(msgspec.Struct):
    sec: int
    nsec: int


class Vector3(msgspec.Struct):
    x: float
    y: float
    z: float


class Quaternion(msgspec.Struct):
    x: float
    y: float
    z: float
    w: float


class Pose(msgspec.Struct):
    position: Vector3
    orientation: Quaternion


class PackedElementField(msgspec.Struct):
    name: str
    offset: int
    type: int


class PointCloud(msgspec.Struct):
    timestamp: Time
    frame_id: str
    pose: Pose
    point_stride: int
    fields: list[PackedElementField]
    data: bytes


class FrameTransform(msgspec.Struct):
    timestamp: Time
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3
    rotation: Quaternion


def _inline_refs(schema: dict) -> dict:
    defs = schema.get("$defs", {})

    def resolve(node):
        if isinstance(node, dict):
            if "$ref" in node:
                return resolve(defs[node["$ref"].rsplit("/", 1)[-1]])
            return {k: resolve(v) for k, v in node.items() if k != "$defs"}
        if isinstance(node, list):
            return [resolve(v) for v in node]
        return node

    return resolve(schema)


#: schema name (as viewers match it) -> JSON Schema text
SCHEMAS: dict[str, bytes] = {
    f"foxglove.{t.__name__}": json.dumps(_inline_refs(msgspec.json.schema(t))).encode()
    for t in (PointCloud, FrameTransform)
}
#: viewer topic -> schema name
TOPIC_SCHEMAS = {CLOUD_TOPIC: "foxglove.PointCloud", TRACK_TOPIC: "foxglove.PointCloud",
                 TF_TOPIC: "foxglove.FrameTransform"}

_IDENTITY = Pose(Vector3(0.0, 0.0, 0.0), Quaternion(0.0, 0.0, 0.0, 1.0))
_ENCODER = msgspec.json.Encoder()


def _time(t_s: float) -> Time:
    """Viewer time of a capture time; the schema allows no negative seconds."""
    t_ns = max(0, round(t_s * 1e9)) if math.isfinite(t_s) else 0
    return Time(t_ns // 1_000_000_000, t_ns % 1_000_000_000)


def tagged_cloud(points_m: np.ndarray, tags: np.ndarray, tag_name: str, t_s: float) -> PointCloud:
    """Points (N, 3) in the world frame, each with a uint8 tag a viewer can colour by."""
    packed = np.empty(len(points_m), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), (tag_name, "u1")])
    packed["x"], packed["y"], packed["z"] = (points_m[:, i] for i in range(3))
    packed[tag_name] = tags
    fields = [PackedElementField(name, 4 * i, _FLOAT32) for i, name in enumerate("xyz")]
    fields.append(PackedElementField(tag_name, 12, _UINT8))
    return PointCloud(_time(t_s), WORLD_FRAME, _IDENTITY, packed.dtype.itemsize, fields, packed.tobytes())


def frame_transform(T_world_child: np.ndarray, child: str, t_s: float) -> FrameTransform:
    x, y, z, w = Rotation.from_matrix(T_world_child[:3, :3]).as_quat()
    return FrameTransform(_time(t_s), WORLD_FRAME, child, Vector3(*map(float, T_world_child[:3, 3])),
                          Quaternion(float(x), float(y), float(z), float(w)))


def _track_cloud(msg: PerceptionTrack) -> PointCloud:
    parts = [msg.object_points_m.to_numpy(), msg.hand_points_m.to_numpy(),
             np.asarray([msg.position_m], dtype=np.float32)]
    tags = np.concatenate([np.full(len(p), TRACK_PARTS[name], np.uint8) for p, name in zip(parts, TRACK_PARTS)])
    return tagged_cloud(np.concatenate(parts), tags, "part", msg.header.capture_time_s)


def viewer_messages(msg: Message) -> list[tuple[str, bytes]]:
    """The viewer-channel messages (topic, JSON) that ``msg`` adds; none for other types."""
    t_s = msg.header.capture_time_s
    if isinstance(msg, CameraCloud):
        out = [(CLOUD_TOPIC, tagged_cloud(msg.points_m.to_numpy(), msg.labels.to_numpy(), "label", t_s)),
               (TF_TOPIC, frame_transform(msg.T_world_camera.to_numpy(), "camera", t_s))]
    elif isinstance(msg, PerceptionTrack):
        out = [(TRACK_TOPIC, _track_cloud(msg))]
    elif isinstance(msg, RobotState):
        out = [(TF_TOPIC, frame_transform(msg.T_world_ee.to_numpy(), "ee", t_s))]
    else:
        out = []
    return [(topic, _ENCODER.encode(m)) for topic, m in out]


#: the message types :func:`viewer_messages` turns into viewer channels
VIEWED_TYPES = (CameraCloud, PerceptionTrack, RobotState)
