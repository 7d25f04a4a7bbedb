"""Simulator node: the simulated world, camera and robot in wall-clock time over Zenoh.

It plays the parts a real camera and a real arm would: it publishes each camera frame as
``camera/cloud`` and the robot's state once per policy step on ``robot/state``, and moves
the arm only by the joint commands arriving on ``safety/command``. Being the simulator, it
also judges each trial (sim_handover's outcome judge, from contacts and poses) and
publishes the trial's events on ``trial/event`` (DESIGN.md, "Trial events").

A privileged policy (the expert reads the simulator's truth, which no wire carries) runs
here through the same :class:`app.nodes.policy_node.PolicyStage`, and its actions go out
on ``policy/action`` like any policy node's, through the safety node to the robot.

Every message arriving at the robot is timed against the capture time it carries, per
stage (``latency_s``, keep-alives left out), for ``handover bench pipeline``.

The robot's own command watchdog: once a trial has had a command, no command for
``command_timeout_s`` (100 ms; the safety node sends at 50 Hz) halts the arm smoothly,
within the last command's acceleration and jerk fractions, as a real arm's controller
stops when its command stream breaks off (the safety node died, the session to it was
lost); the next command that arrives moves it again.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import logging
import threading
import time
import os
import signal
import uuid
from typing import Callable, Iterable, Iterator

import numpy as np
import zenoh

from app.recording import trial_events
from app.runtime.heartbeat import HeartbeatMonitor
from app.runtime.messages import (
    Array,
    CameraCloud,
    Codec,
    Decoder,
    Header,
    PerceptionTrack,
    PolicyAction,
    RobotState,
    SafetyCommand,
    SessionControl,
    TrialEvent,
    topics,
)
from app.nodes.policy_node import PolicyStage, action_message
from app.runtime.node import Inbox, run_node, undeclare_all
from app.policies import PRIVILEGED_POLICIES
from safety.robot_model import PANDA_JOINT_LIMITS
from app.runtime.transport import TransportConfig
from core.camera import frame_to_points
from core.interface import JointCommand, Policy
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialResult, TrialRunner

_log = logging.getLogger(__name__)

NODE_NAME = "sim"
#: timeline kinds the node publishes itself (trial_start with its key) or that close a trial
_OWN_KINDS = ("trial_start", "trial_end")


@dataclasses.dataclass(frozen=True)
class SimNodeConfig:
    speed: float = 1.0  # simulated seconds per wall-clock second
    max_lag_s: float = 0.25  # behind wall-clock by more than this: counted as an overrun
    command_timeout_s: float = 0.10  # the robot's command watchdog (wall clock)


class SimNode:
    """``privileged_policy``: makes the policy to run in-process (expert), else ``None``."""

    def __init__(self, session, namespace: str, trial_config: TrialConfig = TrialConfig(), *, policy_name: str,
                 session_uid: str, privileged_policy: Callable[[], Policy] | None = None,
                 config: SimNodeConfig = SimNodeConfig(), checkpoint: str = "", participant: str | None = None):
        self.trial_config, self.config = trial_config, config
        self.policy_name, self.session_uid, self.checkpoint, self.participant = policy_name, session_uid, checkpoint, participant
        self.stage = PolicyStage(privileged_policy, trial_config) if privileged_policy else None
        self.codec = Codec()
        self.commands = Inbox(SafetyCommand, size=8)
        self.seq = {name: 0 for name in ("cloud", "state", "event", "action")}
        self.trials_run = 0
        self.overruns = 0
        self.stale_commands = 0  # for another trial: dropped
        self.watchdog_halts = 0  # the command stream broke off mid-trial: halted at the robot
        self.latency_s = {name: collections.deque(maxlen=100_000) for name in ("track", "action", "command")}
        self._track_decoder, self._action_decoder = Decoder(PerceptionTrack), Decoder(PolicyAction)
        key = lambda name: topics.key(namespace, name)  # noqa: E731
        self._pub = {name: session.declare_publisher(key(name)) for name in
                     (topics.CAMERA_CLOUD, topics.ROBOT_STATE, topics.POLICY_ACTION)}
        # the study record: never dropped under congestion (DESIGN.md, trial events)
        self._pub[topics.TRIAL_EVENT] = session.declare_publisher(key(topics.TRIAL_EVENT),
                                                                  congestion_control=zenoh.CongestionControl.BLOCK)
        self._subscribers = [
            session.declare_subscriber(key(topics.SAFETY_COMMAND), self._on_command),
            session.declare_subscriber(key(topics.PERCEPTION_TRACK), self._on_track),
            session.declare_subscriber(key(topics.POLICY_ACTION), self._on_action),
        ]

    # --- arrivals (Zenoh callback threads) -------------------------------------------------

    def _on_command(self, sample) -> None:
        msg = self.commands.decoder.decode(sample.payload)
        if msg is not None:
            if not msg.keepalive:
                self.latency_s["command"].append(time.time() - msg.header.capture_time_s)
            self.commands.put(msg)

    def _on_track(self, sample) -> None:
        msg = self._track_decoder.decode(sample.payload)
        if msg is not None:
            self.latency_s["track"].append(time.time() - msg.header.capture_time_s)

    def _on_action(self, sample) -> None:
        msg = self._action_decoder.decode(sample.payload)
        if msg is not None and msg.header.source != NODE_NAME:
            self.latency_s["action"].append(time.time() - msg.header.capture_time_s)

    # --- publishing --------------------------------------------------------------------------

    def _put(self, topic: str, counter: str, msg) -> None:
        self._pub[topic].put(self.codec.encode(msg))
        self.seq[counter] += 1

    def _header(self, counter: str, capture_time_s: float) -> Header:
        return Header(source=NODE_NAME, seq=self.seq[counter], capture_time_s=capture_time_s)

    def _publish_event(self, kind: str, detail: dict) -> None:
        self._put(topics.TRIAL_EVENT, "event", TrialEvent(header=self._header("event", time.time()), kind=kind,
                                                          detail=detail))

    def _publish_state(self, runner: TrialRunner, uid: str) -> RobotState:
        w = runner.world
        state = RobotState(
            header=self._header("state", time.time()), joint_positions_rad=tuple(float(q) for q in w.joint_positions()),
            finger_width_m=w.finger_width(), T_world_ee=Array.from_numpy(w.T_world_ee()),
            finger_speed_mps=w.finger_speed(), gripper_closed=runner.gripper_closed, trial_uid=uid,
            trial_time_s=w.time)
        self._put(topics.ROBOT_STATE, "state", state)
        return state

    def _publish_frames(self, runner: TrialRunner, uid: str) -> None:
        for frame in runner.frames:
            points, labels = frame_to_points(frame)
            # the exposure happened this physics step: stamp it with the wall clock now
            self._put(topics.CAMERA_CLOUD, "cloud", CameraCloud(
                header=self._header("cloud", time.time()), points_m=Array.from_numpy(points.astype(np.float32)),
                labels=Array.from_numpy(labels.astype(np.uint8)), T_world_camera=Array.from_numpy(frame.T_world_camera),
                trial_uid=uid))
        runner.frames.clear()

    # --- one trial ---------------------------------------------------------------------------

    def _apply_commands(self, runner: TrialRunner, uid: str, watch: "CommandWatch") -> None:
        while (cmd := self.commands.get_nowait()) is not None:
            if cmd.trial_uid != uid:
                self.stale_commands += 1
                continue
            watch.arrived(time.monotonic(), cmd)
            runner.apply(JointCommand(np.array(cmd.joint_targets_rad) if cmd.move else None, cmd.duration_s,
                                      cmd.gripper_closed, cmd.protective_stop, halt=cmd.halt,
                                      limits=PANDA_JOINT_LIMITS, speed_scale=cmd.speed_scale,
                                      acceleration_scale=cmd.acceleration_scale, jerk_scale=cmd.jerk_scale))
        halt = watch.expired(time.monotonic(), runner.gripper_closed)
        if halt is not None:
            self.watchdog_halts += 1
            runner.apply(halt)

    def _privileged_step(self, runner: TrialRunner, state: RobotState, uid: str) -> None:
        robot = runner.robot_snapshot()
        command = self.stage.step(robot, runner.observation)
        self._put(topics.POLICY_ACTION, "action", action_message(
            command, robot, source=NODE_NAME, seq=self.seq["action"], capture_time_s=state.header.capture_time_s,
            state_seq=state.header.seq, trial_uid=uid, phase=self.stage.executive.phase))

    def run_trial(self, key: TrialKey, abort: Callable[[], bool] | None = None,
                  on_step: Callable[[TrialRunner], None] | None = None) -> TrialResult:
        """Run one trial in wall-clock time; ``abort()`` true ends it (outcome ``aborted``)."""
        uid = f"{self.session_uid}-{self.trials_run}"
        self.trials_run += 1
        runner = TrialRunner(key, None, self.trial_config, camera_on=True)
        try:
            start = trial_events.trial_start_detail(
                trial_uid=uid, session_uid=self.session_uid, object=key.object, setting=key.setting,
                repeat=key.repeat, seed=key.seed, trial_seed=key.trial_seed, policy=self.policy_name,
                checkpoint=self.checkpoint, mode="realtime",
                **({"participant": self.participant} if self.participant else {}))
            self._publish_event("trial_start", start)
            if self.stage is not None:
                self.stage.start_trial(uid, key.trial_seed)
            while self.commands.get_nowait() is not None:  # leftovers of the previous trial
                self.stale_commands += 1
            published = 1  # trial_start went out above, with the trial's key
            watch = CommandWatch(self.config.command_timeout_s)
            wall0 = time.perf_counter()
            physics_steps, aborted = 0, False
            while True:
                ahead = runner.world.time / self.config.speed - (time.perf_counter() - wall0)
                if ahead > 0:
                    time.sleep(ahead)
                elif -ahead > self.config.max_lag_s:
                    self.overruns += 1
                    wall0 = time.perf_counter() - runner.world.time / self.config.speed  # catch up, don't burst
                self._apply_commands(runner, uid, watch)
                if physics_steps % runner.substeps == 0:
                    state = self._publish_state(runner, uid)
                    if self.stage is not None:
                        self._privileged_step(runner, state, uid)
                    runner.step_index += 1
                    if on_step is not None:
                        on_step(runner)
                going = runner.physics_step()
                physics_steps += 1
                self._publish_frames(runner, uid)
                for event in runner.events[published:]:
                    self._publish_event(event["kind"], {"trial_uid": uid, "t_s": event["t_s"], **event.get("detail", {})})
                published = len(runner.events)
                if abort is not None and abort():
                    aborted = True
                if not going or aborted:
                    break
            result = runner.result()
            if aborted:
                result = dataclasses.replace(result, outcome="aborted", time_to_handover_s=None)
            live = {(e["kind"], e["t_s"]) for e in runner.events}
            for event in result.events:
                if event["kind"] in _OWN_KINDS or (event["kind"], event["t_s"]) in live:
                    continue
                self._publish_event(event["kind"], {"trial_uid": uid, "t_s": event["t_s"], **event.get("detail", {})})
            self._publish_event("trial_end", trial_events.trial_end_detail(result.to_json(), trial_uid=uid,
                                                                           t_s=runner.world.time))
            return result
        finally:
            runner.world.close()

    def run_trials(self, keys: Iterable[TrialKey], stop: threading.Event | None = None,
                   on_result: Callable[[TrialResult], None] | None = None) -> list[TrialResult]:
        results = []
        for key in keys:
            if stop is not None and stop.is_set():
                break
            result = self.run_trial(key, None if stop is None else stop.is_set)
            results.append(result)
            if on_result is not None:
                on_result(result)
        return results

    def stats(self) -> dict:
        return {"trials": self.trials_run, "published": dict(self.seq), "overruns": self.overruns,
                "stale_commands": self.stale_commands, "watchdog_halts": self.watchdog_halts,
                "commands": self.commands.counters(),
                "latency_s": {k: list(v) for k, v in self.latency_s.items()}}

    def close(self) -> None:
        undeclare_all(*self._subscribers, *self._pub.values())


class CommandWatch:
    """The robot's command watchdog for one trial (times: ``time.monotonic()``): armed by the
    first command; :meth:`expired` gives the halt once per break in the stream (a stop stays
    flagged as one: the break does not end it)."""

    def __init__(self, timeout_s: float):
        self.timeout_s = timeout_s
        self.last_s: float | None = None
        self.last: SafetyCommand | None = None
        self.halted = False

    def arrived(self, now_s: float, command: SafetyCommand) -> None:
        self.last_s, self.last, self.halted = now_s, command, False

    def expired(self, now_s: float, gripper_closed: bool) -> JointCommand | None:
        if self.last_s is None or self.halted or now_s - self.last_s <= self.timeout_s:
            return None
        self.halted = True
        return JointCommand(None, self.last.duration_s, gripper_closed, self.last.protective_stop, halt=True,
                            limits=PANDA_JOINT_LIMITS,
                            speed_scale=0.0, acceleration_scale=self.last.acceleration_scale,
                            jerk_scale=self.last.jerk_scale)


def endless_keys(objects: list[str], settings: list[str], seed: int) -> Iterator[TrialKey]:
    """Every object x setting, then the same with the next repeat, without end."""
    for repeat in itertools.count():
        for obj in objects:
            for setting in settings:
                yield TrialKey(obj, setting, repeat, seed)


class SimSession:
    """The simulator node as a process of ``handover run``: trials one after another until
    closed, steered by ``control/session`` (app/dashboard/controls.py): ``abort`` ends the
    trial in progress (outcome ``aborted``) and pauses; ``next`` ends it too, if one runs, and
    goes on with the next; ``start`` begins a new study session (a new session id, the
    participant code of its params, only the object and setting named, if any) and goes on."""

    def __init__(self, session, namespace: str, trial_config: TrialConfig, *, objects: list[str],
                 settings: list[str], seed: int, wait_for: tuple[str, ...] = (), **sim):
        self.sim = SimNode(session, namespace, trial_config, **sim)
        self.wait_for = wait_for
        self.monitor = HeartbeatMonitor(session, namespace)
        self.objects, self.settings, self.seed = objects, settings, seed
        self._keys = endless_keys(objects, settings, seed)
        self.outcomes: collections.Counter[str] = collections.Counter()
        self.controls = Inbox(SessionControl, size=16)
        self._stop, self._abort, self._paused = threading.Event(), threading.Event(), threading.Event()
        self._subscriber = session.declare_subscriber(topics.key(namespace, topics.CONTROL_SESSION), self._on_control)
        self._thread = threading.Thread(target=self._run, name="sim-trials", daemon=True)
        self._thread.start()

    def _on_control(self, sample) -> None:  # Zenoh callback thread
        msg = self.controls.decoder.decode(sample.payload)
        if msg is None:
            return
        if msg.command == "abort":
            self._paused.set()
            self._abort.set()
        elif msg.command == "next":
            self._abort.set()
            self._paused.clear()
        elif msg.command == "start":
            self.controls.put(msg)  # the trial loop applies it between trials
            self._abort.set()
            self._paused.clear()

    def _start_session(self, msg: SessionControl) -> None:
        def chosen(name: str, vocabulary: list[str]) -> list[str]:
            value = str(msg.params.get(name, "") or "")
            return [value] if value in vocabulary else vocabulary

        self.sim.session_uid = uuid.uuid4().hex[:12]
        participant = str(msg.params.get("participant", "") or "")
        self.sim.participant = participant or None
        self._keys = endless_keys(chosen("object", self.objects), chosen("setting", self.settings), self.seed)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                while (msg := self.controls.get_nowait()) is not None:
                    self._start_session(msg)
                if self._paused.is_set() or not self._others_alive():
                    self._stop.wait(0.05)
                    continue
                self._abort.clear()
                result = self.sim.run_trial(next(self._keys), lambda: self._abort.is_set() or self._stop.is_set())
                self.outcomes.update([result.outcome])
        except Exception:  # the supervisor sees the heartbeat go on: end the process so it restarts it
            _log.exception("simulator failed")
            os.kill(os.getpid(), signal.SIGTERM)

    def _others_alive(self) -> bool:
        """A trial starts only once every node it needs is up (they start in any order)."""
        statuses = self.monitor.statuses()
        return all(statuses.get(name) == "alive" for name in self.wait_for)

    def stats(self) -> dict:
        return {**self.sim.stats(), "outcomes": dict(self.outcomes)}

    def close(self) -> None:
        undeclare_all(self._subscriber)
        self.monitor.close()
        self._stop.set()
        self._thread.join(timeout=10.0)
        self.sim.close()


def run_sim_node(transport: TransportConfig, trial_config: TrialConfig, *, policy: str,
                 make_policy: Callable[[], Policy], objects: list[str], settings: list[str], seed: int = 0,
                 wait_for: tuple[str, ...] = (), **run) -> dict:
    session_uid = uuid.uuid4().hex[:12]
    return run_node(NODE_NAME, lambda session, namespace: SimSession(
        session, namespace, trial_config, objects=objects, settings=settings, seed=seed, wait_for=wait_for,
        policy_name=policy,
        session_uid=session_uid,
        privileged_policy=make_policy if policy in PRIVILEGED_POLICIES else None), transport, **run)
