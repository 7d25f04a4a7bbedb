"""Safety node: ``policy/action`` and ``robot/state`` in, ``safety/command`` and
``safety/status`` out; ``control/estop`` latches a stop.

The robot side accepts commands only from here. :func:`safety_step` runs the pure
:class:`safety.stage.SafetyStage` on one action and the robot state it answers (found by
``state_seq`` among the recent states; the newest if it is gone), with the Panda's
kinematic model for IK. While the e-stop latch is engaged every command holds the arm where
it is, flagged as a protective stop; an ``EStop(engaged=False)`` (the dashboard's Reset)
releases it, nothing else does.
"""

from __future__ import annotations

import collections
import logging
import threading
import time

import numpy as np

from app.messages import Codec, EStop, Header, PolicyAction, RobotState, SafetyCommand, SafetyStatus, topics
from app.nodes.shell import Inbox, run_node, undeclare_all
from app.transport import TransportConfig
from safety.estop import RESET_COMMAND, EStopLatch
from safety.stage import JointDecision, SafetyStage, SafetyStageConfig
from sim_handover.kinematics import PandaKinematics
from sim_handover.world import WorldConfig

_log = logging.getLogger(__name__)

NODE_NAME = "safety"


def _command(decision: JointDecision, q_now: np.ndarray, *, seq: int, capture_time_s: float,
             trial_uid: str) -> SafetyCommand:
    q = decision.q_target if decision.q_target is not None else q_now
    return SafetyCommand(
        header=Header(source=NODE_NAME, seq=seq, capture_time_s=capture_time_s),
        joint_targets_rad=tuple(float(v) for v in q), gripper_closed=decision.gripper_closed,
        protective_stop=decision.protective_stop, duration_s=decision.duration_s,
        move=decision.q_target is not None, trial_uid=trial_uid)


def safety_step(stage: SafetyStage, action: PolicyAction, state: RobotState, seq: int,
                estop: EStopLatch | None = None) -> SafetyCommand:
    q_now = np.array(state.joint_positions_rad)
    if estop is not None and estop.is_engaged:
        decision = stage.stop(q_now)
    else:
        decision = stage.step(action, state.T_world_ee.to_numpy(), q_now)
    return _command(decision, q_now, seq=seq, capture_time_s=action.header.capture_time_s, trial_uid=action.trial_uid)


def stop_command(stage: SafetyStage, state: RobotState, seq: int, now_s: float) -> SafetyCommand:
    """Hold the arm where the newest state has it, at once (the e-stop does not wait for an action)."""
    q_now = np.array(state.joint_positions_rad)
    return _command(stage.stop(q_now), q_now, seq=seq, capture_time_s=now_s, trial_uid=state.trial_uid)


class SafetyNode:
    def __init__(self, session, namespace: str, config: SafetyStageConfig = SafetyStageConfig(),
                 home_joints=WorldConfig().home_joints, keep_states: int = 16):
        self.kinematics = PandaKinematics(home_joints)
        self.stage = SafetyStage(self.kinematics.solve_ik, config)
        self.estop = EStopLatch()
        self._estops = Inbox(EStop)
        self.actions = Inbox(PolicyAction, size=4)
        self.states = Inbox(RobotState)
        self.recent_states: collections.OrderedDict[int, RobotState] = collections.OrderedDict()
        self._keep = keep_states
        self._lock = threading.Lock()
        self.codec = Codec()
        self.seq = 0
        self.unanswerable = 0  # actions that arrived before any robot state
        self._stop = threading.Event()
        self._publisher = session.declare_publisher(topics.key(namespace, topics.SAFETY_COMMAND))
        self._status = session.declare_publisher(topics.key(namespace, topics.SAFETY_STATUS))
        self.status_seq = 0
        self._subscribers = [
            session.declare_subscriber(topics.key(namespace, topics.CONTROL_ESTOP), self._on_estop),
            session.declare_subscriber(topics.key(namespace, topics.ROBOT_STATE), self._on_state),
            session.declare_subscriber(topics.key(namespace, topics.POLICY_ACTION), self.actions.on_sample),
        ]
        self._worker = threading.Thread(target=self._run, name="safety-step", daemon=True)
        self._worker.start()

    def _on_state(self, sample) -> None:  # Zenoh callback thread
        msg = self.states.decoder.decode(sample.payload)
        if msg is None:
            return
        with self._lock:
            self.recent_states[msg.header.seq] = msg
            while len(self.recent_states) > self._keep:
                self.recent_states.popitem(last=False)

    def _on_estop(self, sample) -> None:  # Zenoh callback thread: latch at once, act in the worker
        msg = self._estops.decoder.decode(sample.payload)
        if msg is None:
            return
        if msg.engaged:
            self.estop.engage(msg.reason or "estop", time.time())
            self.actions.put(msg)  # wakes the worker to stop the arm without waiting for an action
        else:
            self.estop.reset(RESET_COMMAND)

    def _publish(self, command: SafetyCommand) -> None:
        self._publisher.put(self.codec.encode(command))
        self.seq += 1
        reasons = (f"estop:{self.estop.reason}",) if self.estop.is_engaged else ()
        self._status.put(self.codec.encode(SafetyStatus(
            header=Header(source=NODE_NAME, seq=self.status_seq, capture_time_s=command.header.capture_time_s),
            protective_stop=command.protective_stop, estop_latched=self.estop.is_engaged, reasons=reasons)))
        self.status_seq += 1

    def _state_for(self, action: PolicyAction) -> RobotState | None:
        with self._lock:
            if action.state_seq in self.recent_states:
                return self.recent_states[action.state_seq]
            return next(reversed(self.recent_states.values()), None)

    def _run(self) -> None:
        while not self._stop.is_set():
            action = self.actions.get(0.05)
            if action is None:
                continue
            if isinstance(action, EStop):
                with self._lock:
                    state = next(reversed(self.recent_states.values()), None)
                if state is not None:
                    self._publish(stop_command(self.stage, state, self.seq, time.time()))
                continue
            state = self._state_for(action)
            if state is None:
                self.unanswerable += 1
                continue
            try:
                command = safety_step(self.stage, action, state, self.seq, self.estop)
            except Exception:
                _log.exception("safety step failed on action seq %d", action.header.seq)
                continue
            self._publish(command)

    def stats(self) -> dict:
        return {"published": self.seq, "rejected": dict(self.stage.counters.rejected),
                "accepted": self.stage.counters.accepted, "ik_rejected": self.stage.ik_rejected,
                "unanswerable": self.unanswerable, "estops": self.estop.engage_count, "actions": self.actions.counters(), "states": self.states.counters()}

    def close(self) -> None:
        undeclare_all(*self._subscribers)
        self._stop.set()
        self._worker.join(timeout=5.0)
        undeclare_all(self._publisher, self._status)
        self.kinematics.close()


def run_safety_node(transport: TransportConfig = TransportConfig(), config: SafetyStageConfig = SafetyStageConfig(),
                    **run) -> dict:
    return run_node(NODE_NAME, lambda session, namespace: SafetyNode(session, namespace, config), transport, **run)
