"""The live graph: which node publishes and subscribes to which topic, and how each starts.

:data:`GRAPH` declares every node's topics; a node (app/runtime/node.py) can subscribe and
publish only within its entry. :func:`session_specs` (``handover run``) and
:func:`pipeline_specs` (``handover trials --mode realtime``) say how each node of the graph is
started: ``handover node NAME`` as a process under app/runtime/supervisor.py, connected to the
supervisor's session on a loopback port of its own choosing; Ctrl-C stops them all. A
privileged policy (the expert) runs inside the simulator node, so no policy node starts for it.

Every node also has its heartbeat (``heartbeat/<node>``) and liveliness token (``node/<node>``),
which the runtime owns; the safety and simulator nodes watch those of the others.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import zenoh

from app.runtime.messages import Codec, EStop, Header, topics
from app.runtime.supervisor import NodeSpec, SupervisorConfig, run_supervised
from app.runtime.transport import TransportConfig, open_session


class GraphError(ValueError):
    """A node, topic or spec that the graph does not declare."""


@dataclasses.dataclass(frozen=True)
class NodeDecl:
    """One node of the graph: the topics it subscribes to and those it publishes."""

    name: str
    subscribes: tuple[str, ...]
    publishes: tuple[str, ...]

    def __post_init__(self):
        unknown = sorted(set(self.subscribes + self.publishes) - set(topics.TYPES))
        if unknown:
            raise GraphError(f"node {self.name!r}: no message type travels on {unknown}")


GRAPH: dict[str, NodeDecl] = {d.name: d for d in (
    # the simulated camera and robot; it also judges each trial and runs a privileged policy
    NodeDecl("sim",
             subscribes=(topics.SAFETY_COMMAND, topics.PERCEPTION_TRACK, topics.POLICY_ACTION, topics.CONTROL_SESSION),
             publishes=(topics.CAMERA_CLOUD, topics.ROBOT_STATE, topics.POLICY_ACTION, topics.TRIAL_EVENT)),
    NodeDecl("perception", subscribes=(topics.CAMERA_CLOUD,), publishes=(topics.PERCEPTION_TRACK,)),
    NodeDecl("policy", subscribes=(topics.ROBOT_STATE, topics.PERCEPTION_TRACK), publishes=(topics.POLICY_ACTION,)),
    NodeDecl("safety",
             subscribes=(topics.POLICY_ACTION, topics.ROBOT_STATE, topics.PERCEPTION_TRACK, topics.CONTROL_ESTOP),
             publishes=(topics.SAFETY_COMMAND, topics.SAFETY_STATUS)),
    NodeDecl("recorder", subscribes=(topics.TRIAL_EVENT, topics.CONTROL_SESSION), publishes=()),
    NodeDecl("dashboard",
             subscribes=(topics.CAMERA_CLOUD, topics.PERCEPTION_TRACK, topics.ROBOT_STATE, topics.POLICY_ACTION,
                         topics.SAFETY_STATUS, topics.TRIAL_EVENT),
             publishes=(topics.CONTROL_SESSION, topics.CONTROL_ESTOP)),
    NodeDecl("mcap", subscribes=tuple(topics.TYPES), publishes=()),  # every pipeline topic, into one file
)}


def publishers_of(topic: str) -> tuple[str, ...]:
    """The nodes of the graph that publish ``topic``."""
    return tuple(d.name for d in GRAPH.values() if topic in d.publishes)


def subscribers_of(topic: str) -> tuple[str, ...]:
    """The nodes of the graph that subscribe to ``topic``."""
    return tuple(d.name for d in GRAPH.values() if topic in d.subscribes)


def node_argv(name: str, connect: str, namespace: str, *extra: str) -> tuple[str, ...]:
    """How the supervisor starts a node: ``handover node NAME`` in this interpreter."""
    if name not in GRAPH:
        raise GraphError(f"no node {name!r} in the graph; nodes: {', '.join(GRAPH)}")
    return (sys.executable, "-m", "app.cli", "node", name, "--connect", connect, "--namespace", namespace, *extra)


def pipeline_specs(policy: str, connect: str, namespace: str, config_file: Path | None = None,
                   latch_file: Path | None = None) -> list[NodeSpec]:
    """The nodes between camera and robot; no policy node for a privileged policy. With a
    ``latch_file`` the safety node keeps its e-stop latch there (every restart reads it)."""
    from app.policies import PRIVILEGED_POLICIES  # the policy registry imports the policies

    config = ("--config", str(config_file)) if config_file else ()
    latch = ("--latch-file", str(latch_file)) if latch_file else ()
    specs = [NodeSpec("perception", node_argv("perception", connect, namespace, "--policy", policy)),
             NodeSpec("safety", node_argv("safety", connect, namespace, *latch))]
    if policy not in PRIVILEGED_POLICIES:
        specs.append(NodeSpec("policy", node_argv("policy", connect, namespace, "--policy", policy, *config)))
    return specs


def session_specs(policy: str, connect: str, namespace: str, *, host: str, port: int, seed: int,
                  db: Path | None, config_file: Path | None, gui: bool, mcap: Path | None = None,
                  latch_file: Path | None = None, objects: str = "all", settings: str = "all") -> list[NodeSpec]:
    """Every node of a live session. ``objects`` and ``settings`` (as ``handover run`` takes them)
    go to the simulator, which cycles through them, and to the dashboard, whose session form
    offers them."""
    config = ("--config", str(config_file)) if config_file else ()
    scenes = ("--objects", objects, "--settings", settings)
    others = [*pipeline_specs(policy, connect, namespace, config_file, latch_file),
              NodeSpec("dashboard", node_argv("dashboard", connect, namespace, "--host", host, "--port", str(port),
                                              *scenes))]
    if db is not None:
        others.append(NodeSpec("recorder", node_argv("recorder", connect, namespace, "--db", str(db))))
    if mcap is not None:
        others.append(NodeSpec("mcap", node_argv("mcap", connect, namespace, "--out", str(mcap))))
    # trials start once every other node is up: none is lost to the recorder or the dashboard
    sim_extra = ("--policy", policy, "--seed", str(seed), *scenes, *config, *(("--gui",) if gui else ()),
                 "--wait-for", *(s.name for s in others))
    return [NodeSpec("sim", node_argv("sim", connect, namespace, *sim_extra)), *others]


def run_live_session(*, host: str, port: int, policy: str, seed: int, db: Path | None, config_file: Path | None,
                     gui: bool = False, mcap: Path | None = None, objects: str = "all", settings: str = "all",
                     supervisor: SupervisorConfig = SupervisorConfig()) -> int:
    """Blocks until Ctrl-C (0) or a node keeps failing (1)."""
    from app.runtime.transport import free_loopback_port

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    zenoh_port = free_loopback_port()
    namespace = f"live{uuid.uuid4().hex[:6]}"
    connect = f"tcp/127.0.0.1:{zenoh_port}"
    # the e-stop latch of this session outlives a restarted safety node, not the session
    session_dir = Path(tempfile.mkdtemp(prefix=f"handover-{namespace}-"))
    specs = session_specs(policy, connect, namespace, host=host, port=port, seed=seed, db=db,
                          config_file=config_file, gui=gui, mcap=mcap, latch_file=session_dir / "estop_latch.json",
                          objects=objects, settings=settings)
    print(f"live session: policy {policy}, nodes {', '.join(s.name for s in specs)}; "
          f"dashboard on http://{host}:{port} (Ctrl-C to stop)", flush=True)
    if sys.stdin is not None and sys.stdin.isatty():
        start_keyboard_estop(TransportConfig(listen=(), connect=(connect,), namespace=namespace))
    try:
        return run_supervised(specs, supervisor, TransportConfig(listen=(connect,), namespace=namespace))
    finally:
        shutil.rmtree(session_dir, ignore_errors=True)


def keyboard_command(line: str) -> bool | None:
    """A typed line as an e-stop command: True engages (``e``, ``s``, ``stop``, or just Enter),
    False releases (``reset``: an explicit word, never a stray key), None ignores it."""
    word = line.strip().lower()
    if word in ("", "e", "s", "stop", "estop"):
        return True
    if word == "reset":
        return False
    return None


def start_keyboard_estop(transport: TransportConfig) -> None:
    """The terminal's e-stop: Enter (or ``e``) latches a stop through ``control/estop``, as the
    dashboard's button does; ``reset`` releases it. A daemon thread with a session of its own."""
    session = open_session(transport)
    publisher = session.declare_publisher(topics.key(transport.namespace, topics.CONTROL_ESTOP),
                                          congestion_control=zenoh.CongestionControl.BLOCK)
    codec = Codec()
    print("keyboard e-stop: press Enter to stop the robot, type 'reset' and Enter to release", flush=True)

    def read() -> None:
        seq = 0
        for line in sys.stdin:
            engaged = keyboard_command(line)
            if engaged is None:
                continue
            publisher.put(codec.encode(EStop(header=Header(source="keyboard", seq=seq, capture_time_s=time.time()),
                                             engaged=engaged, reason="keyboard" if engaged else "")))
            seq += 1
            print("E-STOP ENGAGED (type 'reset' to release)" if engaged else "e-stop reset", flush=True)

    threading.Thread(target=read, name="keyboard-estop", daemon=True).start()
