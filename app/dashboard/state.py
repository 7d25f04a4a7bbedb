"""What the dashboard shows, as a pure model: messages in, a frozen snapshot out.

:class:`DashboardState` keeps the latest message of every watched topic, the session's
trial table (from the trial-event stream, app/recording/trial_events.py), the handover state, the
grasp-score series and per-stage latency. It does no I/O and takes the receive time as an
argument, so tests drive it with made-up clocks; the node feeds it from Zenoh callbacks
(under a lock) and the render loop reads :meth:`DashboardState.snapshot`.

Latency of a stage is the age of its message on arrival: receive time (``time.time()``)
minus ``header.capture_time_s`` of the camera frame it derives from. It is only meaningful
when the capture times are wall-clock times, as in a live session.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from typing import Literal

import numpy as np

from app.recording.trial_events import TrialEventError, parse_trial_start, result_from_end_detail, stamp
from app.runtime.messages import (
    CameraCloud,
    Message,
    PerceptionTrack,
    PolicyAction,
    RobotState,
    SafetyStatus,
    TrialEvent,
    topics,
)

HandoverState = Literal["waiting", "approaching", "grasping", "retreating", "done"]

#: How a trial event moves the handover state; kinds not listed leave it as it is.
#: grasp_open is an empty grasp: the robot backs off and approaches again.
HANDOVER_TRANSITIONS: dict[str, HandoverState] = {
    "trial_start": "waiting",
    "robot_motion_start": "approaching",
    "grasp_close": "grasping",
    "grasp_open": "approaching",
    "release": "retreating",
    "success": "done",
    "failure": "done",
    "trial_end": "done",
}

#: Pipeline stages whose latency is shown, in data-flow order, by the topic they publish.
#: All but the robot carry the capture time of a camera frame; robot/state is stamped with
#: its own sample time, so its age is transport delay only and adds to no other stage.
LATENCY_STAGES: dict[str, str] = {
    topics.CAMERA_CLOUD: "camera",
    topics.PERCEPTION_TRACK: "perception",
    topics.POLICY_ACTION: "policy",
    topics.SAFETY_STATUS: "safety",
    topics.ROBOT_STATE: "robot",
}
CAMERA_CHAIN = ("camera", "perception", "policy", "safety")


@dataclasses.dataclass(frozen=True)
class DashboardConfig:
    """What the model keeps: series and latency windows, in samples. The grasp plot's
    threshold line is the one the policy's actions carry (``PolicyAction.grasp_threshold``)."""

    grasp_series_len: int = 600
    latency_window: int = 200

    def __post_init__(self):
        if self.grasp_series_len < 2 or self.latency_window < 1:
            raise ValueError(f"grasp_series_len must be >= 2 and latency_window >= 1, got "
                             f"{self.grasp_series_len} and {self.latency_window}")


@dataclasses.dataclass(frozen=True)
class TrialRow:
    """One row of the session's trial table; the result fields are None while it runs."""

    trial_uid: str
    object: str
    setting: str
    repeat: int
    policy: str
    participant: str = ""
    outcome: str | None = None
    time_to_handover_s: float | None = None
    grasp_attempts: int | None = None


@dataclasses.dataclass(frozen=True)
class StageLatency:
    stage: str
    median_s: float
    p95_s: float
    n: int


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """Everything the view draws, copied out of the state so rendering holds no lock.

    ``versions`` counts the messages received per topic, so the view redraws only what
    changed; ``T_world_goal`` is the predicted grasp pose in the world (None when the
    latest action has none or no robot state preceded it)."""

    cloud: CameraCloud | None
    track: PerceptionTrack | None
    robot: RobotState | None
    action: PolicyAction | None
    safety: SafetyStatus | None
    T_world_goal: np.ndarray | None
    versions: dict[str, int]
    trials: tuple[TrialRow, ...]
    handover_state: HandoverState
    grasp_t_s: np.ndarray
    grasp_score: np.ndarray
    grasp_threshold: float | None  # the policy's gate closes at this score; None: it does not close by the score
    latency: tuple[StageLatency, ...]
    bad_events: int

    @property
    def finished(self) -> tuple[TrialRow, ...]:
        return tuple(t for t in self.trials if t.outcome is not None)

    @property
    def success_rate(self) -> float | None:
        done = self.finished
        return sum(t.outcome == "success" for t in done) / len(done) if done else None

    @property
    def mean_time_to_handover_s(self) -> float | None:
        times = [t.time_to_handover_s for t in self.finished
                 if t.outcome == "success" and t.time_to_handover_s is not None]
        return float(np.mean(times)) if times else None

    @property
    def current_trial(self) -> TrialRow | None:
        return self.trials[-1] if self.trials and self.trials[-1].outcome is None else None


class DashboardState:
    """The dashboard's model; not thread-safe (the node serialises access)."""

    def __init__(self, config: DashboardConfig = DashboardConfig()):
        self.config = config
        self.latest: dict[str, Message] = {}
        self.versions: dict[str, int] = {}
        self.trials: dict[str, TrialRow] = {}
        self.handover_state: HandoverState = "waiting"
        self.T_world_goal: np.ndarray | None = None
        self.bad_events = 0  # trial events that break the stream contract (logged by the node)
        self._grasp: deque[tuple[float, float]] = deque(maxlen=config.grasp_series_len)
        self._grasp_t0: float | None = None
        self._grasp_threshold: float | None = None
        self._ages: dict[str, deque[float]] = {t: deque(maxlen=config.latency_window) for t in LATENCY_STAGES}

    def receive(self, topic: str, msg: Message, received_s: float) -> None:
        """Take one decoded message of ``topic`` received at ``received_s`` (``time.time()``).
        A trial event that breaks the stream contract raises TrialEventError after being counted."""
        if topic not in topics.TYPES or not isinstance(msg, topics.TYPES[topic]):
            raise TypeError(f"{type(msg).__name__} is not the message type of topic {topic!r}")
        self.latest[topic] = msg
        self.versions[topic] = self.versions.get(topic, 0) + 1
        if topic in self._ages:
            self._ages[topic].append(received_s - msg.header.capture_time_s)
        if isinstance(msg, PolicyAction):
            self._take_action(msg)
        elif isinstance(msg, TrialEvent):
            try:
                self._take_event(msg)
            except TrialEventError:
                self.bad_events += 1
                raise

    def _take_action(self, action: PolicyAction) -> None:
        robot = self.latest.get(topics.ROBOT_STATE)
        # The goal is relative to the hand pose the policy saw: compose it now, with the
        # latest robot state, so the outline stays put in the world while the arm moves.
        if action.T_ee_goal is not None and robot is not None:
            self.T_world_goal = robot.T_world_ee.to_numpy() @ action.T_ee_goal.to_numpy()
        else:
            self.T_world_goal = None
        score = action.grasp_score
        if score is not None:
            self._grasp_threshold = action.grasp_threshold
            t = action.header.capture_time_s
            if self._grasp_t0 is None:
                self._grasp_t0 = t
            self._grasp.append((t - self._grasp_t0, float(score)))

    def _take_event(self, event: TrialEvent) -> None:
        uid, _ = stamp(event.detail)
        if event.kind == "trial_start":
            start = parse_trial_start(event.detail)
            self.trials[uid] = TrialRow(uid, start["object"], start["setting"], start["repeat"], start["policy"],
                                        start.get("participant", ""))
            self._grasp.clear()
            self._grasp_t0 = None
        elif event.kind == "trial_end":
            row = self.trials.get(uid)
            if row is None:
                raise TrialEventError(f"trial_end: no trial_start seen for trial_uid {uid!r}")
            result = result_from_end_detail(event.detail)
            self.trials[uid] = dataclasses.replace(row, outcome=str(result["outcome"]),
                                                   time_to_handover_s=result["time_to_handover_s"],
                                                   grasp_attempts=result["grasp_attempts"])
        self.handover_state = HANDOVER_TRANSITIONS.get(event.kind, self.handover_state)

    def latency(self) -> tuple[StageLatency, ...]:
        out = []
        for topic, stage in LATENCY_STAGES.items():
            ages = self._ages[topic]
            if ages:
                median, p95 = np.quantile(np.fromiter(ages, float), [0.5, 0.95])
                out.append(StageLatency(stage, float(median), float(p95), len(ages)))
        return tuple(out)

    def snapshot(self) -> Snapshot:
        series = np.array(self._grasp, dtype=np.float64).reshape(-1, 2)
        return Snapshot(
            cloud=self.latest.get(topics.CAMERA_CLOUD), track=self.latest.get(topics.PERCEPTION_TRACK),
            robot=self.latest.get(topics.ROBOT_STATE), action=self.latest.get(topics.POLICY_ACTION),
            safety=self.latest.get(topics.SAFETY_STATUS), T_world_goal=self.T_world_goal,
            versions=dict(self.versions), trials=tuple(self.trials.values()), handover_state=self.handover_state,
            grasp_t_s=series[:, 0].copy(), grasp_score=series[:, 1].copy(),
            grasp_threshold=self._grasp_threshold, latency=self.latency(), bad_events=self.bad_events,
        )
