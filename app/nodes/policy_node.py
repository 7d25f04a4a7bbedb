"""Policy node: ``robot/state`` and ``perception/track`` in, ``policy/action`` out.

:class:`PolicyStage` is the policy with its grasp executive (policy/executive.py), one
trial at a time; :func:`policy_step` answers one robot state with one action message, using
the latest track of the same trial. The simulator node runs the same stage in-process for a
privileged policy (the expert reads the simulator's truth, which no wire carries).

Each robot state is a policy tick (the robot publishes one per ``policy_dt_s``), so the
policy runs at the rate it was trained at, whatever the camera's rate.
"""

from __future__ import annotations

import logging
import zlib
from typing import Callable

import numpy as np

from app.runtime.messages import Array, Header, PerceptionTrack, PolicyAction, RobotState, topics
from app.runtime.node import Event, Node, run_node
from app.runtime.transport import TransportConfig
from core.interface import Observation, Policy
from core.transforms import delta_from_pose, invert
from perception.pipeline import Track
from policy.executive import ArmCommand, GraspExecutive, PolicyStageConfig, RobotSnapshot

_log = logging.getLogger(__name__)

NODE_NAME = "policy"
#: Track status on the wire -> the tracker's own word for it
TRACK_STATUS = {"tracking": "tracking", "predicting": "predicting", "lost": "lost"}


def trial_seed_of(trial_uid: str) -> int:
    return zlib.crc32(trial_uid.encode())


def gate_threshold_of(policy: Policy | None) -> float | None:
    """The score at which ``policy``'s grasp-score gate closes (``close_gate``, the hook of the
    servo and the learned policy); None for a policy that does not close by the score."""
    gate = getattr(policy, "close_gate", None)
    return None if gate is None else float(gate.threshold)


class PolicyStage:
    """The policy and its executive for the trial in progress; a new trial resets both.

    ``display_scorer`` (a ``policy.grasp_score.GraspScorer``): for a policy that reports no
    grasp score of its own (it has no gate), the stage scores approach steps with it for the
    dashboard's plot, at most once per policy period of trial time (live, every step; a bench
    that steps on every camera frame does not pay it per frame); the policy never sees that
    score, so it acts as it does in trials."""

    def __init__(self, make_policy: Callable[[], Policy], config: PolicyStageConfig = PolicyStageConfig(), display_scorer=None):
        self.make_policy, self.config = make_policy, config
        self.display_scorer = display_scorer
        self.horizon = config.horizon_steps
        self.trial_uid: str | None = None
        self.policy: Policy | None = None
        self.executive: GraspExecutive | None = None
        self.gate_threshold: float | None = None
        self.displayed_at_s: float | None = None  # trial time of the last display score
        self.steps = 0

    def start_trial(self, trial_uid: str, seed: int) -> None:
        self.trial_uid, self.steps = trial_uid, 0
        self.policy = self.make_policy()
        self.policy.reset(seed)
        self.gate_threshold = gate_threshold_of(self.policy)
        self.displayed_at_s = None
        if self.display_scorer is not None:
            self.display_scorer.reset(seed)
        self.executive = GraspExecutive(self.config.executive, self.config.policy_dt_s, self.config.goal_position_m)

    def displayed_score(self, command: ArmCommand, track: Track | None, T_world_ee: np.ndarray,
                        trial_time_s: float) -> float | None:
        """The policy's own score, else the display scorer's while approaching with a track
        (None within a policy period of the last one)."""
        if command.grasp_score is not None or self.display_scorer is None or self.executive.phase != "approach":
            return command.grasp_score
        if track is None or not len(track.object_points):
            return None
        if self.displayed_at_s is not None and trial_time_s - self.displayed_at_s < self.config.policy_dt_s - 1e-3:
            return None
        self.displayed_at_s = trial_time_s
        return self.display_scorer.score(track.object_points, T_world_ee, track.hand_points)

    def step(self, robot: RobotSnapshot, observe: Callable[[], Observation]) -> ArmCommand:
        command = self.executive.step(robot, lambda: self.policy.act(observe()))
        self.steps += 1
        return command


def track_from_message(msg: PerceptionTrack, clock_offset_s: float) -> Track:
    """The track in the trial's clock (``capture_time_s - clock_offset_s``)."""
    return Track(
        capture_time=msg.header.capture_time_s - clock_offset_s, status=TRACK_STATUS[msg.status],
        position=np.array(msg.position_m), velocity=np.array(msg.velocity_mps),
        covariance=msg.covariance.to_numpy().copy(), object_points=msg.object_points_m.to_numpy().copy(),
        hand_points=msg.hand_points_m.to_numpy().copy(), measured_centroid=None)


def snapshot_from_state(state: RobotState) -> RobotSnapshot:
    return RobotSnapshot(state.trial_time_s, state.T_world_ee.to_numpy().copy(), state.finger_width_m,
                         state.finger_speed_mps)


def action_message(command: ArmCommand, robot: RobotSnapshot, *, source: str, seq: int, capture_time_s: float,
                   state_seq: int, trial_uid: str, phase: str, grasp_score: float | None = None,
                   grasp_threshold: float | None = None) -> PolicyAction:
    """An arm command as the wire action: the target relative to the hand pose it answers;
    ``grasp_score`` defaults to the command's own."""
    move = command.T_world_ee is not None
    delta = delta_from_pose(invert(robot.T_world_ee) @ command.T_world_ee) if move else np.zeros(6)
    return PolicyAction(
        header=Header(source=source, seq=seq, capture_time_s=capture_time_s),
        delta_pose=tuple(float(v) for v in delta), close=command.gripper_closed,
        T_ee_goal=None if command.T_ee_goal is None else Array.from_numpy(np.asarray(command.T_ee_goal, dtype=np.float64)),
        duration_s=command.duration_s, move=move, phase=phase, state_seq=state_seq, trial_uid=trial_uid,
        grasp_score=command.grasp_score if grasp_score is None else grasp_score, grasp_threshold=grasp_threshold)


def policy_step(stage: PolicyStage, state: RobotState, track: PerceptionTrack | None, seq: int) -> PolicyAction:
    """One robot state (and the latest track of its trial) into one action message.

    The action keeps the capture time of the camera frame behind its track (the robot
    state's own time when it had no track), so the safety stage and the benches measure
    latency from the frame the decision derives from."""
    if state.trial_uid != stage.trial_uid:
        stage.start_trial(state.trial_uid, trial_seed_of(state.trial_uid))
    robot = snapshot_from_state(state)
    clock_offset = state.header.capture_time_s - state.trial_time_s
    live_track = track if track is not None and track.trial_uid == state.trial_uid else None
    seen = track_from_message(live_track, clock_offset) if live_track is not None else None

    def observe() -> Observation:
        if seen is not None:
            stage.policy.observe_track(seen)
        return Observation(
            time_s=state.trial_time_s, step=stage.steps, remaining_steps=max(stage.horizon - stage.steps, 0),
            T_world_ee=robot.T_world_ee, joint_positions=np.array(state.joint_positions_rad),
            finger_width_m=state.finger_width_m, gripper_closed=state.gripper_closed, frames=[], privileged=None)

    command = stage.step(robot, observe)
    capture = live_track.header.capture_time_s if live_track is not None else state.header.capture_time_s
    return action_message(command, robot, source=NODE_NAME, seq=seq, capture_time_s=capture,
                          state_seq=state.header.seq, trial_uid=state.trial_uid, phase=stage.executive.phase,
                          grasp_score=stage.displayed_score(command, seen, robot.T_world_ee, state.trial_time_s),
                          grasp_threshold=stage.gate_threshold)


class PolicyNode(Node):
    """Answers every robot state with :func:`policy_step`, with the newest track. Only the
    newest state waits (an event queue of one): a late answer to an old state is worth less
    than a timely one to the current state."""

    name = NODE_NAME

    def __init__(self, session, namespace: str, make_policy: Callable[[], Policy],
                 config: PolicyStageConfig = PolicyStageConfig(), display_scorer=None):
        super().__init__(session, namespace, queue_size=1)
        self.stage = PolicyStage(make_policy, config, display_scorer)
        self.seq = 0
        self.actions = self.publisher(topics.POLICY_ACTION)
        self.tracks = self.subscribe(topics.PERCEPTION_TRACK, into=None)  # the newest: tracks.latest
        self.states = self.subscribe(topics.ROBOT_STATE)
        self.start()

    @property
    def latest_track(self) -> PerceptionTrack | None:
        return self.tracks.latest

    def step(self, event: Event) -> None:
        # a policy that raises answers nothing (counted in errors): the safety stage holds the arm
        action = policy_step(self.stage, event.message, self.tracks.latest, self.seq)
        self.actions.put(action)
        self.seq += 1

    def stats(self) -> dict:
        return {"published": self.seq, "errors": self.errors, "states": self.states.counters(),
                "tracks": self.tracks.counters()}


def run_policy_node(make_policy: Callable[[], Policy], transport: TransportConfig = TransportConfig(),
                    config: PolicyStageConfig = PolicyStageConfig(), display_scorer=None, **run) -> dict:
    return run_node(NODE_NAME, lambda session, namespace: PolicyNode(session, namespace, make_policy, config,
                                                                     display_scorer), transport, **run)
