"""Simulator node: the simulated world, camera and robot in wall-clock time over Zenoh.

It plays the parts a real camera and a real arm would: it publishes each camera frame as
``camera/cloud`` and the robot's state once per policy step on ``robot/state``, and moves
the arm only by the joint commands arriving on ``safety/command``. Being the simulator, it
also judges each trial (sim_handover's outcome judge, from contacts and poses) and
publishes the trial's events on ``trial/event`` (app/recording/trial_events.py).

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
import os
import signal
import threading
import time
import uuid
from typing import Callable, Iterable, Iterator

import numpy as np
import zenoh

from app.nodes.policy_node import PolicyStage, action_message
from app.policies import PRIVILEGED_POLICIES
from app.recording import trial_events
from app.runtime.heartbeat import HeartbeatMonitor
from app.runtime.messages import (
    Array,
    CameraCloud,
    Header,
    RobotState,
    SafetyCommand,
    SessionControl,
    TrialEvent,
    topics,
)
from app.runtime.node import Event, Inbox, Node, run_node
from app.runtime.transport import TransportConfig
from core.camera import frame_to_points
from core.interface import JointCommand, Policy
from safety.robot_model import PANDA_JOINT_LIMITS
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


class SimNode(Node):
    """The simulated camera and robot and the judge, on the node runtime without a worker of
    its own: its owner runs the trials (:meth:`run_trial`, in the owner's thread), each by
    stepping a :class:`TrialRunner` in wall-clock time. Joint commands wait in ``commands``
    (the newest 8) for the next physics step.

    ``privileged_policy``: makes the policy to run in-process (expert), else ``None``."""

    name = NODE_NAME

    def __init__(self, session, namespace: str, trial_config: TrialConfig = TrialConfig(), *, policy_name: str,
                 session_uid: str, privileged_policy: Callable[[], Policy] | None = None,
                 config: SimNodeConfig = SimNodeConfig(), checkpoint: str = "", participant: str | None = None):
        super().__init__(session, namespace)
        self.trial_config, self.config = trial_config, config
        self.policy_name, self.session_uid, self.checkpoint, self.participant = policy_name, session_uid, checkpoint, participant
        self.stage = PolicyStage(privileged_policy, trial_config.policy_stage()) if privileged_policy else None
        self.commands = Inbox(size=8)
        self.seq = {name: 0 for name in ("cloud", "state", "event", "action")}
        self.trials_run = 0
        self.overruns = 0
        self.stale_commands = 0  # for another trial: dropped
        self.watchdog_halts = 0  # the command stream broke off mid-trial: halted at the robot
        self.latency_s = {name: collections.deque(maxlen=100_000) for name in ("track", "action", "command")}
        for topic in (topics.CAMERA_CLOUD, topics.ROBOT_STATE, topics.POLICY_ACTION):
            self.publisher(topic)
        # the study record: never dropped under congestion
        self.publisher(topics.TRIAL_EVENT, congestion_control=zenoh.CongestionControl.BLOCK)
        self.command_input = self.subscribe(topics.SAFETY_COMMAND, into=self.commands, on_message=self._on_command)
        # tracks and other nodes' actions are only timed here
        self.subscribe(topics.PERCEPTION_TRACK, into=None, on_message=self._on_track)
        self.subscribe(topics.POLICY_ACTION, into=None, on_message=self._on_action)
        self.start()

    # --- arrivals (Zenoh callback threads) -------------------------------------------------

    def _on_command(self, event: Event) -> None:
        if not event.message.keepalive:
            self.latency_s["command"].append(time.time() - event.message.header.capture_time_s)

    def _on_track(self, event: Event) -> None:
        self.latency_s["track"].append(time.time() - event.message.header.capture_time_s)

    def _on_action(self, event: Event) -> None:
        if event.message.header.source != NODE_NAME:
            self.latency_s["action"].append(time.time() - event.message.header.capture_time_s)

    # --- publishing --------------------------------------------------------------------------

    def _put(self, topic: str, counter: str, msg) -> None:
        self.outputs[topic].put(msg)
        self.seq[counter] += 1

    def _header(self, counter: str, capture_time_s: float) -> Header:
        return Header(source=NODE_NAME, seq=self.seq[counter], capture_time_s=capture_time_s)

    def _publish_event(self, kind: str, detail: dict) -> None:
        self._put(topics.TRIAL_EVENT, "event", TrialEvent(header=self._header("event", time.time()), kind=kind,
                                                          detail=detail))

    def _publish_state(self, runner: TrialRunner, uid: str) -> RobotState:
        header = self._header("state", time.time())
        robot = runner.robot_reading()
        state = RobotState(
            header=header, joint_positions_rad=tuple(float(q) for q in robot.joint_positions),
            finger_width_m=robot.finger_width_m, T_world_ee=Array.from_numpy(robot.T_world_ee),
            finger_speed_mps=robot.finger_speed_mps, gripper_closed=robot.gripper_closed, trial_uid=uid,
            trial_time_s=robot.time_s)
        self._put(topics.ROBOT_STATE, "state", state)
        return state

    def _publish_frames(self, runner: TrialRunner, uid: str) -> None:
        for frame in runner.take_frames():
            points, labels = frame_to_points(frame)
            # the exposure happened this physics step: stamp it with the wall clock now
            self._put(topics.CAMERA_CLOUD, "cloud", CameraCloud(
                header=self._header("cloud", time.time()), points_m=Array.from_numpy(points.astype(np.float32)),
                labels=Array.from_numpy(labels.astype(np.uint8)), T_world_camera=Array.from_numpy(frame.T_world_camera),
                trial_uid=uid))

    def _publish_timeline(self, uid: str, events: list[dict]) -> None:
        for event in events:
            if event["kind"] not in _OWN_KINDS:
                self._publish_event(event["kind"], {"trial_uid": uid, "t_s": event["t_s"], **event.get("detail", {})})

    # --- one trial ---------------------------------------------------------------------------

    def _apply_commands(self, runner: TrialRunner, uid: str, watch: "CommandWatch") -> None:
        while (event := self.commands.get_nowait()) is not None:
            cmd: SafetyCommand = event.message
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
            watch = CommandWatch(self.config.command_timeout_s)
            wall0 = time.perf_counter()
            aborted = False
            while True:
                ahead = runner.time_s / self.config.speed - (time.perf_counter() - wall0)
                if ahead > 0:
                    time.sleep(ahead)
                elif -ahead > self.config.max_lag_s:
                    self.overruns += 1
                    wall0 = time.perf_counter() - runner.time_s / self.config.speed  # catch up, don't burst
                self._apply_commands(runner, uid, watch)
                if runner.policy_step_due:
                    state = self._publish_state(runner, uid)
                    if self.stage is not None:
                        self._privileged_step(runner, state, uid)
                    runner.finish_policy_step()
                    if on_step is not None:
                        on_step(runner)
                going = runner.physics_step()
                self._publish_frames(runner, uid)
                self._publish_timeline(uid, runner.take_events())  # trial_start went out above, with the key
                if abort is not None and abort():
                    aborted = True
                if not going or aborted:
                    break
            result = runner.result()
            if aborted:
                result = dataclasses.replace(result, outcome="aborted", time_to_handover_s=None)
            self._publish_timeline(uid, runner.remaining_events(result))
            self._publish_event("trial_end", trial_events.trial_end_detail(result.to_json(), trial_uid=uid,
                                                                           t_s=runner.time_s))
            return result
        finally:
            runner.close()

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
                "commands": self.command_input.counters(),
                "latency_s": {k: list(v) for k, v in self.latency_s.items()}}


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


class SimSession(Node):
    """The simulator node as a process of ``handover run``: trials one after another until
    closed, steered by ``control/session`` (app/dashboard/controls.py): ``abort`` ends the
    trial in progress (outcome ``aborted``) and pauses; ``next`` ends it too, if one runs, and
    goes on with the next; ``start`` begins a new study session (a new session id, the
    participant code of its params, only the object and setting named, if any) and goes on.

    Its step runs the next trial on a tick (every 50 ms while paused or waiting for the nodes
    of ``wait_for``), and takes a ``start`` between trials."""

    name = NODE_NAME
    join_timeout_s = 10.0

    def __init__(self, session, namespace: str, trial_config: TrialConfig, *, objects: list[str],
                 settings: list[str], seed: int, wait_for: tuple[str, ...] = (), **sim):
        super().__init__(session, namespace, queue_size=16, tick_s=0.05)
        self.sim = SimNode(session, namespace, trial_config, **sim)
        self.wait_for = wait_for
        self.monitor = HeartbeatMonitor(session, namespace)
        self.objects, self.settings, self.seed = objects, settings, seed
        self._keys = endless_keys(objects, settings, seed)
        self.outcomes: collections.Counter[str] = collections.Counter()
        self._abort, self._paused = threading.Event(), threading.Event()
        self._failed = False
        self.controls = self.subscribe(topics.CONTROL_SESSION, into=None, on_message=self._on_control)
        self.start()

    def _on_control(self, event: Event) -> None:  # Zenoh callback thread: a trial may be in progress
        msg: SessionControl = event.message
        if msg.command == "abort":
            self._paused.set()
            self._abort.set()
        elif msg.command == "next":
            self._abort.set()
            self._paused.clear()
        elif msg.command == "start":
            self.events.put(event)  # queued before the trial ends, so it applies before the next one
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

    def step(self, event: Event) -> None:
        if not event.is_tick:
            self._start_session(event.message)
            return
        if self._failed or self._paused.is_set() or not self._others_alive():
            return
        self._abort.clear()
        try:
            result = self.sim.run_trial(next(self._keys), lambda: self._abort.is_set() or self.stopping.is_set())
        except Exception:  # the supervisor sees the heartbeat go on: end the process so it restarts it
            self._failed = True
            _log.exception("simulator failed")
            os.kill(os.getpid(), signal.SIGTERM)
            return
        self.outcomes.update([result.outcome])

    def _others_alive(self) -> bool:
        """A trial starts only once every node it needs is up (they start in any order)."""
        statuses = self.monitor.statuses()
        return all(statuses.get(name) == "alive" for name in self.wait_for)

    def stats(self) -> dict:
        return {**self.sim.stats(), "outcomes": dict(self.outcomes)}

    def release(self) -> None:
        self.monitor.close()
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
