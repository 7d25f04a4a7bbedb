"""Wire messages: every type round-trips, the encoding is pinned, and bad payloads are
dropped with the right reason instead of raising."""

from __future__ import annotations

import logging
import random

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from app.runtime.messages import (
    ALLOWED_DTYPES,
    SCHEMA_VERSION,
    Array,
    ArrayError,
    CameraCloud,
    Codec,
    Decoder,
    EStop,
    Header,
    PerceptionTrack,
    PolicyAction,
    RobotState,
    SafetyCommand,
    SafetyStatus,
    SessionControl,
    TrialEvent,
    topics,
)

RNG = np.random.default_rng(0)
A = Array.from_numpy


def header(seq: int = 7) -> Header:
    return Header(source="test", seq=seq, capture_time_s=12.5)


def camera_cloud(n: int = 16) -> CameraCloud:
    return CameraCloud(
        header=header(),
        points_m=A(RNG.normal(size=(n, 3)).astype(np.float32)),
        labels=A(RNG.integers(0, 3, size=n, dtype=np.uint8)),
        T_world_camera=A(np.eye(4)),
    )


def examples() -> list:
    pose = np.eye(4)
    pose[:3, 3] = (0.4, -0.1, 0.3)
    return [
        camera_cloud(),
        PerceptionTrack(
            header=header(),
            object_points_m=A(RNG.normal(size=(8, 3)).astype(np.float32)),
            hand_points_m=A(np.zeros((0, 3), np.float32)),
            position_m=(0.5, 0.0, 0.2),
            velocity_mps=(0.0, 0.1, 0.0),
            covariance=A(np.eye(6) * 1e-4),
            status="predicting",
        ),
        RobotState(header=header(), joint_positions_rad=(0.0, -0.8, 0.0, -2.4, 0.0, 1.6, 0.8),
                   finger_width_m=0.08, T_world_ee=A(pose)),
        PolicyAction(header=header(), delta_pose=(0.01, 0, 0, 0, 0, 0.05), close=False, T_ee_goal=A(pose)),
        PolicyAction(header=header(), delta_pose=(0, 0, 0, 0, 0, 0), close=True),
        SafetyCommand(header=header(), joint_targets_rad=(0.1,) * 7, gripper_closed=True, protective_stop=False),
        SafetyStatus(header=header(), protective_stop=True, estop_latched=False, hand_distance_m=0.12,
                     reasons=("separation",)),
        SafetyStatus(header=header(), protective_stop=False, estop_latched=False),
        TrialEvent(header=header(), kind="outcome", detail={"outcome": "success", "attempts": 1,
                                                            "time_s": 4.2, "aborted": False}),
        EStop(header=header(), engaged=True, reason="button"),
        SessionControl(header=header(), command="start_trial", params={"object": "mug", "repeat": 2}),
    ]


@pytest.mark.parametrize("msg", examples(), ids=lambda m: type(m).__name__)
def test_every_message_round_trips(msg):
    decoder = Decoder(type(msg))
    out = decoder.decode(Codec().encode(msg))
    assert out == msg
    for field in msg.__struct_fields__:
        value = getattr(msg, field)
        if isinstance(value, Array):
            got = getattr(out, field).to_numpy()
            assert got.dtype == value.to_numpy().dtype and got.shape == tuple(value.shape)
            np.testing.assert_array_equal(got, value.to_numpy())
    assert sum(decoder.counters.values()) == 0


def test_every_topic_has_a_type_and_a_key():
    assert set(topics.TYPES) == {
        "camera/cloud", "perception/track", "robot/state", "policy/action", "safety/command",
        "safety/status", "trial/event", "control/estop", "control/session",
    }
    assert topics.key("lab-1", topics.CAMERA_CLOUD) == "handover/lab-1/camera/cloud"
    assert topics.node_key("lab-1", "perception") == "handover/lab-1/node/perception"


@pytest.mark.parametrize("namespace", ["", "a/b", "a*", "$x", "a#", "a?", "a b", None])
def test_bad_namespaces_are_refused(namespace):
    with pytest.raises(ValueError):
        topics.key(namespace, topics.ROBOT_STATE)


@pytest.mark.parametrize("name", ["", "camera//cloud", "camera/*", "**", "robot/state/"])
def test_bad_topic_names_are_refused(name):
    with pytest.raises(ValueError):
        topics.key("default", name)


# Pinned wire bytes: a change here is a schema change (bump SCHEMA_VERSION, tell every node).
GOLDEN_ESTOP = bytes.fromhex(
    "84a474797065a54553746f70a7656e6761676564c3a6726561736f6ea6627574746f6ea668656164657284"
    "ae736368656d615f76657273696f6e01a6736f75726365a474657374a373657107ae636170747572655f74"
    "696d655f73cb4029000000000000"
)


def test_encoding_is_pinned():
    msg = EStop(header=header(), engaged=True, reason="button")
    assert Codec().encode(msg) == GOLDEN_ESTOP
    assert Decoder(EStop).decode(GOLDEN_ESTOP) == msg


def decode_dropped(decoder: Decoder, payload: bytes, reason: str, caplog):
    with caplog.at_level(logging.WARNING, logger="app.runtime.messages"):
        assert decoder.decode(payload) is None
    assert decoder.counters[reason] == 1
    assert sum(decoder.counters.values()) == 1
    assert reason in caplog.text


def as_dict(msg) -> dict:
    return msgspec.msgpack.decode(Codec().encode(msg))


def test_random_bytes_are_dropped():
    random.seed(1)
    decoder = Decoder(CameraCloud)
    for _ in range(200):
        payload = random.randbytes(random.randint(0, 64))
        assert decoder.decode(payload) is None
    assert sum(decoder.counters.values()) == 200
    assert decoder.counters["malformed"] > 150


@pytest.mark.parametrize("cut", [1, 10, 100])
def test_truncated_payload_is_malformed(cut, caplog):
    payload = Codec().encode(camera_cloud())
    decode_dropped(Decoder(CameraCloud), payload[:-cut], "malformed", caplog)


def test_wrong_schema_version_is_dropped(caplog):
    raw = as_dict(camera_cloud())
    raw["header"]["schema_version"] = SCHEMA_VERSION + 1
    decode_dropped(Decoder(CameraCloud), msgspec.msgpack.encode(raw), "wrong_version", caplog)


def test_future_version_with_other_fields_is_wrong_version(caplog):
    raw = as_dict(camera_cloud())
    raw["header"]["schema_version"] = SCHEMA_VERSION + 1
    del raw["labels"]
    decode_dropped(Decoder(CameraCloud), msgspec.msgpack.encode(raw), "wrong_version", caplog)


def test_wrong_message_type_is_dropped(caplog):
    payload = Codec().encode(EStop(header=header(), engaged=True))
    decode_dropped(Decoder(CameraCloud), payload, "wrong_type", caplog)


def test_array_length_mismatch_is_bad_array(caplog):
    raw = as_dict(camera_cloud())
    raw["points_m"]["data"] = raw["points_m"]["data"][:-4]
    decode_dropped(Decoder(CameraCloud), msgspec.msgpack.encode(raw), "bad_array", caplog)


def test_disallowed_dtype_is_bad_array(caplog):
    raw = as_dict(camera_cloud())
    raw["labels"]["dtype"] = "object"
    decode_dropped(Decoder(CameraCloud), msgspec.msgpack.encode(raw), "bad_array", caplog)


def test_wrong_field_shape_is_bad_array(caplog):
    raw = as_dict(camera_cloud())
    raw["T_world_camera"] = as_dict(A(np.eye(3)))
    decode_dropped(Decoder(CameraCloud), msgspec.msgpack.encode(raw), "bad_array", caplog)


def test_other_field_errors_are_invalid(caplog):
    raw = as_dict(examples()[1])
    raw["status"] = "confused"
    decode_dropped(Decoder(PerceptionTrack), msgspec.msgpack.encode(raw), "invalid", caplog)


def test_drop_logs_are_rate_limited(caplog):
    decoder = Decoder(CameraCloud, log_interval_s=60.0)
    with caplog.at_level(logging.WARNING, logger="app.runtime.messages"):
        for _ in range(50):
            decoder.decode(b"\xc1")
    assert decoder.counters["malformed"] == 50
    assert len(caplog.records) == 1


def test_decode_accepts_objects_with_bytes():
    msg = EStop(header=header(), engaged=False)

    class Payload:
        def __bytes__(self):
            return Codec().encode(msg)

    assert Decoder(EStop).decode(Payload()) == msg


@pytest.mark.parametrize(
    "make",
    [
        lambda: Array.from_numpy(np.array([object()])),
        lambda: Array.from_numpy(np.array(["a"])),
        lambda: Array("float32", (2, 3), b"\0" * 23),
        lambda: Array("object", (1,), b"\0" * 8),
        lambda: Array("uint8", (-1,), b""),
        lambda: CameraCloud(header=header(), points_m=A(np.zeros((4, 3))),  # float64 points
                            labels=A(np.zeros(4, np.uint8)), T_world_camera=A(np.eye(4))),
        lambda: CameraCloud(header=header(), points_m=A(np.zeros((4, 3), np.float32)),
                            labels=A(np.zeros(5, np.uint8)), T_world_camera=A(np.eye(4))),
    ],
)
def test_bad_arrays_are_refused_on_construction(make):
    with pytest.raises(ArrayError):
        make()


def test_array_keeps_byte_order_independent_values():
    big_endian = np.arange(6, dtype=">f8").reshape(2, 3)
    np.testing.assert_array_equal(Array.from_numpy(big_endian).to_numpy(), big_endian)
    non_contiguous = np.arange(12, dtype=np.int32).reshape(3, 4)[:, ::2]
    np.testing.assert_array_equal(Array.from_numpy(non_contiguous).to_numpy(), non_contiguous)


@settings(max_examples=40, deadline=None)
@given(
    hnp.arrays(
        dtype=st.sampled_from(sorted(ALLOWED_DTYPES)),
        shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5),
    )
)
def test_array_round_trip_property(a):
    wire = msgspec.msgpack.encode(Array.from_numpy(a))
    b = msgspec.msgpack.decode(wire, type=Array).to_numpy()
    assert b.dtype == a.dtype and b.shape == a.shape
    assert b.tobytes() == a.tobytes()  # exact, NaN payloads and signed zeros included
