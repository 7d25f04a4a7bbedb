"""Safety node: ``policy/action`` and ``robot/state`` in, ``safety/command`` and
``safety/status`` out; ``control/estop`` latches a stop.

The robot side accepts commands only from here. Each action goes through the e-stop and the
watchdogs (:func:`override`), then the pure :class:`safety.stage.SafetyStage`, with the robot
state it answers (found by ``state_seq`` among the recent states; the newest if it is gone),
with the Panda's kinematic model in numpy (core/panda_kinematics.py: no simulator here) for
IK and the arm's geometry. While the e-stop latch is engaged every command holds the arm where
it is, flagged as a protective stop; an ``EStop(engaged=False)`` (the dashboard's Reset)
releases it, nothing else does.

Between actions (the policy acts every 150 ms) the node ticks every ``period_s`` (50 Hz):
each tick runs the watchdogs of the trial in progress (:func:`node_watchdog`) and publishes
a command, so the robot's own command watchdog (100 ms, app/nodes/sim_node.py) sees a steady
stream while this node lives. A tick with every input fresh re-sends the newest decision as
a keep-alive (``move=False``: the motion under way goes on); a stale input replaces it with
the stop its watchdog asks for, until the input is fresh again. Watched per trial:

- ``perception``: the newest track of the trial, by its capture time; stale after 150 ms:
  protective stop (the separation monitor is blind). None yet: the robot waits at rest.
- ``policy``: the liveliness of the node whose actions the trial gets (its heartbeat and
  token, app/runtime/heartbeat.py), if that node announces itself; lost or stale: smooth halt.
"""

from __future__ import annotations

import collections
import threading
import time
from pathlib import Path

import msgspec
import numpy as np

from app.runtime.heartbeat import HeartbeatMonitor
from app.runtime.messages import (
    EStop,
    Header,
    PerceptionTrack,
    PolicyAction,
    RobotState,
    SafetyCommand,
    SafetyStatus,
    topics,
)
from app.runtime.node import Event, Node, run_node
from app.runtime.transport import TransportConfig
from core.panda import HOME_JOINTS
from core.panda_kinematics import PandaModel
from safety.estop import RESET_COMMAND, EStopLatch
from safety.robot_model import PandaRobotModel
from safety.stage import JointDecision, PersonView, SafetyStage, SafetyStageConfig, centroid_velocity
from safety.watchdog import HALT, PROTECTIVE_STOP, InputSpec, Watchdog, WatchdogConfig, WatchdogStatus

NODE_NAME = "safety"
TICK_S = 0.02  # 50 Hz: five commands within the robot's 100 ms command watchdog


def node_watchdog(perception_deadline_s: float = 0.15) -> Watchdog:
    """The watchdog of one trial. ``policy`` is fed every tick while its node is alive, so its
    deadline only needs to span a few ticks."""
    return Watchdog(WatchdogConfig(inputs={"perception": InputSpec(perception_deadline_s, PROTECTIVE_STOP),
                                           "policy": InputSpec(5 * TICK_S, HALT)}))


def _command(decision: JointDecision, q_now: np.ndarray, *, seq: int, capture_time_s: float,
             trial_uid: str) -> SafetyCommand:
    q = decision.q_target if decision.q_target is not None else q_now
    return SafetyCommand(
        header=Header(source=NODE_NAME, seq=seq, capture_time_s=capture_time_s),
        joint_targets_rad=tuple(float(v) for v in q), gripper_closed=decision.gripper_closed,
        protective_stop=decision.protective_stop, duration_s=decision.duration_s,
        move=decision.q_target is not None, trial_uid=trial_uid, halt=decision.halt,
        speed_scale=decision.speed_scale, acceleration_scale=decision.acceleration_scale,
        jerk_scale=decision.jerk_scale)


def keepalive(command: SafetyCommand, seq: int) -> SafetyCommand:
    """``command`` again, for the robot's watchdog: the same stop flags and gripper, no new target."""
    return msgspec.structs.replace(command, header=msgspec.structs.replace(command.header, seq=seq), move=False,
                                   keepalive=True)


class HandView:
    """The person's hand as this trial's tracks show it: the newest hand points and the velocity
    of their centroid between the last two tracks (ISO defaults until there are two)."""

    def __init__(self):
        self.trial_uid: str | None = None
        self._last: PerceptionTrack | None = None
        self.view: PersonView | None = None

    def see(self, track: PerceptionTrack) -> None:
        points = track.hand_points_m.to_numpy().astype(float).reshape(-1, 3)
        velocity = None
        if track.trial_uid == self.trial_uid and self._last is not None:
            velocity = centroid_velocity(self._last.hand_points_m.to_numpy().astype(float).reshape(-1, 3),
                                         self._last.header.capture_time_s, points, track.header.capture_time_s)
        self.trial_uid, self._last = track.trial_uid, track
        self.view = PersonView(points, velocity)

    def of(self, trial_uid: str) -> PersonView | None:
        """The hand in this trial (None: no track of it yet)."""
        return self.view if self.trial_uid == trial_uid else None


def override(stage: SafetyStage, q_now: np.ndarray, estop: EStopLatch | None = None,
             watch: WatchdogStatus | None = None) -> JointDecision | None:
    """The stop that replaces any action now: the e-stop's, else the watchdogs' (None: neither)."""
    if estop is not None and estop.is_engaged:
        return stage.stop(q_now, f"estop:{estop.reason}")
    return None if watch is None else stage.guard(watch, q_now)


def stop_command(stage: SafetyStage, state: RobotState, seq: int, now_s: float) -> SafetyCommand:
    """Hold the arm where the newest state has it, at once (the e-stop does not wait for an action)."""
    q_now = np.array(state.joint_positions_rad)
    return _command(stage.stop(q_now), q_now, seq=seq, capture_time_s=now_s, trial_uid=state.trial_uid)


def feed_watchdog(watchdog: Watchdog, trial_uid: str, track: PerceptionTrack | None, policy_status: str | None,
                  now_s: float) -> WatchdogStatus:
    """One tick: the track's capture time if it is of this trial; the policy node fresh while it
    is ``alive`` (``None``: a node that never announced itself, not watched), lost once
    ``gone``, left to go stale otherwise. Times on the wall clock the capture times use."""
    if track is not None and track.trial_uid == trial_uid:
        watchdog.feed("perception", track.header.capture_time_s)
    if policy_status in (None, "alive"):
        watchdog.feed("policy", now_s)
    elif policy_status == "gone":
        watchdog.lose("policy")
    return watchdog.check(now_s)


class SafetyNode(Node):
    """The safety stage on the node runtime: a step on every action, an engaged e-stop and a
    tick every ``tick_s``; robot states and tracks are kept as they arrive."""

    name = NODE_NAME

    def __init__(self, session, namespace: str, config: SafetyStageConfig = SafetyStageConfig(),
                 home_joints=HOME_JOINTS, keep_states: int = 16, tick_s: float = TICK_S,
                 latch_file: Path | None = None):
        super().__init__(session, namespace, queue_size=4, tick_s=tick_s)
        self.kinematics = PandaModel(home_joints)
        self.stage = SafetyStage(self.kinematics.solve_ik, config, PandaRobotModel(self.kinematics))
        self.hand = HandView()
        self.last_decision: JointDecision | None = None
        self.estop = EStopLatch(state_file=latch_file)  # with a file, a restarted node stays latched
        self.recent_states: collections.OrderedDict[int, RobotState] = collections.OrderedDict()
        self._keep = keep_states
        self._lock = threading.Lock()
        self.seq = 0
        self.unanswerable = 0  # actions that arrived before any robot state
        self.stop_ticks: collections.Counter[str] = collections.Counter()  # ticks that stopped the arm, by reason
        # the trial in progress (of the newest robot state): its watchdog, the newest command the
        # stage decided on an action (what keep-alives repeat), and where its actions come from
        self.trial_uid: str | None = None
        self.watchdog = node_watchdog()
        self.last_command: SafetyCommand | None = None
        self.action_source: str | None = None
        self.monitor = HeartbeatMonitor(session, namespace)
        self.commands = self.publisher(topics.SAFETY_COMMAND)
        self.statuses = self.publisher(topics.SAFETY_STATUS)
        self.status_seq = 0
        # an e-stop latches at once, on the callback thread; an engaged one is also an event, so
        # that the worker stops the arm without waiting for an action
        self.estops = self.subscribe(topics.CONTROL_ESTOP, on_message=self._on_estop, accept=lambda msg: msg.engaged)
        self.states = self.subscribe(topics.ROBOT_STATE, into=None, on_message=self._on_state)
        self.actions = self.subscribe(topics.POLICY_ACTION)
        self.tracks = self.subscribe(topics.PERCEPTION_TRACK, into=None, on_message=self._on_track)
        self.start()

    @property
    def track(self) -> PerceptionTrack | None:
        """The newest track, for the watchdog."""
        return self.tracks.latest

    def _on_state(self, event: Event) -> None:  # Zenoh callback thread
        msg = event.message
        with self._lock:
            self.recent_states[msg.header.seq] = msg
            while len(self.recent_states) > self._keep:
                self.recent_states.popitem(last=False)

    def _on_track(self, event: Event) -> None:  # Zenoh callback thread
        with self._lock:
            self.hand.see(event.message)

    def _on_estop(self, event: Event) -> None:  # Zenoh callback thread
        msg = event.message
        if msg.engaged:
            self.estop.engage(msg.reason or "estop", time.time())
        else:
            self.estop.reset(RESET_COMMAND)

    def _publish(self, command: SafetyCommand) -> None:
        self.commands.put(command)
        self.seq += 1
        d = self.last_decision
        reasons = (f"estop:{self.estop.reason}",) if self.estop.is_engaged else ()
        if d is not None:
            reasons += tuple(r for r in (d.reason, *d.reasons) if r is not None and r not in reasons)
        self.statuses.put(SafetyStatus(
            header=Header(source=NODE_NAME, seq=self.status_seq, capture_time_s=command.header.capture_time_s),
            protective_stop=command.protective_stop, estop_latched=self.estop.is_engaged, reasons=reasons,
            hand_distance_m=None if d is None else d.hand_distance_m, speed_scale=command.speed_scale,
            separation_scale=1.0 if d is None else d.separation_scale, halted=command.halt))
        self.status_seq += 1

    def _newest_state(self) -> RobotState | None:
        with self._lock:
            return next(reversed(self.recent_states.values()), None)

    def _state_for(self, action: PolicyAction) -> RobotState | None:
        with self._lock:
            if action.state_seq in self.recent_states:
                return self.recent_states[action.state_seq]
            return next(reversed(self.recent_states.values()), None)

    def _follow_trial(self, trial_uid: str) -> None:
        """A new trial starts with fresh watchdogs and no command to repeat."""
        if trial_uid != self.trial_uid:
            self.trial_uid, self.watchdog = trial_uid, node_watchdog()
            self.last_command, self.last_decision, self.action_source = None, None, None
            self.stage.start_trial()

    def _watch(self, now_s: float) -> WatchdogStatus:
        source = self.action_source
        seen = self.monitor.seen(source) if source is not None else None
        announced = seen is not None and (seen.beat is not None or seen.token != "unseen")
        status = self.monitor.status(source) if announced else None
        return feed_watchdog(self.watchdog, self.trial_uid, self.track, status, now_s)

    def _decide(self, decision: JointDecision, state: RobotState, capture_time_s: float,
                trial_uid: str) -> SafetyCommand:
        self.last_decision = decision
        command = _command(decision, np.array(state.joint_positions_rad), seq=self.seq,
                           capture_time_s=capture_time_s, trial_uid=trial_uid)
        self._publish(command)
        return command

    def _on_action(self, action: PolicyAction) -> None:
        state = self._state_for(action)
        if state is None:
            self.unanswerable += 1
            return
        self._follow_trial(state.trial_uid)
        if action.trial_uid == self.trial_uid:
            self.action_source = action.header.source
        q_now = np.array(state.joint_positions_rad)
        # an action the stage fails on gets no command (counted in errors): the ticks go on
        stop = override(self.stage, q_now, self.estop, self._watch(time.time()))
        with self._lock:
            person = self.hand.of(action.trial_uid)
        decision = stop or self.stage.step(action, state.T_world_ee.to_numpy(), q_now, person)
        command = self._decide(decision, state, action.header.capture_time_s, action.trial_uid)
        if stop is None and action.trial_uid == self.trial_uid:
            self.last_command = command  # an e-stop's or a watchdog's stop is not repeated once it is over

    def _tick(self) -> None:
        """Between actions: the watchdogs' stop, the e-stop's, or the newest command again."""
        state = self._newest_state()
        if state is None:
            return
        self._follow_trial(state.trial_uid)
        now = time.time()
        stop = override(self.stage, np.array(state.joint_positions_rad), self.estop, self._watch(now))
        if stop is not None:
            self.stop_ticks.update([stop.reason])
            self._decide(stop, state, now, state.trial_uid)
        elif self.last_command is not None:  # of this trial (_follow_trial drops the others)
            self._publish(keepalive(self.last_command, self.seq))

    def step(self, event: Event) -> None:
        if event.is_tick:
            self._tick()
        elif isinstance(event.message, EStop):  # engaged: hold the arm now
            state = self._newest_state()
            if state is not None:
                self.last_decision = None
                self._publish(stop_command(self.stage, state, self.seq, time.time()))
        else:
            self._on_action(event.message)

    def stats(self) -> dict:
        return {"published": self.seq, "rejected": dict(self.stage.counters.rejected),
                "accepted": self.stage.counters.accepted, "ik_rejected": self.stage.ik_rejected,
                "unanswerable": self.unanswerable, "estops": self.estop.engage_count,
                "stop_ticks": dict(self.stop_ticks), "actions": self.actions.counters(),
                "states": self.states.counters(), "errors": self.errors}

    def release(self) -> None:
        self.monitor.close()


def run_safety_node(transport: TransportConfig = TransportConfig(), config: SafetyStageConfig = SafetyStageConfig(),
                    latch_file: Path | None = None, **run) -> dict:
    return run_node(NODE_NAME, lambda session, namespace: SafetyNode(session, namespace, config, latch_file=latch_file),
                    transport, **run)
