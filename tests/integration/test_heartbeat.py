"""Heartbeats: the status rule, the message on the wire, and publisher and monitor over two
real Zenoh sessions on loopback."""

from __future__ import annotations

import os
import time

import pytest

from app.runtime.heartbeat import HeartbeatMonitor, HeartbeatPublisher, node_status
from app.runtime.messages import Codec, Decoder, Header, Heartbeat, topics
from app.runtime.transport import TransportConfig, declare_liveliness, free_loopback_port, open_session

NS = "pytest-heartbeat"
TIMEOUT_S = 10.0


@pytest.mark.parametrize("last_beat_s, token, now_s, expected", [
    (9.8, "present", 10.0, "alive"),
    (9.5, "present", 10.0, "alive"),  # exactly at the timeout still counts
    (9.4, "present", 10.0, "stale"),
    (9.8, "unseen", 10.0, "alive"),  # heartbeats without a token (yet)
    (None, "present", 10.0, "stale"),  # a token but no beat yet
    (None, "unseen", 10.0, "stale"),
    (9.9, "vanished", 10.0, "gone"),  # the token's loss wins over a recent beat
    (None, "vanished", 10.0, "gone"),
])
def test_node_status(last_beat_s, token, now_s, expected):
    assert node_status(last_beat_s, token, now_s, timeout_s=0.5) == expected


def test_heartbeat_round_trips_and_has_a_per_node_key():
    beat = Heartbeat(header=Header(source="camera", seq=3, capture_time_s=1.5), node="camera", host="lab-pc",
                     pid=4242, uptime_s=0.6, period_s=0.2)
    assert Decoder(Heartbeat).decode(Codec().encode(beat)) == beat
    assert topics.heartbeat_key("lab-1", "camera") == "handover/lab-1/heartbeat/camera"
    with pytest.raises(ValueError):
        topics.heartbeat_key("lab-1", "cam/era")


def test_heartbeat_refuses_a_bad_period():
    with pytest.raises(ValueError, match="period_s"):
        HeartbeatPublisher(None, NS, "camera", period_s=0.0)


def wait_for(condition, what: str):
    deadline = time.monotonic() + TIMEOUT_S
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def test_monitor_sees_alive_then_stale_then_gone_and_drops_bad_beats():
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    monitor_session = open_session(TransportConfig(listen=(endpoint,), namespace=NS))
    try:
        monitor = HeartbeatMonitor(monitor_session, NS, timeout_s=0.3)
        node_session = open_session(TransportConfig(listen=(), connect=(endpoint,), namespace=NS))
        try:
            token = declare_liveliness(node_session, NS, "camera")
            publisher = HeartbeatPublisher(node_session, NS, "camera", period_s=0.05)
            wait_for(lambda: monitor.status("camera") == "alive", "camera alive")
            seen = monitor.seen("camera")
            assert seen.token == "present"
            assert seen.beat.pid == os.getpid() and seen.beat.node == "camera" and seen.beat.period_s == 0.05
            wait_for(lambda: monitor.seen("camera").beat.header.seq >= 3, "more beats")
            assert monitor.seen("camera").beat.uptime_s > seen.beat.uptime_s

            node_session.put(topics.heartbeat_key(NS, "camera"), b"\x00not msgpack")
            wait_for(lambda: monitor.decoder.counters["malformed"] == 1, "the bad payload counted")

            publisher.close()  # the process lives on, its token too: stale, not gone
            wait_for(lambda: monitor.status("camera") == "stale", "camera stale")
            assert monitor.seen("camera").token == "present"
            token.undeclare()
            wait_for(lambda: monitor.status("camera") == "gone", "camera gone")
            assert monitor.statuses() == {"camera": "gone"}
            assert monitor.status("never-seen") == "stale"
        finally:
            node_session.close()
        monitor.close()
    finally:
        monitor_session.close()


def test_monitor_started_late_sees_tokens_declared_before_it():
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    node_session = open_session(TransportConfig(listen=(endpoint,), namespace=NS))
    try:
        token = declare_liveliness(node_session, NS, "robot")
        monitor_session = open_session(TransportConfig(listen=(), connect=(endpoint,), namespace=NS))
        try:
            monitor = HeartbeatMonitor(monitor_session, NS)
            wait_for(lambda: monitor.seen("robot").token == "present", "the robot's token from history")
            assert monitor.status("robot") == "stale"  # a token but no heartbeat
            monitor.close()
        finally:
            monitor_session.close()
        token.undeclare()
    finally:
        node_session.close()
