"""Wire messages of the live pipeline, their msgpack codec and the Zenoh key space.

Every message carries a :class:`Header` (schema version, sequence number, capture time of
the frame it derives from), so each stage can measure latency and spot stale or missed
input. Messages are frozen, tagged msgspec structs: the tag (``"type"`` on the wire, the
class name) makes decoding check the message type, not just the shape. Arrays travel as
raw little-endian bytes with their dtype and shape (:class:`Array`), so a point cloud costs
one copy, not a Python list per number.

Receiving is the untrusted edge of a node: :class:`Decoder` turns a bad payload into
``None``, a per-reason counter and a rate-limited log line, and never raises.

Units are SI (metres, seconds, radians) and named in the field (``_m``, ``_s``, ``_rad``,
``_mps``); the world frame is the robot base; poses are 4x4 float64 ``T_<to>_<from>``.
"""

from __future__ import annotations

import logging
import math
import re
import time
from typing import Annotated, Any, Literal

import msgspec
import numpy as np

SCHEMA_VERSION = 1

_log = logging.getLogger(__name__)

#: Numeric dtypes an :class:`Array` may carry; object, string and structured dtypes are
#: refused because their bytes are not self-describing.
ALLOWED_DTYPES = frozenset(
    ["bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
     "float16", "float32", "float64"]
)


class ArrayError(ValueError):
    """An :class:`Array` whose dtype, shape or data length is unusable, or that does not
    have the dtype and shape its message field requires."""


def _wire_dtype(name: str) -> np.dtype:
    return np.dtype(name).newbyteorder("<")


class Array(msgspec.Struct, frozen=True):
    """A numpy array as dtype name, shape and little-endian bytes.

    Validated on construction and on decode, so any ``Array`` that exists converts back.
    """

    dtype: str
    shape: tuple[int, ...]
    data: bytes

    def __post_init__(self):
        if self.dtype not in ALLOWED_DTYPES:
            raise ArrayError(f"dtype {self.dtype!r} is not one of {sorted(ALLOWED_DTYPES)}")
        if not all(isinstance(d, int) and d >= 0 for d in self.shape):
            raise ArrayError(f"shape {self.shape!r} is not a tuple of non-negative integers")
        expected = math.prod(self.shape) * np.dtype(self.dtype).itemsize
        if len(self.data) != expected:
            raise ArrayError(
                f"{len(self.data)} data bytes, expected {expected} for {self.dtype} {self.shape}"
            )

    @classmethod
    def from_numpy(cls, a) -> Array:
        a = np.asarray(a)
        if a.dtype.name not in ALLOWED_DTYPES:
            raise ArrayError(f"dtype {a.dtype.name!r} is not one of {sorted(ALLOWED_DTYPES)}")
        wire = np.ascontiguousarray(a, dtype=_wire_dtype(a.dtype.name))
        return cls(a.dtype.name, tuple(int(d) for d in a.shape), wire.tobytes())

    def to_numpy(self) -> np.ndarray:
        """A read-only view on the message's bytes; ``.copy()`` it to modify."""
        return np.frombuffer(self.data, dtype=_wire_dtype(self.dtype)).reshape(self.shape)


def _require(field: str, a: Array | None, dtype: str, *shapes: tuple[int | None, ...]):
    """Check a message field's array; ``None`` in a shape matches any length."""
    if a is None:
        return
    ok = any(
        len(s) == len(a.shape) and all(want is None or want == got for want, got in zip(s, a.shape))
        for s in shapes
    )
    if a.dtype != dtype or not ok:
        wanted = " or ".join(str(tuple("N" if d is None else d for d in s)) for s in shapes)
        raise ArrayError(f"{field} must be {dtype} {wanted}, got {a.dtype} {a.shape}")


Vec3 = tuple[float, float, float]
Joints7 = tuple[float, float, float, float, float, float, float]
Scalar = str | int | float | bool


class Header(msgspec.Struct, frozen=True, kw_only=True):
    """``capture_time_s`` is the capture time of the camera frame the message derives from
    (``time.time()`` live, simulated time in lock-step), carried forward by every stage."""

    schema_version: int = SCHEMA_VERSION
    source: str
    seq: Annotated[int, msgspec.Meta(ge=0)]
    capture_time_s: float


class Message(msgspec.Struct, frozen=True, kw_only=True, tag=True):
    """Base of all messages; the class name is the wire tag, so renaming one is a schema change."""

    header: Header


class CameraCloud(Message):
    """Labelled points of one RGB-D frame, in the world frame."""

    points_m: Array  # (N, 3) float32
    labels: Array  # (N,) uint8, the segmentation label of each point
    T_world_camera: Array  # (4, 4) float64
    trial_uid: str = ""  # the trial the frame belongs to, in simulation ("" live)

    def __post_init__(self):
        _require("points_m", self.points_m, "float32", (None, 3))
        _require("labels", self.labels, "uint8", (self.points_m.shape[0],))
        _require("T_world_camera", self.T_world_camera, "float64", (4, 4))


class PerceptionTrack(Message):
    """Tracked object state in the world frame; ``covariance`` is over (position, velocity)
    (6x6) or position only (3x3)."""

    object_points_m: Array  # (N, 3) float32
    hand_points_m: Array  # (M, 3) float32
    position_m: Vec3
    velocity_mps: Vec3
    covariance: Array  # (6, 6) or (3, 3) float64, m^2, m^2/s, m^2/s^2
    status: Literal["tracking", "predicting", "lost"]
    trial_uid: str = ""

    def __post_init__(self):
        _require("object_points_m", self.object_points_m, "float32", (None, 3))
        _require("hand_points_m", self.hand_points_m, "float32", (None, 3))
        _require("covariance", self.covariance, "float64", (6, 6), (3, 3))


class RobotState(Message):
    """The robot at ``header.capture_time_s`` (its own clock: simulated time in simulation)."""

    joint_positions_rad: Joints7
    finger_width_m: float
    T_world_ee: Array  # (4, 4) float64
    finger_speed_mps: float = 0.0
    gripper_closed: bool = False
    trial_uid: str = ""  # the trial the robot is in ("" between trials)
    trial_time_s: float = 0.0  # since the trial's start, on the clock the trial is judged by

    def __post_init__(self):
        _require("T_world_ee", self.T_world_ee, "float64", (4, 4))


class PolicyAction(Message):
    """``delta_pose``: (dx, dy, dz) in metres then Euler angles (rx, ry, rz) in radians (xyz,
    R = Rx Ry Rz, core.transforms.pose_from_delta), applied as ``T_new = T_ee @ delta`` in the end-effector frame of the robot state it answers (``state_seq``), to be reached in
    ``duration_s``; all zeros with ``move=False``: no new target. ``close``: the gripper
    closed (True) or open. ``T_ee_goal``: the predicted grasp pose, if any; ``phase``: the
    grasp executive's phase (approach, closing, retreat, reopening). ``grasp_score``: the
    grasp evaluator's probability of a handover if the gripper closed now, while approaching;
    ``grasp_threshold``: the score at which the policy's gate closes, None when the policy
    does not close by the score (its score, if any, is then shown, not acted on)."""

    delta_pose: tuple[float, float, float, float, float, float]
    close: bool
    T_ee_goal: Array | None = None  # (4, 4) float64
    duration_s: float = 0.15
    move: bool = True
    phase: str = "approach"
    state_seq: int = -1
    trial_uid: str = ""
    grasp_score: float | None = None
    grasp_threshold: float | None = None

    def __post_init__(self):
        _require("T_ee_goal", self.T_ee_goal, "float64", (4, 4))


class SafetyCommand(Message):
    """Reach ``joint_targets_rad`` in ``duration_s`` (``move=False``: keep the current motion)."""

    joint_targets_rad: Joints7
    gripper_closed: bool
    protective_stop: bool
    duration_s: float = 0.15
    move: bool = True
    trial_uid: str = ""
    # the joint controller follows a jerk-limited trajectory within these fractions of the
    # arm's rated limits; ``halt`` (or a protective stop) brakes to rest instead of moving
    halt: bool = False
    speed_scale: float = 1.0
    acceleration_scale: float = 1.0
    jerk_scale: float = 1.0
    # re-sent between decisions (>= 20 Hz, for the robot's command watchdog): ``move`` is then
    # False and ``header.capture_time_s`` that of the decision it repeats
    keepalive: bool = False


class SafetyStatus(Message):
    """``hand_distance_m`` is ``None`` while no hand is seen; ``reasons`` name the active
    limits or watchdogs; ``speed_scale`` is the commanded fraction of the rated joint speed,
    ``separation_scale`` the separation monitor's share of it."""

    protective_stop: bool
    estop_latched: bool
    hand_distance_m: float | None = None
    reasons: tuple[str, ...] = ()
    speed_scale: float = 1.0
    separation_scale: float = 1.0
    halted: bool = False


class TrialEvent(Message):
    kind: str
    detail: dict[str, Scalar] = {}


class EStop(Message):
    engaged: bool
    reason: str = ""


class SessionControl(Message):
    command: str
    params: dict[str, Scalar] = {}


class Heartbeat(Message):
    """A node's sign of life, sent every ``period_s`` on ``heartbeat/<node>``; ``header.seq``
    counts beats and ``header.capture_time_s`` is the send time. ``host`` and ``pid`` tell
    one incarnation of a node from the next (a supervisor matches them to its child)."""

    node: str
    host: str
    pid: Annotated[int, msgspec.Meta(ge=0)]
    uptime_s: float
    period_s: Annotated[float, msgspec.Meta(gt=0)]


class Codec:
    """msgpack encoder for messages; one per publishing thread (it reuses a buffer)."""

    def __init__(self):
        self._encoder = msgspec.msgpack.Encoder()

    def encode(self, msg: Message) -> bytes:
        return self._encoder.encode(msg)


class _Probe(msgspec.Struct):
    """Just enough of any msgpack map to tell why a full decode failed."""

    type: Any = None
    header: Any = None


_PROBE = msgspec.msgpack.Decoder(_Probe)

REASONS = ("malformed", "wrong_type", "wrong_version", "bad_array", "invalid")


class Decoder:
    """Decodes payloads of one message type; drops bad ones with a reason instead of raising.

    Reasons (keys of ``counters``): ``malformed`` (not a msgpack message), ``wrong_type``
    (another message's tag), ``wrong_version`` (another schema version), ``bad_array``
    (an array with a bad dtype, shape or length), ``invalid`` (other field errors).
    Each reason is logged at most once per ``log_interval_s``. Use one per subscriber.
    """

    def __init__(self, message_type: type[Message], log_interval_s: float = 5.0):
        self.message_type = message_type
        self.tag = message_type.__struct_config__.tag
        self.counters: dict[str, int] = dict.fromkeys(REASONS, 0)
        self.log_interval_s = log_interval_s
        self._decoder = msgspec.msgpack.Decoder(message_type)
        self._last_log: dict[str, float] = {}

    def decode(self, payload) -> Message | None:
        """``payload``: bytes-like, or anything ``bytes()`` accepts (a ``zenoh.ZBytes``)."""
        try:
            if not isinstance(payload, (bytes, bytearray, memoryview)):
                payload = bytes(payload)
            msg = self._decoder.decode(payload)
        except msgspec.ValidationError as e:
            return self._drop(self._classify(payload, e), str(e))
        except Exception as e:  # msgspec.DecodeError, or a payload bytes() refuses
            return self._drop("malformed", str(e))
        if msg.header.schema_version != SCHEMA_VERSION:
            return self._drop("wrong_version", f"version {msg.header.schema_version}")
        return msg

    def _classify(self, payload, error: msgspec.ValidationError) -> str:
        try:
            probe = _PROBE.decode(payload)
        except msgspec.DecodeError:
            return "malformed"
        if probe.type != self.tag:
            return "wrong_type"
        version = probe.header.get("schema_version") if isinstance(probe.header, dict) else None
        if version is not None and version != SCHEMA_VERSION:
            return "wrong_version"
        if isinstance(error.__cause__, ArrayError):
            return "bad_array"
        return "invalid"

    def _drop(self, reason: str, detail: str) -> None:
        self.counters[reason] += 1
        now = time.monotonic()
        last = self._last_log.get(reason)
        if last is None or now - last >= self.log_interval_s:
            self._last_log[reason] = now
            _log.warning(
                "dropped %s payload: %s (%s); %d dropped for this reason",
                self.tag, reason, detail[:200], self.counters[reason],
            )
        return None


_CHUNK = re.compile(r"[A-Za-z0-9_.-]+")


def _check_chunk(what: str, chunk: str):
    if not isinstance(chunk, str) or not _CHUNK.fullmatch(chunk):
        raise ValueError(
            f"{what} {chunk!r} must be non-empty letters, digits, '_', '.' or '-' "
            "(no '/', '*', '$', '#', '?' or spaces)"
        )


class topics:  # noqa: N801 - a namespace, read as topics.CAMERA_CLOUD / topics.key(...)
    """Key space ``handover/<namespace>/<name>``, the type that travels on each name, and
    the liveliness key of a node, ``handover/<namespace>/node/<node>``."""

    CAMERA_CLOUD = "camera/cloud"
    PERCEPTION_TRACK = "perception/track"
    ROBOT_STATE = "robot/state"
    POLICY_ACTION = "policy/action"
    SAFETY_COMMAND = "safety/command"
    SAFETY_STATUS = "safety/status"
    TRIAL_EVENT = "trial/event"
    CONTROL_ESTOP = "control/estop"
    CONTROL_SESSION = "control/session"
    NODE = "node"
    HEARTBEAT = "heartbeat"  # a prefix, like NODE: Heartbeat messages on heartbeat/<node>

    TYPES: dict[str, type[Message]] = {
        CAMERA_CLOUD: CameraCloud,
        PERCEPTION_TRACK: PerceptionTrack,
        ROBOT_STATE: RobotState,
        POLICY_ACTION: PolicyAction,
        SAFETY_COMMAND: SafetyCommand,
        SAFETY_STATUS: SafetyStatus,
        TRIAL_EVENT: TrialEvent,
        CONTROL_ESTOP: EStop,
        CONTROL_SESSION: SessionControl,
    }

    @staticmethod
    def key(namespace: str, name: str) -> str:
        """A concrete key (no wildcards); ``name`` is one or more ``/``-separated chunks."""
        _check_chunk("namespace", namespace)
        if not isinstance(name, str):
            raise ValueError(f"topic name {name!r} must be a string")
        for chunk in name.split("/"):
            _check_chunk(f"chunk of topic name {name!r}:", chunk)
        return f"handover/{namespace}/{name}"

    @staticmethod
    def node_key(namespace: str, node: str) -> str:
        _check_chunk("node name", node)
        return topics.key(namespace, f"{topics.NODE}/{node}")

    @staticmethod
    def heartbeat_key(namespace: str, node: str) -> str:
        _check_chunk("node name", node)
        return topics.key(namespace, f"{topics.HEARTBEAT}/{node}")
