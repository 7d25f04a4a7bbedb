"""Zenoh sessions from the factory, on loopback only: messages and liveliness cross between
two sessions, and the default configuration opens no socket beyond loopback (checked by
inspecting this process's sockets, never by sending traffic)."""

from __future__ import annotations

import ipaddress
import json
import queue
import socket
import time

import numpy as np
import psutil
import pytest
import zenoh

from app.runtime.messages import Array, CameraCloud, Codec, Decoder, Header, topics
from app.runtime.transport import TransportConfig, check_endpoint, declare_liveliness, open_session, zenoh_config

NS = "pytest"
TIMEOUT_S = 5.0


def free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def pair():
    """A listening peer and a peer connected to it, both on 127.0.0.1."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    a = open_session(TransportConfig(listen=(endpoint,), namespace=NS))
    try:
        b = open_session(TransportConfig(listen=(), connect=(endpoint,), namespace=NS))
        try:
            yield a, b
        finally:
            b.close()
    finally:
        a.close()


def cloud(n: int) -> CameraCloud:
    rng = np.random.default_rng(3)
    return CameraCloud(
        header=Header(source="camera", seq=1, capture_time_s=time.time()),
        points_m=Array.from_numpy(rng.uniform(-1, 1, (n, 3)).astype(np.float32)),
        labels=Array.from_numpy(rng.integers(0, 3, n, dtype=np.uint8)),
        T_world_camera=Array.from_numpy(np.eye(4)),
    )


def test_camera_cloud_crosses_between_two_sessions(pair):
    a, b = pair
    key = topics.key(NS, topics.CAMERA_CLOUD)
    decoder = Decoder(CameraCloud)
    received: queue.Queue = queue.Queue()
    sub = b.declare_subscriber(key, lambda s: received.put(decoder.decode(s.payload)))
    try:
        msg = cloud(1024)
        payload = Codec().encode(msg)
        deadline = time.monotonic() + TIMEOUT_S
        got = None
        while got is None and time.monotonic() < deadline:
            a.put(key, payload)  # repeated until the subscription has reached the publisher
            try:
                got = received.get(timeout=0.1)
            except queue.Empty:
                pass
        assert got == msg
        np.testing.assert_array_equal(got.points_m.to_numpy(), msg.points_m.to_numpy())
        assert got.points_m.to_numpy().shape == (1024, 3)
        assert sum(decoder.counters.values()) == 0
    finally:
        sub.undeclare()


def test_liveliness_token_is_seen_and_its_loss_too(pair):
    a, b = pair
    key = topics.node_key(NS, "camera")
    events: queue.Queue = queue.Queue()
    sub = b.liveliness().declare_subscriber(
        topics.key(NS, topics.NODE) + "/*", lambda s: events.put((str(s.key_expr), s.kind)), history=True
    )
    try:
        token = declare_liveliness(a, NS, "camera")
        assert events.get(timeout=TIMEOUT_S) == (key, zenoh.SampleKind.PUT)
        replies = b.liveliness().get(topics.key(NS, topics.NODE) + "/**", timeout=TIMEOUT_S)
        assert key in {str(r.ok.key_expr) for r in replies if r.ok is not None}
        token.undeclare()
        assert events.get(timeout=TIMEOUT_S) == (key, zenoh.SampleKind.DELETE)
    finally:
        sub.undeclare()


def test_client_mode_joins_a_listening_peer():
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    hub = open_session(TransportConfig(listen=(endpoint,)))
    try:
        client = open_session(TransportConfig(mode="client", listen=(), connect=(endpoint,)))
        try:
            assert str(hub.info.zid()) in {str(z) for z in client.info.peers_zid() + client.info.routers_zid()}
        finally:
            client.close()
    finally:
        hub.close()


def _is_loopback(ip: str) -> bool:
    return ipaddress.ip_address(ip.split("%")[0]).is_loopback


def _sockets() -> dict:
    return {(c.fd, c.type, c.laddr, c.raddr): c for c in psutil.Process().net_connections(kind="inet")}


def test_default_config_opens_only_loopback_sockets():
    before = _sockets()
    session = open_session(TransportConfig())
    try:
        deadline = time.monotonic() + 1.0  # scouting, if it ran, starts within the open
        while time.monotonic() < deadline:
            new = [c for k, c in _sockets().items() if k not in before]
            assert new, "the default session should listen on loopback"
            for c in new:
                assert c.type == socket.SOCK_STREAM, f"unexpected UDP socket {c}"
                assert _is_loopback(c.laddr.ip), f"socket bound beyond loopback: {c}"
                assert not c.raddr or _is_loopback(c.raddr.ip), f"connection beyond loopback: {c}"
            time.sleep(0.1)
        assert any(c.status == psutil.CONN_LISTEN and c.laddr.ip == "127.0.0.1" for c in new)
    finally:
        session.close()


def test_default_zenoh_config_is_explicit():
    z = zenoh_config(TransportConfig())
    assert json.loads(z.get_json("mode")) == "peer"
    assert json.loads(z.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(z.get_json("connect/endpoints")) == []
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    assert json.loads(z.get_json("scouting/gossip/enabled")) is True


@pytest.mark.parametrize(
    "kwargs",
    [
        {"mode": "router"},
        {"mode": "client"},  # listens by default, and names no router
        {"mode": "client", "listen": ()},
        {"listen": "tcp/127.0.0.1:0"},
        {"listen": ("127.0.0.1:7447",)},
        {"connect": ("tcp/127.0.0.1:0",)},
        {"connect": ("ws/127.0.0.1:7447",)},
        {"namespace": "a/b"},
    ],
)
def test_bad_transport_configs_are_refused(kwargs):
    with pytest.raises(ValueError):
        TransportConfig(**kwargs)


@pytest.mark.parametrize(
    "endpoint", ["tcp/127.0.0.1:7447", "udp/[::1]:0", "tcp/robot-pc.lab:7447", "tcp/10.0.0.2:7447#iface=eth0"]
)
def test_good_endpoints_pass(endpoint):
    assert check_endpoint(endpoint) == endpoint
