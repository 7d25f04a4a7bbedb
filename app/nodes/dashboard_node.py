"""Dashboard node: the live session in the browser (viser), as a Zenoh node.

It subscribes to ``camera/cloud``, ``perception/track``, ``robot/state``, ``policy/action``,
``safety/status`` and ``trial/event``, and publishes only control messages
(``control/session``, ``control/estop``; app/dashboard/controls.py). Zenoh callbacks only
decode (bad payloads are counted by each topic's decoder) and update the pure
:class:`DashboardState` under a lock; the node's step, on a tick at ``render_hz``, takes a
snapshot and pushes it to viser (app/dashboard/view.py), so a slow or absent browser never
holds up a callback, and a burst of messages costs one redraw.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import os
import threading
import time

import numpy as np

from app.dashboard.controls import estop_message, session_message
from app.dashboard.draw import check_bindable, server_url
from app.dashboard.state import DashboardConfig, DashboardState
from app.dashboard.view import DashboardView, ViewConfig
from app.recording.trial_events import TrialEventError
from app.runtime.messages import topics
from app.runtime.node import Event, Node, Output, run_node, undeclare_all
from app.runtime.transport import TransportConfig

_log = logging.getLogger(__name__)

NODE_NAME = "dashboard"
MIN_RENDER_HZ = 10.0  # slower looks broken to a person watching a handover


@dataclasses.dataclass(frozen=True)
class DashboardNodeConfig:
    """``port`` 0 lets the OS pick (tests); a taken port makes viser try the next ones."""

    host: str = "127.0.0.1"
    port: int = 8080
    render_hz: float = 15.0
    # the dashboard process runs at this lower CPU priority (os.nice): serving browsers yields
    # to what shares its session (under autogroups not to the other nodes, each in a session of
    # its own: lowering the session too starved the pipeline's deliveries, docs/dashboard.md)
    nice: int = 10
    model: DashboardConfig = DashboardConfig()
    view: ViewConfig = ViewConfig()

    def __post_init__(self):
        if not MIN_RENDER_HZ <= self.render_hz <= 120.0:
            raise ValueError(f"render_hz must be in {MIN_RENDER_HZ:g}..120, got {self.render_hz!r}")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in 0..65535, got {self.port!r}")
        if not 0 <= self.nice <= 19:
            raise ValueError(f"nice must be in 0..19, got {self.nice!r}")


class ControlPublisher:
    """Publishes the dashboard's control messages on its two outputs; called from viser's
    callback threads, so one lock orders the sequence numbers and guards the outputs' encoders."""

    def __init__(self, session_output: Output, estop_output: Output, source: str = NODE_NAME):
        self.source = source
        self.sent: collections.Counter = collections.Counter()  # "estop" / session command -> count
        self._lock = threading.Lock()
        self._seq = 0
        self._session, self._estop = session_output, estop_output

    def session(self, command: str, params: dict) -> None:
        with self._lock:
            self._session.put(session_message(command, params, source=self.source, seq=self._seq, now_s=time.time()))
            self._seq += 1
            self.sent[command] += 1
        _log.info("sent session command %s %s", command, params)

    def estop(self, engaged: bool, reason: str) -> None:
        with self._lock:
            self._estop.put(estop_message(engaged, reason, source=self.source, seq=self._seq, now_s=time.time()))
            self._seq += 1
            self.sent["estop" if engaged else "estop_reset"] += 1
        _log.warning("sent e-stop engaged=%s (%s)", engaged, reason)


class DashboardNode(Node):
    """Serves the dashboard on ``config.host:config.port`` and keeps it live from Zenoh.

    Its step is a render on every tick (``render_hz``). ``render_times_s`` holds the duration of
    the most recent renders (snapshot and push), the loop's own cost; :meth:`render_once` is
    the same step, for tests and the bench.
    """

    name = NODE_NAME

    def __init__(self, session, namespace: str, config: DashboardNodeConfig = DashboardNodeConfig(), *,
                 keep_render_times: int = 10_000):
        import viser

        super().__init__(session, namespace, tick_s=1.0 / config.render_hz)
        self.config = config
        self.state = DashboardState(config.model)
        self.render_times_s: collections.deque[float] = collections.deque(maxlen=keep_render_times)
        self._lock = threading.Lock()  # guards the state
        self._render_lock = threading.Lock()
        check_bindable(config.host)
        self.server = viser.ViserServer(host=config.host, port=config.port, label="handover dashboard", verbose=False)
        try:
            self.controls = ControlPublisher(self.publisher(topics.CONTROL_SESSION), self.publisher(topics.CONTROL_ESTOP))
            self.view = DashboardView(self.server, self.controls, config.view)
            for topic in self.decl.subscribes:  # callbacks only update the state: nothing queues
                self.subscribe(topic, into=None, on_message=self._on_message)
        except BaseException:
            self.server.stop()
            undeclare_all(*self.outputs.values())
            raise
        self.start()

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return server_url(self.config.host, self.port)

    @property
    def render_errors(self) -> int:
        return self.errors

    def _on_message(self, event: Event) -> None:  # Zenoh callback thread: update the state, return
        self.receive(event.topic, event.message, time.time())

    def receive(self, topic: str, msg, received_s: float) -> None:
        """Take one decoded message into the state (what each subscriber does)."""
        with self._lock:
            try:
                self.state.receive(topic, msg, received_s)
            except TrialEventError as e:
                bad = self.state.bad_events
                if bad == 1 or bad % 100 == 0:
                    _log.warning("ignored a trial event that breaks the stream contract (%d so far): %s", bad, e)

    def render_once(self) -> float:
        """Snapshot the state and push it to the browsers; returns the seconds it took."""
        with self._render_lock:  # the loop and a direct caller (a test) must not interleave
            t0 = time.perf_counter()
            with self._lock:
                snap = self.state.snapshot()
            self.view.render(snap)
            dt = time.perf_counter() - t0
            self.render_times_s.append(dt)
        return dt

    def step(self, event: Event) -> None:  # a tick; a frame that fails is counted, the next one renders
        self.render_once()

    def stats(self) -> dict:
        """Counters and render timing so far (plain types, picklable)."""
        times = np.fromiter(self.render_times_s, float)
        with self._lock:
            received = dict(self.state.versions)
            bad_events = self.state.bad_events
        return {
            "received": received, "bad_events": bad_events,
            "decoder": {topic: dict(entry.decoder.counters) for topic, entry in self.inputs.items()},
            "controls_sent": dict(self.controls.sent), "renders": len(times), "render_errors": self.errors,
            "render_median_s": float(np.median(times)) if len(times) else None,
            "render_p99_s": float(np.percentile(times, 99)) if len(times) else None,
        }

    def release(self) -> None:
        self.server.stop()


def run_dashboard_node(transport: TransportConfig = TransportConfig(), config: DashboardNodeConfig = DashboardNodeConfig(),
                       *, on_start=None, **run) -> dict:
    """A dashboard process (see :func:`app.runtime.node.run_node` for ``run``'s keywords);
    ``on_start`` gets the page's URL once it is served."""
    os.nice(config.nice)  # this process only, before its server threads start

    def make(session, namespace: str) -> DashboardNode:
        node = DashboardNode(session, namespace, config)
        if on_start is not None:
            on_start(node.url)
        return node

    return run_node(NODE_NAME, make, transport, **run)
