"""The node runtime (app/runtime/node.py) and the graph it enforces (app/runtime/graph.py), on a
stand-in session that delivers payloads straight to the subscribers' callbacks."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from app.runtime.graph import GRAPH, GraphError, publishers_of, session_specs, subscribers_of
from app.runtime.messages import Array, Codec, EStop, Header, RobotState, topics
from app.runtime.node import TICK, Event, Inbox, Node


class FakeSession:
    """Just what a node declares on a Zenoh session; ``put`` calls the subscribers of a key."""

    def __init__(self):
        self.subscribers: dict[str, list] = {}
        self.published: dict[str, list[bytes]] = {}

    def declare_subscriber(self, key, callback):
        self.subscribers.setdefault(key, []).append(callback)
        return _Entity(lambda: self.subscribers[key].remove(callback))

    def declare_publisher(self, key, **_):
        self.published.setdefault(key, [])
        return _Publisher(self.published[key])

    def put(self, key: str, payload: bytes) -> None:
        for callback in list(self.subscribers.get(key, ())):
            callback(_Sample(payload))


class _Sample:
    def __init__(self, payload: bytes):
        self.payload = _Payload(payload)


class _Payload(bytes):
    def to_bytes(self) -> bytes:
        return bytes(self)


class _Entity:
    def __init__(self, undeclare):
        self._undeclare = undeclare

    def undeclare(self) -> None:
        self._undeclare()


class _Publisher:
    def __init__(self, sink: list):
        self.sink = sink

    def put(self, payload: bytes) -> None:
        self.sink.append(payload)

    def undeclare(self) -> None:
        pass


NS = "pytest-runtime"


def state(seq: int) -> bytes:
    return Codec().encode(RobotState(header=Header(source="test", seq=seq, capture_time_s=float(seq)),
                                     joint_positions_rad=(0.0,) * 7, finger_width_m=0.08,
                                     T_world_ee=Array.from_numpy(np.eye(4))))


class Echo(Node):
    """A policy-shaped node that records what its step sees; ``slow_s`` per step, ``fail_on`` seqs raise."""

    name = "policy"

    def __init__(self, session, *, queue_size=4, tick_s=None, drain=False, slow_s=0.0, fail_on=(), setup_error=None):
        super().__init__(session, NS, queue_size=queue_size, tick_s=tick_s)
        self.drain_on_close = drain
        self.seen: list[Event] = []
        self.slow_s, self.fail_on, self.setup_error = slow_s, set(fail_on), setup_error
        self.tore_down = threading.Event()
        self.started = threading.Event()
        self.actions = self.publisher(topics.POLICY_ACTION)
        self.states = self.subscribe(topics.ROBOT_STATE)
        self.tracks = self.subscribe(topics.PERCEPTION_TRACK, into=None)
        self.start()

    def setup(self) -> None:
        if self.setup_error is not None:
            raise self.setup_error

    def step(self, event: Event) -> None:
        self.started.set()
        time.sleep(self.slow_s)
        if not event.is_tick and event.message.header.seq in self.fail_on:
            raise RuntimeError("a step that fails")
        self.seen.append(event)

    def teardown(self) -> None:
        self.tore_down.set()


def wait_for(condition, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


def test_inbox_drops_the_oldest_when_full_and_counts_by_topic():
    inbox = Inbox(2)
    for seq in range(5):
        inbox.put(Event(topics.ROBOT_STATE, seq))
    assert [inbox.get_nowait().message, inbox.get_nowait().message, inbox.get_nowait()] == [3, 4, None]
    assert inbox.dropped[topics.ROBOT_STATE] == 3 and inbox.overflow == 3
    unbounded = Inbox(None)
    for seq in range(100):
        unbounded.put(seq)
    assert unbounded.overflow == 0 and unbounded.get(0.1) == 0
    with pytest.raises(ValueError):
        Inbox(0)


def test_steps_see_messages_in_order_bad_payloads_are_counted_and_a_failing_step_is_survived():
    session = FakeSession()
    node = Echo(session, queue_size=None, fail_on={2})
    key = topics.key(NS, topics.ROBOT_STATE)
    try:
        for seq in range(5):
            session.put(key, state(seq))
        session.put(key, b"\x00not msgpack")
        session.put(key, Codec().encode(EStop(header=Header(source="t", seq=0, capture_time_s=0.0), engaged=True)))
        wait_for(lambda: len(node.seen) == 4)
        assert [e.message.header.seq for e in node.seen] == [0, 1, 3, 4]
        assert all(e.topic == topics.ROBOT_STATE and e.received_ns > 0 for e in node.seen)
        counters = node.counters()
        assert counters["errors"] == 1
        assert counters["inputs"][topics.ROBOT_STATE]["decoder"]["malformed"] == 1
        assert counters["inputs"][topics.ROBOT_STATE]["decoder"]["wrong_type"] == 1
        assert node.states.latest.header.seq == 4
    finally:
        node.close()
    assert node.tore_down.is_set() and not session.subscribers[key]  # unsubscribed, worker ended


def test_an_input_kept_out_of_the_queue_only_updates_latest():
    session = FakeSession()
    node = Echo(session, queue_size=None)
    try:
        track_key = topics.key(NS, topics.PERCEPTION_TRACK)
        session.put(track_key, b"\x00bad")
        assert node.tracks.counters()["decoder"]["malformed"] == 1 and node.tracks.latest is None
        time.sleep(0.1)
        assert node.seen == []
    finally:
        node.close()


def test_a_full_queue_drops_the_oldest_message_for_the_newest():
    session = FakeSession()
    node = Echo(session, queue_size=1, slow_s=0.2)
    key = topics.key(NS, topics.ROBOT_STATE)
    try:
        session.put(key, state(0))
        wait_for(node.started.is_set)  # the worker is in its first step
        for seq in range(1, 6):
            session.put(key, state(seq))
        wait_for(lambda: len(node.seen) == 2)
        assert [e.message.header.seq for e in node.seen] == [0, 5]
        assert node.states.counters()["overflow"] == 4
    finally:
        node.close()


@pytest.mark.parametrize("drain", [True, False])
def test_close_drains_the_queue_only_when_asked(drain):
    session = FakeSession()
    node = Echo(session, queue_size=None, drain=drain, slow_s=0.05)
    key = topics.key(NS, topics.ROBOT_STATE)
    for seq in range(6):
        session.put(key, state(seq))
    wait_for(node.started.is_set)
    node.close()
    assert node.tore_down.is_set()
    if drain:
        assert [e.message.header.seq for e in node.seen] == list(range(6))
    else:
        assert len(node.seen) < 6


def test_ticks_come_at_their_period_between_messages():
    session = FakeSession()
    node = Echo(session, tick_s=0.02)
    try:
        time.sleep(0.5)
        session.put(topics.key(NS, topics.ROBOT_STATE), state(0))
        time.sleep(0.1)
    finally:
        node.close()
    ticks = [e for e in node.seen if e.topic == TICK]
    assert 10 <= len(ticks) <= 0.6 / 0.02 + 2  # about 30; a loaded machine may skip some, never burst
    assert [e.message.header.seq for e in node.seen if not e.is_tick] == [0]


def test_a_setup_error_is_raised_by_the_constructor_before_anything_subscribes():
    session = FakeSession()
    with pytest.raises(OSError, match="no store"):
        Echo(session, setup_error=OSError("no store"))
    assert not any(session.subscribers.values())


def test_a_node_may_only_use_the_topics_the_graph_gives_it():
    class Rogue(Node):
        name = "perception"

    node = Rogue(FakeSession(), NS)
    with pytest.raises(GraphError):
        node.subscribe(topics.SAFETY_COMMAND)
    with pytest.raises(GraphError):
        node.publisher(topics.SAFETY_COMMAND)

    class Stranger(Node):
        name = "camera"

    with pytest.raises(GraphError):
        Stranger(FakeSession(), NS)


def test_every_topic_of_the_graph_has_a_publisher_and_a_subscriber():
    for topic in topics.TYPES:
        assert publishers_of(topic), f"nobody publishes {topic}"
        assert set(subscribers_of(topic)) - {"mcap"}, f"only the recorder reads {topic}"
    assert publishers_of(topics.SAFETY_COMMAND) == ("safety",)  # the robot takes commands from the safety node only


def test_the_session_starts_graph_nodes_and_the_simulator_waits_for_all_the_others(tmp_path):
    specs = session_specs("servo", "tcp/127.0.0.1:7447", "ns1", host="127.0.0.1", port=8080, seed=0,
                          db=tmp_path / "s.db", config_file=None, gui=False, mcap=tmp_path / "s.mcap")
    names = [s.name for s in specs]
    assert set(names) == set(GRAPH)
    sim = specs[names.index("sim")].argv
    waits = sim[sim.index("--wait-for") + 1:]
    assert sorted(waits) == sorted(n for n in names if n != "sim")
