"""Session MCAP recording: writer and reader round trip with the viewer channels, the
recorder node over real Zenoh on loopback, replay in recorded order and spacing, and a
SIGKILLed recorder process whose file still yields every message of its completed chunks."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from app.bench.pipeline import synthetic_cloud
from app.nodes.mcap_node import McapNode
from app.recording import mcap_viewer
from app.recording.mcap_io import (
    RAW_ENCODING,
    McapConfig,
    McapFileError,
    RecordedMessage,
    RecordingReader,
    SessionMcapWriter,
    next_free_path,
)
from app.recording.replay import replay_messages, run_replay
from app.runtime.heartbeat import HeartbeatPublisher
from app.runtime.messages import (
    Array,
    Codec,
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
from app.runtime.transport import TransportConfig, free_loopback_port, open_session

ROOT = Path(__file__).resolve().parents[2]


def _pose(seq: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [0.1 * seq, -0.2, 0.3]).as_matrix()
    T[:3, 3] = (0.4 + 0.01 * seq, -0.1, 0.3)
    return T


def session_messages(n_rounds: int, seed: int = 0) -> list[tuple[str, object]]:
    """(topic, message) of every recorded topic, ``n_rounds`` times, as a session sends them."""
    rng = np.random.default_rng(seed)
    out = []
    for seq in range(n_rounds):
        t = 1_700_000_000.0 + 0.15 * seq

        def h(source: str) -> Header:
            return Header(source=source, seq=seq, capture_time_s=t)

        cloud = synthetic_cloud(0.15 * seq, rng, seq=seq, capture_time_s=t, n_object=200, n_hand=50, n_background=50)
        obj, hand = cloud.points_m.to_numpy()[:200], cloud.points_m.to_numpy()[200:250]
        out += [
            (topics.CAMERA_CLOUD, cloud),
            (topics.PERCEPTION_TRACK, PerceptionTrack(
                header=h("perception"), object_points_m=Array.from_numpy(obj), hand_points_m=Array.from_numpy(hand),
                position_m=tuple(map(float, obj.mean(0))), velocity_mps=(0.01, 0.0, 0.0),
                covariance=Array.from_numpy(np.eye(6) * 1e-4), status="tracking", trial_uid="T1")),
            (topics.ROBOT_STATE, RobotState(header=h("sim"), joint_positions_rad=(0.1 * seq,) * 7, finger_width_m=0.08,
                                            T_world_ee=Array.from_numpy(_pose(seq)), trial_uid="T1")),
            (topics.POLICY_ACTION, PolicyAction(header=h("policy"), delta_pose=(0.01, 0, 0, 0, 0, 0.02), close=False,
                                                state_seq=seq, trial_uid="T1")),
            (topics.SAFETY_COMMAND, SafetyCommand(header=h("safety"), joint_targets_rad=(0.2,) * 7,
                                                  gripper_closed=False, protective_stop=False)),
            (topics.SAFETY_STATUS, SafetyStatus(header=h("safety"), protective_stop=False, estop_latched=False,
                                                hand_distance_m=0.3)),
            (topics.TRIAL_EVENT, TrialEvent(header=h("sim"), kind="grasp_close", detail={"attempt": seq})),
            (topics.CONTROL_ESTOP, EStop(header=h("dashboard"), engaged=seq % 2 == 1, reason="test")),
            (topics.CONTROL_SESSION, SessionControl(header=h("dashboard"), command="next")),
        ]
    return out


def encoded(msgs) -> list[tuple[str, bytes]]:
    codec = Codec()
    return [(topic, codec.encode(m)) for topic, m in msgs]


def by_topic(pairs) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    for topic, payload in pairs:
        out.setdefault(topic, []).append(payload)
    return out


# --- file format ----------------------------------------------------------------------------

def test_writer_round_trip_with_times_and_viewer_channels(tmp_path):
    msgs = session_messages(3)
    payloads = encoded(msgs)
    path = tmp_path / "s.mcap"
    writer = SessionMcapWriter(path, namespace="ns1")
    log_times = [1_800_000_000_000_000_000 + 1_000_000 * i for i in range(len(payloads))]
    for (topic, payload), t in zip(payloads, log_times):
        writer.write(topic, payload, t)
    writer.write(topics.TRIAL_EVENT, b"\x00not msgpack", log_times[-1] + 1)
    writer.close()
    assert writer.unstamped == 1 and writer.viewer_errors == 0

    reader = RecordingReader(path)
    raw = list(reader.messages())
    assert reader.complete is True and reader.metadata["namespace"] == "ns1"
    assert [(m.topic, m.payload) for m in raw] == payloads + [(topics.TRIAL_EVENT, b"\x00not msgpack")]
    assert [m.log_time_ns for m in raw] == log_times + [log_times[-1] + 1]
    assert [m.publish_time_ns for m in raw[:-1]] == [round(m.header.capture_time_s * 1e9) for _, m in msgs]
    assert raw[-1].publish_time_ns == raw[-1].log_time_ns  # no header: stamped on receipt
    assert [m.sequence for m in raw[:-1]] == [m.header.seq for _, m in msgs]
    assert [m.payload for m in reader.messages([topics.ROBOT_STATE])] == by_topic(payloads)[topics.ROBOT_STATE]

    # a standard reader sees a complete, indexed file with the viewer schemas
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {s.name: s.encoding for s in summary.schemas.values()}
    assert schemas["foxglove.PointCloud"] == schemas["foxglove.FrameTransform"] == "jsonschema"
    assert schemas["handover.CameraCloud"] == ""
    channels = {c.topic: c.message_encoding for c in summary.channels.values()}
    assert {t: channels[t] for t in topics.TYPES} == dict.fromkeys(topics.TYPES, RAW_ENCODING)
    assert channels[mcap_viewer.CLOUD_TOPIC] == channels[mcap_viewer.TF_TOPIC] == "json"

    # viewer channels carry the clouds and poses in the world frame
    views = list(RecordingReader(path).messages(encodings=["json"]))
    clouds = [msgspec.json.decode(m.payload, type=mcap_viewer.PointCloud) for m in views
              if m.topic == mcap_viewer.CLOUD_TOPIC]
    first_cloud = msgs[0][1]
    packed = np.frombuffer(clouds[0].data, dtype=[(f.name, "<f4" if f.type == 7 else "u1") for f in clouds[0].fields])
    assert clouds[0].frame_id == "world" and clouds[0].point_stride == packed.dtype.itemsize == 13
    np.testing.assert_array_equal(np.column_stack([packed["x"], packed["y"], packed["z"]]),
                                  first_cloud.points_m.to_numpy())
    np.testing.assert_array_equal(packed["label"], first_cloud.labels.to_numpy())
    ee = [msgspec.json.decode(m.payload, type=mcap_viewer.FrameTransform) for m in views
          if m.topic == mcap_viewer.TF_TOPIC]
    ee = [f for f in ee if f.child_frame_id == "ee"]
    assert len(ee) == 3
    q = ee[2].rotation
    np.testing.assert_allclose(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), _pose(2)[:3, :3], atol=1e-12)
    assert (ee[2].translation.x, ee[2].timestamp.sec) == (_pose(2)[0, 3], int(msgs[0][1].header.capture_time_s))
    track = msgspec.json.decode(next(m.payload for m in views if m.topic == mcap_viewer.TRACK_TOPIC),
                                type=mcap_viewer.PointCloud)
    parts = np.frombuffer(track.data, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("part", "u1")])["part"]
    assert np.bincount(parts).tolist() == [200, 50, 1]


def test_viewer_channels_are_optional_and_files_are_never_overwritten(tmp_path):
    path = tmp_path / "s.mcap"
    writer = SessionMcapWriter(path, McapConfig(viewer=False, compression="lz4"), namespace="ns1")
    writer.write(*encoded(session_messages(1))[0], 1)
    writer.close()
    assert [m.topic for m in RecordingReader(path).messages(encodings=None)] == [topics.CAMERA_CLOUD]
    with pytest.raises(FileExistsError):
        SessionMcapWriter(path, namespace="ns1")
    assert next_free_path(path) == tmp_path / "s.1.mcap"
    (tmp_path / "s.1.mcap").touch()
    assert next_free_path(path) == tmp_path / "s.2.mcap"
    assert next_free_path(tmp_path / "new.mcap") == tmp_path / "new.mcap"


def test_bad_files_and_settings_are_refused_with_the_reason(tmp_path):
    with pytest.raises(McapFileError, match="no such MCAP file"):
        RecordingReader(tmp_path / "missing.mcap")
    text = tmp_path / "notes.mcap"
    text.write_text("these are notes, not a recording\n" * 10)
    with pytest.raises(McapFileError, match="not a readable MCAP file"):
        list(RecordingReader(text).messages())
    with pytest.raises(ValueError, match="flush_interval_s must be > 0"):
        McapConfig(flush_interval_s=0)
    with pytest.raises(ValueError, match="compression 'zip'"):
        McapConfig(compression="zip")


def test_a_file_cut_short_yields_the_messages_of_its_complete_chunks(tmp_path):
    """Every byte count a crash could leave: the reader returns the chunks wholly on disk, never raises."""
    payloads = encoded(session_messages(2))
    per_chunk = 6
    path = tmp_path / "s.mcap"
    writer = SessionMcapWriter(path, McapConfig(viewer=False), namespace="ns1")
    for i, (topic, payload) in enumerate(payloads):
        writer.write(topic, payload, i)
        if i % per_chunk == per_chunk - 1:
            writer.flush()
    writer.close()
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) * per_chunk == len(payloads)
    chunk_ends = [c.chunk_start_offset + c.chunk_length for c in chunks]
    data = path.read_bytes()
    for cut in sorted({*range(0, len(data), 97), *chunk_ends, *(e - 1 for e in chunk_ends)}):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        reader = RecordingReader(tmp_path / "cut.mcap")
        got = [(m.topic, m.payload) for m in reader.messages()]
        assert got == payloads[:per_chunk * sum(e <= cut for e in chunk_ends)], f"cut at byte {cut}"
        assert reader.complete is False


# --- over Zenoh -----------------------------------------------------------------------------

def _wait(predicate, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def blocking_publishers(session, ns: str) -> dict:
    """One publisher per recorded topic that blocks rather than drops: a test sends every message."""
    return {t: session.declare_publisher(topics.key(ns, t), congestion_control=zenoh.CongestionControl.BLOCK)
            for t in topics.TYPES}


def test_node_records_every_topic_in_order_over_zenoh(tmp_path):
    endpoint, ns = f"tcp/127.0.0.1:{free_loopback_port()}", "mcaptest"
    probe = Codec().encode(TrialEvent(header=Header(source="probe", seq=0, capture_time_s=0.0), kind="probe"))
    payloads = encoded(session_messages(4))
    node_session = open_session(TransportConfig(listen=(endpoint,), namespace=ns))
    try:
        node = McapNode(node_session, ns, tmp_path / "s.mcap")
        pub_session = open_session(TransportConfig(listen=(), connect=(endpoint,), namespace=ns))
        try:
            pubs = blocking_publishers(pub_session, ns)
            while node.stats()["written"].get(topics.TRIAL_EVENT, 0) == 0:  # until the subscriptions reach us
                pubs[topics.TRIAL_EVENT].put(probe)
                time.sleep(0.05)
            for topic, payload in payloads:
                pubs[topic].put(payload)
            _wait(lambda: node.stats()["messages"] - node.stats()["written"][topics.TRIAL_EVENT] >=
                  len(payloads) - 4)
            _wait(lambda: node.stats()["written"][topics.TRIAL_EVENT] >= 4 + 1)
        finally:
            pub_session.close()
        node.close()
    finally:
        node_session.close()
    stats = node.stats()
    assert stats["errors"] == 0 and stats["unstamped"] == 0
    reader = RecordingReader(stats["path"])
    got = [(m.topic, m.payload) for m in reader.messages() if m.payload != probe]
    assert reader.complete is True
    assert by_topic(got) == by_topic(payloads)  # every payload, identical, in order per topic
    assert reader.metadata["namespace"] == ns


def test_replay_keeps_the_recorded_order_and_spacing():
    clock = [0.0]
    sent_at = []
    gaps_s = [0.0, 0.2, 0.2, 1.0, 0.05]
    log_ns = np.cumsum([round(g * 1e9) for g in gaps_s]) + 5_000_000_000
    msgs = [RecordedMessage("robot/state", bytes([i]), int(t), 0, i, RAW_ENCODING) for i, t in enumerate(log_ns)]

    def sleep(dt):
        clock[0] += dt

    sent = replay_messages(msgs, lambda topic, payload: sent_at.append((clock[0], payload)), speed=2.0,
                           clock=lambda: clock[0], sleep=sleep)
    assert sent == {"robot/state": 5}
    assert [p for _, p in sent_at] == [m.payload for m in msgs]
    np.testing.assert_allclose([t for t, _ in sent_at], (log_ns - log_ns[0]) / 1e9 / 2.0, atol=1e-9)
    with pytest.raises(ValueError, match="speed must be > 0"):
        replay_messages(msgs, print, speed=0)


def test_a_paused_replay_goes_on_at_the_recorded_spacing():
    clock = [0.0]
    sent_at = []
    log_ns = [int(t * 1e9) for t in (1.0, 1.2, 1.4, 1.6)]
    msgs = [RecordedMessage("robot/state", bytes([i]), t, 0, i, RAW_ENCODING) for i, t in enumerate(log_ns)]

    def publish(topic, payload):
        sent_at.append(clock[0])
        if payload == bytes([1]):
            clock[0] += 10.0  # the process was stopped for 10 s after the second message

    replay_messages(msgs, publish, clock=lambda: clock[0], sleep=lambda dt: clock.__setitem__(0, clock[0] + dt))
    np.testing.assert_allclose(sent_at, [0.0, 0.2, 10.2, 10.4], atol=1e-9)  # no burst after the pause


def test_replay_republishes_a_recording_over_zenoh_with_its_spacing(tmp_path):
    """Payloads come back identical and in order; arrival gaps follow the recorded gaps within a
    loose tolerance (loopback delivery jitter, not a speed figure)."""
    endpoint, ns = f"tcp/127.0.0.1:{free_loopback_port()}", "replaytest"
    payloads = encoded([m for m in session_messages(6) if m[0] in (topics.ROBOT_STATE, topics.TRIAL_EVENT)])
    gaps_s = [0.0] + [0.25 if i % 3 else 0.05 for i in range(1, len(payloads))]
    log_ns = (np.cumsum(gaps_s) * 1e9).astype(np.int64) + 1_800_000_000_000_000_000
    path = tmp_path / "r.mcap"
    writer = SessionMcapWriter(path, namespace="recorded")
    for (topic, payload), t in zip(payloads, log_ns):
        writer.write(topic, payload, int(t))
    writer.write(topics.CAMERA_CLOUD, encoded(session_messages(1))[0][1], int(log_ns[-1]))
    writer.close()

    received: list[tuple[float, str, bytes]] = []
    lock = threading.Lock()
    listener = open_session(TransportConfig(listen=(endpoint,), namespace=ns))
    try:
        def on(topic):
            def cb(sample):
                with lock:
                    received.append((time.monotonic(), topic, sample.payload.to_bytes()))
            return cb

        subs = [listener.declare_subscriber(topics.key(ns, t), on(t)) for t in topics.TYPES]
        token = listener.liveliness().declare_token(topics.node_key(ns, "listener"))
        with HeartbeatPublisher(listener, ns, "listener"):
            stats = run_replay(path, TransportConfig(listen=(), connect=(endpoint,), namespace=ns),
                               only=(topics.ROBOT_STATE, topics.TRIAL_EVENT), wait_for=("listener",))
            _wait(lambda: len(received) >= len(payloads), 10)
        token.undeclare()
        for s in subs:
            s.undeclare()
    finally:
        listener.close()
    assert stats["sent"] == {topics.ROBOT_STATE: 6, topics.TRIAL_EVENT: 6} and stats["complete"] is True
    assert stats["recorded_namespace"] == "recorded"
    assert [(t, p) for _, t, p in received] == payloads  # the cloud was left out by --topics
    arrival_gaps = np.diff([t for t, _, _ in received])
    np.testing.assert_allclose(arrival_gaps, gaps_s[1:], atol=0.08)


# --- a killed recorder process --------------------------------------------------------------

RECORDER = textwrap.dedent("""
    import sys
    from app.nodes.mcap_node import run_mcap_node
    from app.runtime.transport import TransportConfig
    out, endpoint, ns = sys.argv[1:]
    run_mcap_node(out, TransportConfig(listen=(endpoint,), namespace=ns))
""")


def test_sigkilled_recorder_keeps_the_messages_of_its_completed_chunks(tmp_path):
    endpoint, ns = f"tcp/127.0.0.1:{free_loopback_port()}", "mcapkill"
    out = tmp_path / "session.mcap"
    # the node's own entry point (`handover node mcap` imports the whole CLI, seconds of start-up)
    proc = subprocess.Popen([sys.executable, "-c", RECORDER, str(out), endpoint, ns], cwd=ROOT, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    session = None
    try:
        session = open_session(TransportConfig(listen=(), connect=(endpoint,), namespace=ns))
        deadline = time.monotonic() + 30
        while not any(r.ok is not None for r in session.liveliness().get(topics.node_key(ns, "mcap"), timeout=1.0)):
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.poll() else "no node"
        pubs = blocking_publishers(session, ns)
        payloads = encoded(session_messages(6))
        half = len(payloads) // 2
        for topic, payload in payloads[:half]:
            pubs[topic].put(payload)

        def on_disk() -> int:  # the recorder's file, read while it is being written
            return sum(1 for _ in RecordingReader(out).messages()) if out.exists() else 0

        _wait(lambda: on_disk() >= half)   # flushed within flush_interval_s (1 s)
        for topic, payload in payloads[half:]:
            pubs[topic].put(payload)
        proc.send_signal(signal.SIGKILL)   # at once: this burst is still in the chunk in progress
        proc.wait(timeout=10)
        assert proc.returncode == -signal.SIGKILL
    finally:
        if session is not None:
            session.close()
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)
    reader = RecordingReader(out)
    got, sent = by_topic((m.topic, m.payload) for m in reader.messages()), by_topic(payloads)
    assert reader.complete is False            # no summary or footer: it never closed
    for topic, before_kill in by_topic(payloads[:half]).items():
        kept = got.get(topic, [])
        assert len(kept) >= len(before_kill), topic    # every message of the completed chunks ...
        assert kept == sent[topic][:len(kept)], topic  # ... exact, in order, nothing invented


def test_node_cli_records_to_out_and_needs_it(tmp_path, capsys):
    from app.cli.live import McapOptions, node
    from app.cli.main import main

    for argv in (["node", "mcap"], ["node", "perception", "--out", str(tmp_path / "s.mcap")]):
        with pytest.raises(SystemExit) as refused:  # --out belongs to the mcap node, which needs it
            main(argv)
        assert refused.value.code == 2 and "--out" in capsys.readouterr().err
    node(McapOptions(out=tmp_path / "s.mcap", duration_s=0.2))
    node(McapOptions(out=tmp_path / "s.mcap", duration_s=0.2))   # a second start: a new file beside the first
    assert "path " + str(tmp_path / "s.1.mcap") in capsys.readouterr().out
    for path in (tmp_path / "s.mcap", tmp_path / "s.1.mcap"):
        reader = RecordingReader(path)
        assert list(reader.messages()) == [] and reader.complete is True


def test_replay_refuses_unknown_topics_and_missing_files(tmp_path):
    from app.cli.live import replay
    from core.errors import InputError, UsageError

    with pytest.raises(InputError, match="no such MCAP file"):
        replay(tmp_path / "missing.mcap")
    SessionMcapWriter(tmp_path / "s.mcap", namespace="ns1").close()
    with pytest.raises(UsageError, match="unknown topic 'camera/clouds'; recorded topics are: camera/cloud, "):
        replay(tmp_path / "s.mcap", topics=("camera/clouds",))


def test_live_session_adds_the_mcap_node_and_trials_wait_for_it(tmp_path):
    from app.runtime.graph import session_specs

    common = dict(host="127.0.0.1", port=8080, seed=0, db=None, config_file=None, gui=False)
    specs = {s.name: s for s in session_specs("expert", "tcp/127.0.0.1:7447", "ns1", mcap=tmp_path / "s.mcap",
                                              **common)}
    argv = specs["mcap"].argv
    assert argv[argv.index("node") + 1] == "mcap" and argv[argv.index("--out") + 1] == str(tmp_path / "s.mcap")
    assert "mcap" in specs["sim"].argv[specs["sim"].argv.index("--wait-for"):]
    assert "mcap" not in {s.name for s in session_specs("expert", "tcp/127.0.0.1:7447", "ns1", **common)}
