"""Process supervisor for ``handover run``: nodes as OS processes, restarted when they die or hang.

Each node is a :class:`NodeSpec` (a name and an argv list) started with ``subprocess`` in a
process group of its own (``start_new_session``), so a Ctrl-C in the terminal reaches only
the supervisor, which then stops the nodes in order, and a signal to a node's group also
reaches anything the node started.

A node counts as dead when its process exits, or when it hangs: no heartbeat from *that
process* (matched by host and pid, so the last beats of a previous incarnation do not count;
hence argv must start the node itself or exec it, as ``nice`` does, not fork it)
for ``hung_after_s``, or none at all within ``startup_timeout_s`` of its start. A hung node is
killed with SIGKILL (it cannot be trusted to handle SIGTERM) and restarted like an exited one,
after a back-off that doubles with each restart in the window. More than ``max_restarts``
restarts of one node within ``restart_window_s`` means something is persistently wrong: the
supervisor logs why, stops everything and returns status 1.

Shutdown (SIGINT/SIGTERM to :func:`run_supervised`, or the stop event of
:meth:`Supervisor.run`): SIGTERM to every node's group, up to ``stop_timeout_s`` to exit,
then SIGKILL.

Orphans: if the supervisor itself is killed hard (SIGKILL, OOM), nothing runs its shutdown.
Each child gets a pipe as stdin that the supervisor never writes and never closes while the
child lives; the kernel closes it when the supervisor dies, however it dies, and a node that
called :func:`exit_with_supervisor` reads EOF and terminates itself. Unlike a parent-pid check
this needs no polling and no pid passed around, and also holds through an exec wrapper.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence

from app.runtime.heartbeat import HeartbeatMonitor
from app.runtime.messages import topics
from app.runtime.transport import TransportConfig, open_session

_log = logging.getLogger(__name__)

#: Set in every child's environment; :func:`exit_with_supervisor` acts only where it is "1".
SUPERVISED_ENV = "HANDOVER_SUPERVISED"


@dataclasses.dataclass(frozen=True)
class NodeSpec:
    """One supervised node: its name (as in its heartbeat and liveliness token) and the argv
    that starts it, e.g. ``(sys.executable, "-m", "app.cli", "node", "perception", ...)``."""

    name: str
    argv: tuple[str, ...]

    def __post_init__(self):
        topics.node_key("default", self.name)  # validates the name as a key chunk
        if isinstance(self.argv, str) or not self.argv or not all(isinstance(a, str) for a in self.argv):
            raise ValueError(f"node {self.name!r}: argv must be a non-empty tuple of strings, got {self.argv!r}")


_LEAST_COUNTS = {"max_restarts": 0, "node_math_threads": 1}  # SupervisorConfig's counts, not seconds


@dataclasses.dataclass(frozen=True)
class SupervisorConfig:
    """All the supervisor's numbers (seconds unless named otherwise)."""

    stale_after_s: float = 0.5  # heartbeat monitor: no beat for this long reads "stale"
    hung_after_s: float = 3.0  # no beat from the running process for this long: kill and restart
    startup_timeout_s: float = 30.0  # first beat after start (imports, session) due within this
    max_restarts: int = 3  # restarts of one node allowed within restart_window_s
    restart_window_s: float = 60.0
    backoff_initial_s: float = 0.5  # delay before the first restart in the window, doubling after
    backoff_max_s: float = 8.0
    stop_timeout_s: float = 5.0  # SIGTERM -> SIGKILL at shutdown
    poll_s: float = 0.05  # supervision loop period
    # threads each node's numeric libraries may run (torch's and Open3D's OpenMP, OpenBLAS,
    # MKL): batch-1 inference is no faster on two (the shipped actor takes about 1 ms a call
    # either way, `handover bench policy --policy-threads N`), and with two the pipeline's
    # capture-to-command p99 doubles (`handover bench pipeline`), likely as OpenMP's workers
    # spin a while after each call on the core the next node in the chain wakes on
    node_math_threads: int = 1

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name in _LEAST_COUNTS:
                least = _LEAST_COUNTS[field.name]
                if not isinstance(value, int) or value < least:
                    raise ValueError(f"SupervisorConfig.{field.name} must be an integer >= {least}, got {value!r}")
            elif not (isinstance(value, (int, float)) and value > 0):
                raise ValueError(f"SupervisorConfig.{field.name} must be > 0 seconds, got {value!r}")
        if self.hung_after_s < self.stale_after_s:
            raise ValueError(f"SupervisorConfig.hung_after_s ({self.hung_after_s}) must be >= "
                             f"stale_after_s ({self.stale_after_s}): a node is stale before it counts as hung")
        if self.backoff_max_s < self.backoff_initial_s:
            raise ValueError(f"SupervisorConfig.backoff_max_s ({self.backoff_max_s}) must be >= "
                             f"backoff_initial_s ({self.backoff_initial_s})")


def math_thread_env(threads: int) -> dict[str, str]:
    """The environment that caps a new process's numeric libraries at ``threads`` threads
    (read when each library loads; OpenBLAS falls back on ``OMP_NUM_THREADS``)."""
    return {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}


def hang_reason(now_s: float, started_s: float, last_beat_s: float | None, config: SupervisorConfig) -> str | None:
    """Why a running process counts as hung, or ``None``. ``last_beat_s``: arrival of its last
    heartbeat (``None`` if none yet); all times on one monotonic clock."""
    if last_beat_s is None:
        if now_s - started_s > config.startup_timeout_s:
            return f"no heartbeat within {config.startup_timeout_s:g} s of its start"
        return None
    if now_s - last_beat_s > config.hung_after_s:
        return f"no heartbeat for {now_s - last_beat_s:.1f} s, limit {config.hung_after_s:g} s"
    return None


def restart_delay(restart_times_s: Sequence[float], now_s: float, config: SupervisorConfig) -> float | None:
    """Delay before restarting a node that died at ``now_s``, given the times of its earlier
    restarts; ``None`` when it already had ``max_restarts`` within ``restart_window_s``."""
    recent = sum(1 for t in restart_times_s if now_s - t < config.restart_window_s)
    if recent >= config.max_restarts:
        return None
    return min(config.backoff_max_s, config.backoff_initial_s * 2**recent)


def describe_exit(returncode: int) -> str:
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exited with status {returncode}"


def exit_with_supervisor(grace_s: float = 5.0) -> None:
    """In a supervised node (``HANDOVER_SUPERVISED=1``), end this process when the supervisor
    dies: a daemon thread waits for EOF on stdin, then sends SIGTERM to this process (so the
    node's usual shutdown runs) and, if it is still alive ``grace_s`` later, exits hard.
    Does nothing outside a supervisor (stdin may be a terminal)."""
    if os.environ.get(SUPERVISED_ENV) != "1":
        return
    stdin_fd = sys.stdin.fileno()

    def watch():
        # os.read on the raw fd, not sys.stdin: a daemon thread blocked inside the buffered
        # reader holds its lock, and interpreter shutdown then aborts the process.
        while os.read(stdin_fd, 65536):  # the supervisor never writes: only EOF returns b""
            pass
        _log.warning("supervisor is gone (stdin closed): stopping")
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(grace_s)
        os._exit(1)

    threading.Thread(target=watch, name="supervisor-watch", daemon=True).start()


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):  # the group is empty already
        pass


def _exit_status(proc: subprocess.Popen) -> int | None:
    """The exit status once ``proc`` has ended, else ``None``. Its process group is swept with
    SIGKILL before reaping: until then the unreaped pid keeps the group id from being reused,
    so the signal cannot reach anybody else's processes."""
    try:
        ended = os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
    except ChildProcessError:  # reaped already
        return proc.returncode
    if ended is None:
        return None
    _signal_group(proc, signal.SIGKILL)
    return proc.wait()


@dataclasses.dataclass
class _Child:
    spec: NodeSpec
    proc: subprocess.Popen | None = None
    started_s: float = 0.0
    restart_at_s: float | None = None  # a restart is due then (while proc is None)
    restart_times_s: collections.deque = dataclasses.field(default_factory=collections.deque)
    starts: int = 0


class Supervisor:
    """Starts ``specs`` and keeps them running (see the module docstring); :meth:`run` blocks.

    ``monitor`` is the :class:`HeartbeatMonitor` of the nodes' namespace; its ``timeout_s``
    should be ``config.stale_after_s``.
    """

    def __init__(self, specs: Sequence[NodeSpec], config: SupervisorConfig, monitor: HeartbeatMonitor):
        names = [s.name for s in specs]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"node names must be unique, repeated: {duplicates}")
        if not specs:
            raise ValueError("the supervisor needs at least one NodeSpec")
        self.config = config
        self.monitor = monitor
        self._children = [_Child(spec) for spec in specs]
        self._host = socket.gethostname()
        self._lock = threading.Lock()

    def pids(self) -> dict[str, int | None]:
        """The running process of each node (``None`` while it waits for a restart)."""
        with self._lock:
            return {c.spec.name: None if c.proc is None else c.proc.pid for c in self._children}

    def starts(self) -> dict[str, int]:
        with self._lock:
            return {c.spec.name: c.starts for c in self._children}

    def run(self, stop: threading.Event) -> int:
        """Supervise until ``stop`` is set (returns 0) or a node exceeds its restart limit
        (returns 1); every node is stopped before returning."""
        try:
            for child in self._children:
                self._start(child)
            while not stop.wait(self.config.poll_s):
                if not self._check_all():
                    return 1
            _log.info("stop requested: stopping %d nodes", len(self._children))
            return 0
        finally:
            self._stop_all()

    def _start(self, child: _Child) -> None:
        env = dict(os.environ, **{SUPERVISED_ENV: "1"}, **math_thread_env(self.config.node_math_threads))
        try:
            proc = subprocess.Popen(child.spec.argv, stdin=subprocess.PIPE, env=env, start_new_session=True)
        except OSError as e:
            raise RuntimeError(f"node {child.spec.name}: cannot start {list(child.spec.argv)}: {e}") from e
        with self._lock:
            child.proc, child.started_s, child.restart_at_s = proc, time.monotonic(), None
            child.starts += 1
        _log.info("started %s (pid %d), start %d: %s", child.spec.name, proc.pid, child.starts,
                  " ".join(child.spec.argv))

    def _last_beat_s(self, child: _Child) -> float | None:
        seen = self.monitor.seen(child.spec.name)
        if seen.beat is None or seen.beat.pid != child.proc.pid or seen.beat.host != self._host:
            return None
        return seen.beat_at_s

    def _check_all(self) -> bool:
        """One supervision pass; ``False`` once a node is beyond its restart limit."""
        now = time.monotonic()
        for child in self._children:
            if child.proc is None:
                if now >= child.restart_at_s:
                    self._start(child)
                continue
            returncode = _exit_status(child.proc)
            if returncode is not None:
                reason = describe_exit(returncode)
            else:
                hang = hang_reason(now, child.started_s, self._last_beat_s(child), self.config)
                if hang is None:
                    continue
                token = self.monitor.seen(child.spec.name).token
                reason = f"hung ({hang}; liveliness token {token}), killed with SIGKILL"
                _signal_group(child.proc, signal.SIGKILL)
                child.proc.wait()
            _log.warning("%s (pid %d) %s", child.spec.name, child.proc.pid, reason)
            if not self._schedule_restart(child, reason, now):
                return False
        return True

    def _schedule_restart(self, child: _Child, reason: str, now: float) -> bool:
        child.proc.stdin.close()
        delay = restart_delay(child.restart_times_s, now, self.config)
        with self._lock:
            child.proc = None
        if delay is None:
            _log.error("giving up: %s died again after %d restarts within %g s (the limit); last: %s",
                       child.spec.name, self.config.max_restarts, self.config.restart_window_s, reason)
            return False
        child.restart_times_s.append(now)
        while now - child.restart_times_s[0] >= self.config.restart_window_s:
            child.restart_times_s.popleft()
        child.restart_at_s = now + delay
        _log.info("restarting %s in %.2f s (restart %d of %d within %g s)", child.spec.name, delay,
                  len(child.restart_times_s), self.config.max_restarts, self.config.restart_window_s)
        return True

    def _stop_all(self) -> None:
        running = [c for c in self._children if c.proc is not None]
        for child in running:
            _signal_group(child.proc, signal.SIGTERM)
        deadline = time.monotonic() + self.config.stop_timeout_s
        while running:
            for child in list(running):
                returncode = _exit_status(child.proc)
                if returncode is not None:
                    _log.info("%s (pid %d) stopped: %s", child.spec.name, child.proc.pid, describe_exit(returncode))
                    running.remove(child)
                elif time.monotonic() >= deadline:
                    _log.warning("%s (pid %d) still running %g s after SIGTERM: SIGKILL", child.spec.name,
                                 child.proc.pid, self.config.stop_timeout_s)
                    _signal_group(child.proc, signal.SIGKILL)
                    child.proc.wait()
                    running.remove(child)
            time.sleep(self.config.poll_s)
        for child in self._children:
            if child.proc is not None:
                child.proc.stdin.close()
            with self._lock:
                child.proc = None


def run_supervised(specs: Sequence[NodeSpec], config: SupervisorConfig = SupervisorConfig(),
                   transport: TransportConfig = TransportConfig()) -> int:
    """Blocking entry point of ``handover run``: open the supervisor's Zenoh session (give it a
    fixed ``listen`` endpoint and have the nodes' argv connect to it), supervise ``specs``
    until SIGINT/SIGTERM (returns 0) or a node exceeds its restart limit (returns 1)."""
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_session(transport)
        try:
            monitor = HeartbeatMonitor(session, transport.namespace, timeout_s=config.stale_after_s)
            try:
                return Supervisor(specs, config, monitor).run(stop)
            finally:
                monitor.close()
        finally:
            session.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
