"""Perception node: the pure step on messages, and the node over real Zenoh sessions on
loopback (127.0.0.1 with explicit ports), in this process and in a spawned one."""

from __future__ import annotations

import multiprocessing as mp
import queue
import time

import numpy as np
import pytest

from app.bench.pipeline import bench_transport_perception, synthetic_cloud
from app.nodes.perception_node import PerceptionNode, perception_step, run_perception_node
from app.runtime.messages import Array, Codec, Decoder, Header, PerceptionTrack, RobotState, topics
from app.runtime.transport import TransportConfig, free_loopback_port, open_session
from perception.pipeline import Perception, PerceptionConfig

NS = "pytest-perception"
TIMEOUT_S = 10.0


def test_perception_step_keeps_capture_time_and_tracks():
    perception = Perception(PerceptionConfig())
    rng = np.random.default_rng(1)
    for i in range(3):
        cloud = synthetic_cloud(i / 30, rng, seq=i, capture_time_s=1000.0 + i / 30)
        track = perception_step(perception, cloud, seq=i)
    assert isinstance(track, PerceptionTrack)
    assert track.header.capture_time_s == cloud.header.capture_time_s
    assert track.header.seq == 2
    assert track.status == "tracking"
    assert track.object_points_m.to_numpy().shape == (1024, 3)
    assert 0 < track.hand_points_m.to_numpy().shape[0] <= 512
    assert track.covariance.shape == (6, 6)
    assert np.allclose(track.position_m, cloud.points_m.to_numpy()[:1024].mean(axis=0), atol=0.02)
    # round-trips the wire
    assert Decoder(PerceptionTrack).decode(Codec().encode(track)) == track


def test_perception_step_without_object_reads_lost():
    cloud = synthetic_cloud(0.0, np.random.default_rng(2), n_object=0, capture_time_s=5.0)
    track = perception_step(Perception(), cloud, seq=0)
    assert track.status == "lost"  # tracker "init" has no wire status
    assert track.object_points_m.shape == (0, 3)
    Codec().encode(track)  # NaN position still encodes


def _collect_tracks(session, clouds, expect: int, timeout_s: float = TIMEOUT_S):
    """Publish clouds until one is answered (subscription routing), then ``clouds``; return
    the tracks answering ``clouds`` by capture time."""
    codec, decoder = Codec(), Decoder(PerceptionTrack)
    got: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(topics.key(NS, topics.PERCEPTION_TRACK),
                                     lambda s: got.put(decoder.decode(s.payload)))
    try:
        rng = np.random.default_rng(7)
        key = topics.key(NS, topics.CAMERA_CLOUD)
        deadline = time.monotonic() + timeout_s
        answered = False
        i = 0
        while not answered:
            assert time.monotonic() < deadline, "node never answered"
            session.put(key, codec.encode(synthetic_cloud(i / 30, rng, seq=10_000 + i)))
            i += 1
            try:
                answered = got.get(timeout=0.1) is not None
            except queue.Empty:
                pass
        time.sleep(0.2)
        while not got.empty():
            got.get_nowait()
        want = {c.header.capture_time_s for c in clouds}
        for c in clouds:
            session.put(key, codec.encode(c) if not isinstance(c, bytes) else c)
            time.sleep(1 / 30)
        tracks = {}
        while len(tracks) < expect and time.monotonic() < deadline:
            try:
                t = got.get(timeout=0.1)
            except queue.Empty:
                continue
            if t is not None and t.header.capture_time_s in want:
                tracks[t.header.capture_time_s] = t
        assert sum(decoder.counters.values()) == 0
        return tracks
    finally:
        sub.undeclare()


def _clouds(n: int, seq0: int = 0):
    rng = np.random.default_rng(11)
    t0 = time.time()
    return [synthetic_cloud(i / 30, rng, seq=seq0 + i, capture_time_s=t0 + 100 + i / 30) for i in range(n)]


def test_node_in_another_process_answers_every_cloud():
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    ctx = mp.get_context("spawn")
    stop, ready, results = ctx.Event(), ctx.Event(), ctx.Queue()
    proc = ctx.Process(target=run_perception_node, daemon=True,
                       args=(TransportConfig(listen=(endpoint,), namespace=NS),),
                       kwargs={"duration_s": 60.0, "stop_event": stop, "ready_event": ready, "result_queue": results})
    proc.start()
    try:
        assert ready.wait(30.0), "node process did not start"
        session = open_session(TransportConfig(listen=(), connect=(endpoint,), namespace=NS))
        try:
            clouds = _clouds(20)
            tracks = _collect_tracks(session, clouds, expect=20)
        finally:
            session.close()
        assert len(tracks) == 20
        assert all(t.status == "tracking" for t in tracks.values())
        assert all(t.header.source == "perception" for t in tracks.values())
        stop.set()
        stats = results.get(timeout=10.0)
        assert sum(stats["decoder"].values()) == 0 and stats["errors"] == 0
        assert stats["published"] >= 20
        assert all(c.header.seq in stats["step_times_s"] for c in clouds)
        proc.join(timeout=10.0)
        assert proc.exitcode == 0
    finally:
        stop.set()
        proc.join(timeout=5.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=5.0)


def test_malformed_clouds_are_counted_and_dropped_and_node_keeps_answering():
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    node_session = open_session(TransportConfig(listen=(endpoint,), namespace=NS))
    try:
        node = PerceptionNode(node_session, NS, PerceptionConfig())
        try:
            session = open_session(TransportConfig(listen=(), connect=(endpoint,), namespace=NS))
            try:
                key = topics.key(NS, topics.CAMERA_CLOUD)
                before = _collect_tracks(session, _clouds(3), expect=3)
                assert len(before) == 3
                other = RobotState(header=Header(source="robot", seq=0, capture_time_s=0.0),
                                   joint_positions_rad=(0.0,) * 7, finger_width_m=0.04,
                                   T_world_ee=Array.from_numpy(np.eye(4)))
                for payload in (b"\x00not msgpack", b"", Codec().encode(other)):
                    session.put(key, payload)
                deadline = time.monotonic() + TIMEOUT_S
                while sum(node.inbox.decoder.counters.values()) < 3 and time.monotonic() < deadline:
                    time.sleep(0.02)
                assert node.inbox.decoder.counters["malformed"] == 2
                assert node.inbox.decoder.counters["wrong_type"] == 1
                after = _collect_tracks(session, _clouds(5, seq0=100), expect=5)
                assert len(after) == 5
                assert node.errors == 0
            finally:
                session.close()
        finally:
            node.close()
    finally:
        node_session.close()


@pytest.mark.slow
def test_bench_transport_perception_short_run():
    out = bench_transport_perception(frames=120, fps=30.0)
    for name in ("transport_perception_latency_ms", "perception_node_step_ms", "frames_lost"):
        assert name in out
        assert {"median", "p95", "p99", "unit", "n"} <= set(out[name])
    assert out["frames_lost"]["median"] == 0
    lat = out["transport_perception_latency_ms"]
    assert lat["n"] == 120 and lat["unit"] == "ms"
    assert 0 < lat["median"] < 1000
    assert out["perception_node_step_ms"]["n"] == 120
    assert lat["median"] >= out["perception_node_step_ms"]["median"] * 0.5
