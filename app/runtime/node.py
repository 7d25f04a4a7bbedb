"""The node runtime: what every node shares, so that a node is only its step.

A node (:class:`Node`) declares in its constructor what it subscribes to (:meth:`Node.subscribe`)
and publishes (:meth:`Node.publisher`), within its entry of the graph
(:data:`app.runtime.graph.GRAPH`), and supplies :meth:`Node.step`, which the runtime calls
for every event in turn, in one worker thread that the runtime owns: dora's node as a loop
over events. An event is a message that arrived on a subscribed topic, or a tick every
``tick_s`` when the node asks for ticks. The runtime owns the rest: the Zenoh subscriptions
and the hand-over from Zenoh's callback threads to the worker, the worker thread, stop, the
heartbeat and liveliness token (:meth:`Node.announce`) and the counters (per input: bad
payloads by reason and messages dropped unread; per output: messages published; steps that
raised).

Each subscribed message goes where its subscription says: onto the node's event queue (the
default), into an :class:`Inbox` of its own that the node polls, or nowhere (the node reads
the newest one, ``Input.latest``, or acts on it at once in ``on_message``, which runs on
Zenoh's callback thread and must be quick). The event queue is bounded (``queue_size``): when
it is full the oldest event is dropped and counted, so a slow step never builds up latency
and a callback never blocks; ``queue_size=None`` keeps every event (a recorder, which may
drop nothing).

:func:`run_node` runs a node as a process: it opens the session, builds the node, announces
it, and closes everything on SIGINT/SIGTERM, a stop event or a duration.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import queue
import signal
import threading
import time
from typing import Any, Callable, ClassVar

from app.runtime.graph import GRAPH, GraphError
from app.runtime.heartbeat import HeartbeatPublisher
from app.runtime.messages import Codec, Decoder, Message, topics
from app.runtime.supervisor import exit_with_supervisor
from app.runtime.transport import TransportConfig, declare_liveliness, open_session

_log = logging.getLogger(__name__)

TICK = "tick"  #: the topic of a tick event
EVENTS = "events"  #: ``Node.subscribe(into=EVENTS)``: onto the node's event queue
_STOP = object()


@dataclasses.dataclass(frozen=True, slots=True)
class Event:
    """One input of a step: a ``message`` that arrived on ``topic`` (the decoded message, or
    the payload's bytes for a raw input) at ``received_ns`` (``time.time_ns()``), or a tick
    (``topic == TICK``, no message)."""

    topic: str
    message: Any = None
    received_ns: int = 0

    @property
    def is_tick(self) -> bool:
        return self.topic == TICK

    @property
    def received_s(self) -> float:
        return self.received_ns * 1e-9


class Inbox:
    """A queue from Zenoh's callback threads to a worker: bounded by ``size`` (None: unbounded),
    dropping the oldest item when full. Drops are counted by topic (the item's ``topic``, for
    events) in ``dropped``."""

    def __init__(self, size: int | None = 4):
        if size is not None and size < 1:
            raise ValueError(f"inbox size must be >= 1 or None (unbounded), got {size!r}")
        self.dropped: collections.Counter = collections.Counter()
        self._queue: queue.Queue = queue.Queue(maxsize=size or 0)

    @property
    def overflow(self) -> int:
        return sum(self.dropped.values())

    def put(self, item) -> None:
        while True:
            try:
                self._queue.put_nowait(item)
                return
            except queue.Full:
                try:
                    old = self._queue.get_nowait()
                    self.dropped[getattr(old, "topic", None)] += 1
                except queue.Empty:
                    pass

    def get(self, timeout_s: float):
        """The oldest waiting item, or ``None`` after ``timeout_s``."""
        try:
            return self._queue.get(timeout=timeout_s) if timeout_s > 0 else self._queue.get_nowait()
        except queue.Empty:
            return None

    def get_nowait(self):
        return self.get(0.0)


class Input:
    """One subscription of a node: its decoder (None for a raw input), the newest message
    (``latest``) and where each message goes (see :meth:`Node.subscribe`)."""

    def __init__(self, topic: str, *, into: Inbox | None, on_message: Callable[[Event], None] | None,
                 accept: Callable[[Any], bool] | None, raw: bool, log_interval_s: float):
        self.topic = topic
        self.decoder = None if raw else Decoder(topics.TYPES[topic], log_interval_s)
        self.latest = None
        self.received = 0
        self._into, self._on_message, self._accept = into, on_message, accept

    def on_sample(self, sample) -> None:  # Zenoh callback thread: decode and hand over only
        if self.decoder is None:
            msg = sample.payload.to_bytes()
        else:
            msg = self.decoder.decode(sample.payload)
            if msg is None:  # counted by the decoder
                return
        self.deliver(Event(self.topic, msg, time.time_ns()))

    def deliver(self, event: Event) -> None:
        """What a decoded sample does; a test may call it directly."""
        self.received += 1
        if self._on_message is not None:
            self._on_message(event)
        self.latest = event.message
        if self._into is not None and (self._accept is None or self._accept(event.message)):
            self._into.put(event)

    def counters(self) -> dict:
        dropped = self._into.dropped[self.topic] if self._into is not None else 0
        return {"decoder": {} if self.decoder is None else dict(self.decoder.counters), "overflow": dropped}


class Output:
    """One publisher of a node: encodes and puts a message, counting it. Each output has its own
    encoder; publish from one thread at a time."""

    def __init__(self, publisher):
        self.published = 0
        self._publisher = publisher
        self._codec = Codec()

    def put(self, msg: Message) -> None:
        self._publisher.put(self._codec.encode(msg))
        self.published += 1

    def undeclare(self) -> None:
        self._publisher.undeclare()


def undeclare_all(*entities) -> None:
    """Undeclare subscribers, publishers and tokens; the session may already be closed."""
    for entity in entities:
        try:
            entity.undeclare()
        except Exception:
            pass


class Node:
    """Base of every node; see the module docstring.

    A subclass sets ``name`` (its entry in the graph), declares its inputs and outputs in its
    constructor, then calls :meth:`start`. It overrides :meth:`step` (called on the worker
    thread for every event), and may override :meth:`setup` and :meth:`teardown` (run on the
    worker thread before the subscriptions open and after the last event: resources that must
    live in one thread, e.g. an SQLite connection) and :meth:`release` (its own resources, once
    the worker has stopped). A node that does not override :meth:`step` has no worker: its
    owner drives it (the simulator node's trials).

    ``tick_s``: a tick event every ``tick_s`` seconds (None: none), kept in phase; a tick that
    comes late is not made up for, beyond the one that is due. ``drain_on_close``: on
    :meth:`close`, the events already queued are stepped through before the worker ends (else
    they are dropped). ``join_timeout_s``: how long :meth:`close` waits for the worker (None:
    as long as it takes).
    """

    name: ClassVar[str]
    drain_on_close: ClassVar[bool] = False
    join_timeout_s: ClassVar[float | None] = 5.0

    def __init__(self, session, namespace: str, *, queue_size: int | None = 4, tick_s: float | None = None):
        if self.name not in GRAPH:
            raise GraphError(f"node {self.name!r} is not in the graph (app/runtime/graph.py)")
        if tick_s is not None and not tick_s > 0:
            raise ValueError(f"tick_s must be > 0 or None, got {tick_s!r}")
        self.session, self.namespace = session, namespace
        self.decl = GRAPH[self.name]
        self.tick_s = tick_s
        self.events = Inbox(queue_size)
        self.inputs: dict[str, Input] = {}
        self.outputs: dict[str, Output] = {}
        self.errors = 0  # steps that raised (logged, the node goes on)
        self.stopping = threading.Event()  # set by close(): a long step should end soon
        self._subscribers: list = []
        self._announcement: tuple = ()
        self._worker: threading.Thread | None = None
        self._setup_done = threading.Event()
        self._setup_error: BaseException | None = None
        self._started = self._closed = False

    # --- declarations (constructor) ----------------------------------------------------------

    def subscribe(self, topic: str, *, into: Inbox | str | None = EVENTS, on_message: Callable[[Event], None] | None = None,
                  accept: Callable[[Any], bool] | None = None, raw: bool = False,
                  log_interval_s: float = 5.0) -> Input:
        """Subscribe to ``topic`` (one of this node's in the graph) once the node starts.

        Each well-formed message (bad payloads are counted by the input's decoder and dropped)
        first goes to ``on_message(event)`` on Zenoh's callback thread, if given, then becomes
        the input's ``latest``, then goes ``into`` the node's event queue (``EVENTS``), an
        :class:`Inbox` of the node's own, or nowhere (None); ``accept(message)`` false keeps
        it out of the queue. ``raw``: the payload's bytes, undecoded (a recorder of any topic).
        """
        if topic not in self.decl.subscribes:
            raise GraphError(f"node {self.name!r} does not subscribe to {topic!r} in the graph (app/runtime/graph.py)")
        if self._started:
            raise RuntimeError(f"node {self.name!r}: subscribe before start()")
        target = self.events if into == EVENTS else into
        self.inputs[topic] = Input(topic, into=target, on_message=on_message, accept=accept, raw=raw,
                                   log_interval_s=log_interval_s)
        return self.inputs[topic]

    def publisher(self, topic: str, **declare) -> Output:
        """A publisher on ``topic`` (one of this node's in the graph); ``declare``: Zenoh's
        options, e.g. ``congestion_control``."""
        if topic not in self.decl.publishes:
            raise GraphError(f"node {self.name!r} does not publish {topic!r} in the graph (app/runtime/graph.py)")
        self.outputs[topic] = Output(self.session.declare_publisher(topics.key(self.namespace, topic), **declare))
        return self.outputs[topic]

    def start(self) -> None:
        """Start the worker (which runs :meth:`setup` first; its error is raised here), then
        open the subscriptions."""
        if self._started:
            return
        self._started = True
        if type(self).step is not Node.step:
            self._worker = threading.Thread(target=self._run, name=f"{self.name}-step", daemon=True)
            self._worker.start()
            self._setup_done.wait()
            if self._setup_error is not None:
                self._worker.join()
                undeclare_all(*self.outputs.values())
                raise self._setup_error
        try:
            for topic, entry in self.inputs.items():
                self._subscribers.append(
                    self.session.declare_subscriber(topics.key(self.namespace, topic), entry.on_sample))
        except BaseException:
            self.close()
            raise

    def announce(self, period_s: float = 0.2) -> None:
        """Announce this node: its liveliness token ``node/<name>`` and a heartbeat every
        ``period_s`` (app/runtime/heartbeat.py), until :meth:`close`."""
        token = declare_liveliness(self.session, self.namespace, self.name)
        self._announcement = (HeartbeatPublisher(self.session, self.namespace, self.name, period_s), token)

    # --- what a node supplies --------------------------------------------------------------

    def setup(self) -> None:
        """On the worker thread, before the subscriptions open."""

    def step(self, event: Event) -> None:
        """One event (a message or a tick), on the worker thread."""
        raise NotImplementedError

    def teardown(self) -> None:
        """On the worker thread, after the last event."""

    def release(self) -> None:
        """The node's own resources, after the worker has stopped and before the publishers go."""

    # --- the worker ------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            self.setup()
        except BaseException as e:  # raised by start() on the constructing thread
            self._setup_error = e
            self._setup_done.set()
            return
        self._setup_done.set()
        try:
            for event in self._event_stream():
                try:
                    self.step(event)
                except Exception:  # one bad input must not end the node
                    self.errors += 1
                    if self.errors == 1 or self.errors % 100 == 0:
                        _log.exception("node %s: step on %s failed (%d so far)", self.name,
                                       _describe(event), self.errors)
        finally:
            self.teardown()

    def _event_stream(self):
        next_tick = time.monotonic()
        while True:
            if self.stopping.is_set() and not self.drain_on_close:
                return
            timeout = 0.05 if self.tick_s is None else max(0.0, next_tick - time.monotonic())
            item = self.events.get(timeout)
            if item is _STOP:
                return
            if item is not None:
                yield item
            if self.tick_s is not None:
                now = time.monotonic()
                if now >= next_tick:
                    yield Event(TICK)
                    next_tick = max(next_tick + self.tick_s, now)

    # --- counters and shutdown ---------------------------------------------------------------

    def counters(self) -> dict:
        """What the runtime counted (plain types): per input its decoder's reasons and
        ``overflow``, per output what it published, and the steps that raised."""
        return {"inputs": {topic: entry.counters() for topic, entry in self.inputs.items()},
                "published": {topic: out.published for topic, out in self.outputs.items()},
                "errors": self.errors}

    def stats(self) -> dict:
        """The node's counters so far (plain types, picklable); a node adds its own."""
        return self.counters()

    def close(self) -> None:
        """Withdraw the announcement, stop listening, stop the worker (stepping through what is
        queued first, with ``drain_on_close``), release the node's resources, then its publishers."""
        if self._closed:
            return
        self._closed = True
        if self._announcement:
            beat, token = self._announcement
            beat.close()
            undeclare_all(token)
        undeclare_all(*self._subscribers)
        self.stopping.set()
        if self._worker is not None:
            self.events.put(_STOP)
            self._worker.join(timeout=self.join_timeout_s)
        try:
            self.release()
        finally:
            undeclare_all(*self.outputs.values())


def _describe(event: Event) -> str:
    header = getattr(event.message, "header", None)
    return event.topic if header is None else f"{event.topic} seq {header.seq}"


def run_node(name: str, make_node: Callable[[object, str], Node], transport: TransportConfig = TransportConfig(),
             *, duration_s: float | None = None, stop_event=None, ready_event=None, result_queue=None,
             heartbeat_period_s: float = 0.2) -> dict:
    """Blocking entry point of a node process: open the session, build the node, announce it
    (liveliness token ``node/<name>`` and heartbeat), run until ``stop_event`` is set,
    SIGINT/SIGTERM arrives or ``duration_s`` passes, then close everything.

    ``ready_event`` (e.g. a ``multiprocessing.Event``) is set once the node is built; the final
    ``stats()`` are returned and, if given, put on ``result_queue``. A node run by the
    supervisor also stops when the supervisor dies.
    """
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
        exit_with_supervisor()
    session = open_session(transport)
    stats: dict = {}
    try:
        node = make_node(session, transport.namespace)
        if node.name != name:
            node.close()
            raise GraphError(f"run_node({name!r}) built node {node.name!r}")
        try:
            node.announce(heartbeat_period_s)
            if ready_event is not None:
                ready_event.set()
            deadline = None if duration_s is None else time.monotonic() + duration_s
            while not stop.is_set():
                if stop_event is not None and stop_event.is_set():
                    break
                if deadline is not None and time.monotonic() >= deadline:
                    break
                stop.wait(0.05)
        finally:
            node.close()
            stats = node.stats()
    finally:
        session.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if result_queue is not None:
        result_queue.put(stats)
    return stats
