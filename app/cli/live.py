"""Live commands: ``handover run`` (the supervised session), ``handover node NAME`` (one node
alone) and ``handover replay`` (a recording republished).

``handover node`` takes one options class per node; each carries the transport options every
node shares (:class:`NodeOptions`) and only the options that node reads. The supervisor starts
nodes with these command lines (app/runtime/graph.py). Each node imports what it runs only when
it starts, so the robot-side nodes' processes load no simulator from here.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import sys
from pathlib import Path
from typing import Annotated, ClassVar

import tyro

from app.cli.common import check_policy, choose
from app.policies import make_policy, perception_of
from core.config import load_config
from core.errors import HandoverError, PipelineError, UsageError


def run(host: str = "127.0.0.1", port: int = 8080, policy: str = "gaddpg", seed: int = 0,
        objects: str = "all", settings: str = "all", headless: bool = True, config: Path | None = None,
        db: Path | None = Path("runs/study.db"), mcap: Path | None = None) -> None:
    """Live session: every node a supervised process over Zenoh on loopback; trials run
    continuously in real time, shown and steered in the browser on host:port.

    Args:
        host: address the dashboard binds (loopback by default: its buttons can stop the robot).
        port: dashboard port.
        policy: policy controlling the robot (default: the shipped GA-DDPG checkpoint).
        seed: seed of the first trial; each next trial takes the next repeat.
        objects: the objects the trials cycle through and the dashboard offers, as `handover
            trials --objects` takes them ('all': the paper's ten; procedural:N, proc-*, pool_NNN).
        settings: the person's motions, likewise ('all': the paper's five; random:N, gen-*).
        headless: no PyBullet window (pass --no-headless for the PyBullet GUI as well).
        config: TOML overriding the trial configuration.
        db: study store that records every trial (pass --db None to record nothing).
        mcap: also record the raw streams (clouds, tracks, states, actions, commands, events) to
            this MCAP file, for `handover replay` and Foxglove.
    """
    from app.runtime.graph import run_live_session
    from sim_handover.trial.runner import TrialConfig

    from core.suite import HOUSEHOLD_OBJECTS, SETTINGS

    check_policy(policy)
    load_config(TrialConfig, config)  # fail here, not in every node
    # resolved once (procedural:N to names), so that every node offers and runs the same ones
    objects = ",".join(choose(objects, HOUSEHOLD_OBJECTS, "object"))
    settings = ",".join(choose(settings, SETTINGS, "setting"))
    if db is not None:
        db.parent.mkdir(parents=True, exist_ok=True)
    sys.exit(run_live_session(host=host, port=port, policy=policy, seed=seed, db=db, config_file=config,
                              gui=not headless, mcap=mcap, objects=objects, settings=settings))


def replay(file: tyro.conf.Positional[Path], speed: float = 1.0, topics: tuple[str, ...] = (),
           namespace: str = "default", listen: tuple[str, ...] = ("tcp/127.0.0.1:0",),
           connect: tuple[str, ...] = (), wait_for: tuple[str, ...] = (), wait_timeout_s: float = 30.0) -> None:
    """Republish a recorded session (`handover node mcap`, `handover run --mcap`) over Zenoh in
    its recorded timing, e.g. to feed a perception or policy node or the dashboard.

    Args:
        file: MCAP file of a session (one a crash cut short plays up to its last complete chunk).
        speed: playback rate (2.0: twice as fast).
        topics: only these topics (e.g. camera/cloud robot/state); default: every recorded one.
        namespace: key space handover/<namespace>/... to publish on (not necessarily the recorded one).
        listen: Zenoh endpoints to listen on (loopback by default).
        connect: Zenoh endpoints of the nodes or router to feed.
        wait_for: nodes to wait for (alive) before the first message, e.g. perception.
        wait_timeout_s: how long to wait for them.
    """
    from app.recording.replay import run_replay
    from app.runtime.transport import TransportConfig

    try:
        transport = TransportConfig(listen=listen, connect=connect, namespace=namespace)
        stats = run_replay(file, transport, speed=speed, only=topics, wait_for=wait_for, wait_timeout_s=wait_timeout_s)
    except HandoverError:  # a file that is not a recording
        raise
    except ValueError as e:  # an endpoint, topic or speed
        raise UsageError(str(e)) from None
    except TimeoutError as e:
        raise PipelineError(str(e)) from None
    except KeyboardInterrupt:
        raise SystemExit("replay: interrupted") from None
    print(f"replayed {stats['messages']} messages {stats['sent']}"
          + ("" if stats["complete"] else f" ({file} ends early: its recorder did not close it)"), flush=True)


# --- handover node NAME ------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class NodeOptions:
    """How a node joins the Zenoh session, and for how long it runs."""

    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    """Zenoh endpoints to listen on (loopback by default; name another address to serve a network)."""
    connect: tuple[str, ...] = ()
    """Zenoh endpoints of peers or a router to connect to."""
    router: bool = False
    """run as a client of the router given in --connect instead of as a peer."""
    namespace: str = "default"
    """key space handover/<namespace>/..."""
    duration_s: float | None = None
    """stop after this long (default: run until Ctrl-C)."""

    name: ClassVar[str]

    def transport(self):
        from app.runtime.transport import TransportConfig

        try:
            return TransportConfig(mode="client" if self.router else "peer", listen=() if self.router else self.listen,
                                   connect=self.connect, namespace=self.namespace)
        except ValueError as e:
            raise UsageError(str(e)) from None

    def run(self, transport) -> dict:
        """Run the node until Ctrl-C or ``duration_s``; its final stats."""
        raise NotImplementedError

    def summary(self, stats: dict) -> str:
        """The node's counters in one line (long lists such as latencies left out)."""
        return ", ".join(f"{k} {v}" for k, v in stats.items() if not isinstance(v, (list, dict)) or k == "decoder")


def _trial_config(config: Path | None, gui: bool = False):
    from sim_handover.trial.runner import TrialConfig

    trial_config = load_config(TrialConfig, config)
    if gui:
        trial_config = dataclasses.replace(trial_config, world=dataclasses.replace(trial_config.world, gui=True))
    return trial_config


@dataclasses.dataclass(frozen=True, kw_only=True)
class PerceptionOptions(NodeOptions):
    """Perception: camera clouds to object tracks."""

    policy: str = "servo"
    """perceive as this policy does (a checkpoint's own perception config)."""

    name: ClassVar[str] = "perception"

    def run(self, transport) -> dict:
        from app.nodes.perception_node import run_perception_node

        check_policy(self.policy)
        return run_perception_node(transport, perception_of(self.policy), duration_s=self.duration_s)


@dataclasses.dataclass(frozen=True, kw_only=True)
class PolicyOptions(NodeOptions):
    """The policy: observations to actions."""

    policy: str = "servo"
    """the policy to run (a privileged policy such as the expert runs in the sim node instead)."""
    config: Path | None = None
    """TOML overriding the trial configuration (the policy's timing)."""
    display_grasp_score: bool = True
    """score each approach step with the shipped grasp evaluator for the dashboard's plot when
    the policy has no gate of its own (the policy does not see that score)."""

    name: ClassVar[str] = "policy"

    def run(self, transport) -> dict:
        from app.nodes.policy_node import run_policy_node

        check_policy(self.policy)
        return run_policy_node(functools.partial(make_policy, self.policy), transport, _trial_config(self.config).policy_stage(),
                               display_scorer=_display_scorer() if self.display_grasp_score else None,
                               duration_s=self.duration_s)


@dataclasses.dataclass(frozen=True, kw_only=True)
class SafetyOptions(NodeOptions):
    """The safety layer between policy and robot: limits, separation, trajectories, e-stop."""

    latch_file: Path | None = None
    """keep the e-stop latch in this file, so that a restarted node comes back engaged if the
    e-stop was engaged."""

    name: ClassVar[str] = "safety"

    def run(self, transport) -> dict:
        from app.nodes.safety_node import run_safety_node

        return run_safety_node(transport, latch_file=self.latch_file, duration_s=self.duration_s)


@dataclasses.dataclass(frozen=True, kw_only=True)
class SimOptions(NodeOptions):
    """The simulated camera and robot: trials back to back, the next as one ends."""

    policy: str = "servo"
    """the session's policy (a privileged one, such as the expert, runs in this node)."""
    config: Path | None = None
    """TOML overriding the trial configuration."""
    seed: int = 0
    """batch seed."""
    objects: str = "all"
    """objects ('all' or comma-separated), cycled through."""
    settings: str = "all"
    """settings ('all' or comma-separated), cycled through."""
    gui: bool = False
    """open the PyBullet window."""
    wait_for: tuple[str, ...] = ()
    """nodes to wait for (alive) before each trial."""

    name: ClassVar[str] = "sim"

    def run(self, transport) -> dict:
        from app.nodes.sim_node import run_sim_node
        from core.suite import HOUSEHOLD_OBJECTS, SETTINGS

        check_policy(self.policy)
        trial_config = _trial_config(self.config, self.gui)
        return run_sim_node(transport, trial_config, policy=self.policy,
                            make_policy=functools.partial(make_policy, self.policy, expert=trial_config.expert),
                            objects=choose(self.objects, HOUSEHOLD_OBJECTS, "object"),
                            settings=choose(self.settings, SETTINGS, "setting"), seed=self.seed,
                            wait_for=self.wait_for, duration_s=self.duration_s)


@dataclasses.dataclass(frozen=True, kw_only=True)
class RecorderOptions(NodeOptions):
    """The study recorder: trial events and questionnaire answers into the study store."""

    db: Path
    """study database to write (created if missing)."""

    name: ClassVar[str] = "recorder"

    def run(self, transport) -> dict:
        from app.nodes.recorder_node import run_recorder_node

        self.db.parent.mkdir(parents=True, exist_ok=True)
        return run_recorder_node(self.db, transport, duration_s=self.duration_s)

    def summary(self, stats: dict) -> str:
        return (f"recorded {stats['recorded']}, dropped {stats['dropped']} (payloads {stats['decoder']}), "
                f"store errors {stats['errors']}, marked incomplete at start {stats['recovered']}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class DashboardOptions(NodeOptions):
    """The dashboard: the browser view and session controls, served on host:port."""

    host: str = "127.0.0.1"
    """address to bind (loopback by default: its buttons can stop the robot)."""
    port: int = 8080
    """port to serve on."""
    objects: str = "all"
    """objects the session form offers ('all' or comma-separated, as the sim node's)."""
    settings: str = "all"
    """settings the session form offers, likewise."""

    name: ClassVar[str] = "dashboard"

    def run(self, transport) -> dict:
        from app.dashboard.view import ViewConfig
        from app.nodes.dashboard_node import DashboardNodeConfig, run_dashboard_node
        from core.suite import HOUSEHOLD_OBJECTS, SETTINGS

        view = ViewConfig(objects=tuple(choose(self.objects, HOUSEHOLD_OBJECTS, "object")),
                          settings=tuple(choose(self.settings, SETTINGS, "setting")))
        try:
            config = DashboardNodeConfig(host=self.host, port=self.port, view=view)
        except ValueError as e:
            raise UsageError(str(e)) from None
        return run_dashboard_node(transport, config, duration_s=self.duration_s,
                                  on_start=lambda url: print(f"dashboard: {url}  (Ctrl-C to stop)", flush=True))


@dataclasses.dataclass(frozen=True, kw_only=True)
class McapOptions(NodeOptions):
    """The MCAP recorder: every pipeline topic into an MCAP file."""

    out: Path
    """MCAP file to write (if it exists: the next free FILE.N.mcap beside it)."""
    viewer_channels: bool = True
    """also write Foxglove channels (clouds, track, frames as JSON; --no-viewer-channels: the raw
    streams only, less than half the file)."""

    name: ClassVar[str] = "mcap"

    def run(self, transport) -> dict:
        from app.nodes.mcap_node import run_mcap_node
        from app.recording.mcap_io import McapConfig

        return run_mcap_node(self.out, transport, McapConfig(viewer=self.viewer_channels), duration_s=self.duration_s)


#: ``handover node NAME [options]``: one subcommand per node
NodeCommand = (Annotated[PerceptionOptions, tyro.conf.subcommand(PerceptionOptions.name)]
               | Annotated[PolicyOptions, tyro.conf.subcommand(PolicyOptions.name)]
               | Annotated[SafetyOptions, tyro.conf.subcommand(SafetyOptions.name)]
               | Annotated[SimOptions, tyro.conf.subcommand(SimOptions.name)]
               | Annotated[RecorderOptions, tyro.conf.subcommand(RecorderOptions.name)]
               | Annotated[DashboardOptions, tyro.conf.subcommand(DashboardOptions.name)]
               | Annotated[McapOptions, tyro.conf.subcommand(McapOptions.name)])


def node(node: tyro.conf.OmitSubcommandPrefixes[NodeCommand]) -> None:
    """Run one node alone (e.g. on another host), until Ctrl-C."""
    transport = node.transport()
    print(f"node {node.name}: namespace {node.namespace!r}, listen {list(transport.listen)}, "
          f"connect {list(transport.connect)}", flush=True)
    stats = node.run(transport)
    print(f"node {node.name}: {node.summary(stats)}", flush=True)


def _display_scorer():
    """The shipped grasp evaluator for the dashboard's plot; without its weights, none (logged)."""
    from policy.checkpoint import CheckpointError
    from policy.grasp_score import DEFAULT_CHECKPOINT, GraspScorer

    try:
        return GraspScorer.from_checkpoint(DEFAULT_CHECKPOINT)
    except (FileNotFoundError, CheckpointError) as e:
        logging.getLogger(__name__).warning("no grasp score on the dashboard: %s", e)
        return None
