"""One handover trial: world, camera, judge, and in lock-step the policy and its executive.

The policy runs every ``policy_dt_s`` (0.15 s, as in HandoverSim); physics runs in between.
After the policy closes the gripper, the shared grasp executive (policy/executive.py)
takes over for every policy alike. The live simulator node drives the same runner in
wall-clock time, with joint commands arriving from the safety node.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import os
import zlib
from pathlib import Path
from typing import Callable

import numpy as np

from core.camera import CameraConfig, Label
from core.interface import Action, JointCommand, JointLimits, Observation, Policy, PrivilegedState
from core.transforms import point_matching_distances
from policy.executive import ArmCommand, ExecutiveConfig, GraspExecutive, PolicyStageConfig, RobotSnapshot
from sim_handover.camera import RaycastCamera
from sim_handover.expert import ExpertConfig
from sim_handover.grasps import FINGER_OPEN_HALF_M, GraspConfig, away_from_hand, sample_grasps, with_finger_swaps
from sim_handover.hand import Grip, candidate_grips, hand_parts_for, sample_hold
from sim_handover.joint_meter import JointMeter
from sim_handover.judge import JudgeConfig, OutcomeJudge
from sim_handover.mocap import MocapSpec
from sim_handover.motion_families import resolve_motion
from sim_handover.motions import MotionConfig, TrialSpec
from sim_handover.objects import ObjectModel, resolve_object
from sim_handover.shapes import body_mesh
from sim_handover.world import HandoverWorld, WorldConfig

GRASP_CACHE_DIR = Path.home() / ".cache" / "handover" / "grasps"
GRASP_SAMPLER_VERSION = 2  # bump when sim_handover/grasps.py changes what it samples
HAND_FILTER_VERSION = 2  # bump when sim_handover/grasps.py's away_from_hand changes what it keeps


@dataclasses.dataclass(frozen=True)
class TrialConfig:
    world: WorldConfig = WorldConfig()
    motion: MotionConfig = MotionConfig()
    judge: JudgeConfig = JudgeConfig()
    # the policy and perception read object and hand points: cast only where those can be
    camera: CameraConfig = CameraConfig(focus_labels=(Label.OBJECT, Label.HAND))
    grasps: GraspConfig = GraspConfig()
    executive: ExecutiveConfig = ExecutiveConfig()
    # the privileged planner: `--policy expert`, training's demonstrations and DAgger labels
    expert: ExpertConfig = ExpertConfig()
    policy_dt_s: float = 0.15
    camera_on: bool | None = None  # None: only when the policy needs it
    metrics_every: int = 8  # physics steps between hand-distance and speed samples (30 Hz)
    min_free_grasps: int = 20  # a grip must leave at least this many grasps to the robot

    def __post_init__(self):
        steps = self.policy_dt_s * self.world.physics_hz
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
            raise ValueError(f"policy_dt_s x world.physics_hz to be a whole number of physics steps, got {steps:g}")

    def policy_stage(self) -> PolicyStageConfig:
        return PolicyStageConfig(self.executive, self.policy_dt_s, self.judge.timeout_s, tuple(self.judge.goal_position_m))


@dataclasses.dataclass(frozen=True)
class TrialKey:
    object: str
    setting: str
    repeat: int
    seed: int  # the batch seed; the trial's own seed is derived from it and the key

    def __post_init__(self):
        if self.seed < 0 or self.repeat < 0:
            raise ValueError(f"seed and repeat must be >= 0, got seed={self.seed}, repeat={self.repeat}")

    @property
    def trial_seed(self) -> int:
        mix = [self.seed, zlib.crc32(self.object.encode()), zlib.crc32(self.setting.encode()), self.repeat]
        return int(np.random.SeedSequence(mix).generate_state(1)[0])


def _geometry_digest(model: ObjectModel, config: GraspConfig) -> str:
    key = hashlib.sha256()
    for part in model.parts:
        key.update(part.kind.encode())
        key.update(np.asarray(part.size, dtype=float).tobytes())
        key.update(np.asarray(part.pose, dtype=float).round(9).tobytes())
        if part.vertices is not None:
            key.update(np.asarray(part.vertices, dtype=float).round(9).tobytes())
    key.update(repr(config).encode())
    key.update(str(GRASP_SAMPLER_VERSION).encode())
    return key.hexdigest()


_IN_MEMORY: dict[Path, np.ndarray] = {}


def _cached(name: str, compute: Callable[[], np.ndarray]) -> np.ndarray:
    """A grasp array from memory or the disk cache; computed and stored atomically when missing."""
    path = GRASP_CACHE_DIR / f"{name}.npy"
    if path not in _IN_MEMORY:
        if path.exists():
            grasps = np.load(path)
        else:
            grasps = compute()
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
            np.save(tmp, grasps)
            tmp.replace(path)  # parallel workers may race to write the same set
        _IN_MEMORY[path] = grasps
    return _IN_MEMORY[path].copy()


def _hand_digest(hand_parts: list, T_obj_hand: np.ndarray, clearance_m: float) -> str:
    """The hand's shape and its place on the object (mirror-image grips share a shape)."""
    key = hashlib.sha256(f"{HAND_FILTER_VERSION} {clearance_m!r}".encode())
    key.update(np.asarray(T_obj_hand, dtype=float).round(9).tobytes())
    for part in hand_parts:
        key.update(np.asarray(part.size, dtype=float).round(9).tobytes())
        key.update(np.asarray(part.pose, dtype=float).round(9).tobytes())
    return key.hexdigest()[:12]


def object_grasps(model: ObjectModel, config: GraspConfig) -> np.ndarray:
    """The object's antipodal grasps, cached on disk (by geometry and config) and in memory."""
    digest = _geometry_digest(model, config)
    # seeded by the geometry itself: the same shape always gets the same grasps
    return _cached(digest[:24], lambda: sample_grasps(model.mesh, np.random.default_rng(int(digest[:16], 16)), config))


def grasp_set(model: ObjectModel, grip: Grip, config: GraspConfig) -> np.ndarray:
    """The object's grasps that keep clear of the hand holding it with ``grip``, cached on disk
    (by geometry, hand and config) and in memory."""
    hand, T_obj_hand = hand_parts_for(model, grip), grip.T_obj_hand(model.extents)
    clearance = config.fingertip_clearance_m if grip.kind == "pinch" else config.hand_clearance_m

    def away_from_this_hand() -> np.ndarray:
        hand_mesh = body_mesh(hand).transformed(T_obj_hand)
        hand_points, _ = hand_mesh.sample_surface(1500, np.random.default_rng(0))
        return away_from_hand(object_grasps(model, config), hand_points, clearance, config)

    digest = _geometry_digest(model, config)
    return _cached(f"{digest[:24]}_hand{_hand_digest(hand, T_obj_hand, clearance)}", away_from_this_hand)


class NotOfferable(ValueError):
    """No way of holding the object leaves the robot enough grasps; the message says why."""


def offerable_grips(model: ObjectModel, config: TrialConfig) -> list[Grip]:
    """The grips a person would offer ``model`` with: those that leave the robot at least
    ``min_free_grasps`` grasps, or else the one that leaves the most. Raises NotOfferable
    when every grip covers all of them (or the object has no grasp at all)."""
    free = {g: len(grasp_set(model, g, config.grasps)) for g in candidate_grips(model.extents)}
    grips = [g for g, n in free.items() if n >= config.min_free_grasps]
    if grips:
        return grips
    best = max(free, key=free.get)
    if free[best] > 0:
        return [best]
    extents = " x ".join(f"{e * 100:.1f}" for e in model.extents)
    if not len(object_grasps(model, config.grasps)):
        reason = "the gripper finds no grasp on it (nothing 3-72 mm thick between parallel faces)"
    else:
        opening_cm = 200 * FINGER_OPEN_HALF_M
        reason = (f"every way of holding it ({', '.join(g.label for g in free)}) puts the hand within reach of "
                  f"the gripper on all its grasps (open, or closing from its {opening_cm:.0f} cm opening)")
    raise NotOfferable(f"object {model.name!r} ({extents} cm) cannot be offered: {reason}")


@dataclasses.dataclass
class TrialResult:
    key: TrialKey
    trial_seed: int
    outcome: str
    failures: list[str]
    time_to_handover_s: float | None
    grasp_attempts: int
    min_hand_distance_m: float
    max_ee_speed_mps: float
    protective_stops: int
    sim_time_s: float
    grip: str
    # measured peak joint velocity / acceleration / jerk as fractions of the arm's rated limits
    # (None when no command carried the limits: a bare world without a safety layer)
    max_joint_velocity_ratio: float | None = None
    max_joint_acceleration_ratio: float | None = None
    max_joint_jerk_ratio: float | None = None
    # the same for the joint controller's reference (the commanded trajectory, no tracking or contacts)
    max_commanded_joint_velocity_ratio: float | None = None
    max_commanded_joint_acceleration_ratio: float | None = None
    max_commanded_joint_jerk_ratio: float | None = None
    # the measured peaks over free motion: steps without a contact of the robot (JointMeter)
    max_free_joint_velocity_ratio: float | None = None
    max_free_joint_acceleration_ratio: float | None = None
    max_free_joint_jerk_ratio: float | None = None
    # why each grasp attempt closed, in order (Action.close_reason; None where unknown)
    close_reasons: list[str | None] = dataclasses.field(default_factory=list)
    # at the last close, the hand's point-matching distance (Eq. 2) to the nearest grasp of the
    # trial's set, by the simulator's truth: how far from a grasp the fingers closed (None: no close)
    final_close_grasp_error_m: float | None = None
    # timeline for study fluency metrics: {"t_s", "kind", "detail"}; not part of the Trials JSON
    events: list[dict] = dataclasses.field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "object": self.key.object, "setting": self.key.setting, "repeat": self.key.repeat,
            "seed": self.trial_seed, "outcome": self.outcome, "failures": self.failures,
            "time_to_handover_s": self.time_to_handover_s, "grasp_attempts": self.grasp_attempts,
            "min_hand_distance_m": self.min_hand_distance_m, "max_ee_speed_mps": self.max_ee_speed_mps,
            "protective_stops": self.protective_stops, "sim_time_s": self.sim_time_s, "grip": self.grip,
            "max_joint_velocity_ratio": self.max_joint_velocity_ratio,
            "max_joint_acceleration_ratio": self.max_joint_acceleration_ratio,
            "max_joint_jerk_ratio": self.max_joint_jerk_ratio,
            "max_commanded_joint_velocity_ratio": self.max_commanded_joint_velocity_ratio,
            "max_commanded_joint_acceleration_ratio": self.max_commanded_joint_acceleration_ratio,
            "max_commanded_joint_jerk_ratio": self.max_commanded_joint_jerk_ratio,
            "max_free_joint_velocity_ratio": self.max_free_joint_velocity_ratio,
            "max_free_joint_acceleration_ratio": self.max_free_joint_acceleration_ratio,
            "max_free_joint_jerk_ratio": self.max_free_joint_jerk_ratio,
            "close_reasons": self.close_reasons, "final_close_grasp_error_m": self.final_close_grasp_error_m,
        }


def build_world(key: TrialKey, config: TrialConfig, trial_spec: TrialSpec | MocapSpec | None = None,
                model: ObjectModel | None = None) -> tuple[HandoverWorld, np.random.Generator]:
    """The seeded scene of a trial: which object, how it is held, how the person moves."""
    rng = np.random.default_rng(key.trial_seed)
    model = model or resolve_object(key.object)
    # people offer an object so that it can be taken: only grips that leave grasps free
    grips = offerable_grips(model, config)
    grip = grips[int(rng.integers(len(grips)))]
    hold = sample_hold(rng)
    motion = trial_spec.motion(rng) if trial_spec is not None else resolve_motion(key.setting, config.motion, rng)
    return HandoverWorld(config.world, model, grip, hold, motion), rng


def ik_joint_command(command: ArmCommand, runner: "TrialRunner") -> JointCommand:
    """The arm command through the world's own IK (lock-step trials without a safety stage)."""
    q = None if command.T_world_ee is None else runner.world.solve_ik(command.T_world_ee)[0]
    return JointCommand(q, command.duration_s, command.gripper_closed)


@dataclasses.dataclass(frozen=True)
class RobotReading:
    """What the robot's own sensors report at ``time_s`` (trial time): what a real arm publishes."""

    time_s: float
    joint_positions: np.ndarray
    finger_width_m: float
    T_world_ee: np.ndarray
    finger_speed_mps: float
    gripper_closed: bool  # as last commanded


class TrialRunner:
    """One trial as a stepping object: the world, its camera and judge, and the robot side of
    the loop. Lock-step trials and the live simulator node drive it through the same calls:

    - :meth:`physics_step` advances the world one physics step (camera frames, judge, safety
      figures); :attr:`done` once the judge has decided;
    - :attr:`policy_step_due`: the next physics step begins a policy step (every ``substeps``),
      the moment for :meth:`robot_snapshot` / :meth:`robot_reading` and :meth:`observation`;
      :meth:`finish_policy_step` counts it taken;
    - :meth:`apply` a joint command at the robot;
    - :meth:`take_frames` and :meth:`take_events` hand out the camera frames and timeline
      events since the last call, :meth:`remaining_events` those the outcome adds at the end;
    - :meth:`result` judges the trial, :meth:`close` ends the world.

    Lock-step (``policy`` given): :meth:`run` to the end, or :meth:`step` one policy step at a
    time (live views); each step runs the grasp executive with the policy, turns its arm
    command into joint targets (``to_joints``; by default the world's own IK) and steps the
    physics. Live (``policy=None``): the simulator node steps the physics in wall-clock time
    and applies each joint command that arrives (app/nodes/sim_node.py).
    """

    def __init__(self, key: TrialKey, policy: Policy | None, config: TrialConfig = TrialConfig(),
                 trial_spec: TrialSpec | MocapSpec | None = None, model: ObjectModel | None = None,
                 to_joints: Callable[[ArmCommand, "TrialRunner"], JointCommand] | None = None,
                 camera_on: bool | None = None):
        self.key, self.policy, self.config = key, policy, config
        self.world, self.rng = build_world(key, config, trial_spec, model)
        w = self.world
        self.grasps_obj = grasp_set(w.obj, w.grip, config.grasps)
        self.judge = OutcomeJudge(config.judge, w.dt)
        if camera_on is None:
            camera_on = policy.needs_camera if config.camera_on is None else config.camera_on
        self.camera = RaycastCamera(config.camera) if camera_on else None
        self.camera_rng = np.random.default_rng(self.rng.integers(1 << 63))
        # drawn apart from the scene's and the sensor's draws, so that faults leave those alone
        self.fault_rng = np.random.default_rng([key.trial_seed, 1])
        self.in_transit: collections.deque = collections.deque()  # (arrival time, frame), faulty cameras only
        self.substeps = int(round(config.policy_dt_s * config.world.physics_hz))
        self.horizon = int(np.ceil(config.judge.timeout_s / config.policy_dt_s))
        self.executive = GraspExecutive(config.executive, config.policy_dt_s, config.judge.goal_position_m)
        self.to_joints = to_joints or ik_joint_command
        if policy is not None:
            policy.reset(key.trial_seed)
        self.step_index = 0  # policy steps taken
        self._gripper_closed = False  # at the robot: as last commanded
        self.attempts = 0
        # why the policy asked for each close (lock-step trials see its actions; a live trial's
        # commands come from the safety node, without the reason: None)
        self.close_reason: str | None = None
        self.close_reasons: list[str | None] = []
        self.final_close_grasp_error_m: float | None = None
        self.protective_stops = 0
        self._stopped = False
        self.joint_meter = JointMeter(w.dt)
        self.command_meter = JointMeter(w.dt)  # the controller's reference
        self.rated_limits: JointLimits | None = None  # from the commands, for the joint figures
        self.frames = []
        self.step_frames = []  # the camera frames of the current policy step (the safety layer's view)
        self.next_frame_time = 0.0
        self.first_contact_time: float | None = None  # robot first touches the object
        self._release_logged = False
        self.min_hand_distance = np.inf
        self.max_ee_speed = 0.0
        self._physics_steps = 0
        self._last_ee = w.T_world_ee()[:3, 3]
        self._last_ee_time = 0.0
        # the robot starts at once (HandoverSim's simultaneous protocol); the person moves on script
        self.events: list[dict] = [{"t_s": 0.0, "kind": "trial_start"}, {"t_s": 0.0, "kind": "robot_motion_start"}]
        if w.motion.moving:
            self.events.append({"t_s": float(w.motion.times[0]), "kind": "human_motion_start"})
        self._events_taken = 0

    @property
    def phase(self) -> str:
        return self.executive.phase

    @property
    def time_s(self) -> float:
        """Trial time (simulated seconds)."""
        return self.world.time

    @property
    def done(self) -> bool:
        """The judge has decided the outcome: no more steps."""
        return self.judge.done

    @property
    def gripper_closed(self) -> bool:
        """The gripper as last commanded at the robot."""
        return self._gripper_closed

    @property
    def policy_step_due(self) -> bool:
        """The next physics step begins a policy step (one every ``substeps`` physics steps)."""
        return self._physics_steps == 0

    def finish_policy_step(self) -> None:
        """Count a policy step as taken (the observations' ``step``)."""
        self.step_index += 1

    def robot_reading(self) -> RobotReading:
        w = self.world
        return RobotReading(w.time, w.joint_positions(), w.finger_width(), w.T_world_ee(), w.finger_speed(),
                            self._gripper_closed)

    def take_frames(self) -> list:
        """The camera frames rendered since the last call (or the last observation)."""
        frames, self.frames = self.frames, []
        return frames

    def take_events(self) -> list[dict]:
        """The timeline events (``{"t_s", "kind", "detail"?}``) since the last call, as they happen."""
        events = self.events[self._events_taken:]
        self._events_taken = len(self.events)
        return events

    def remaining_events(self, result: TrialResult) -> list[dict]:
        """The events of ``result``'s timeline that :meth:`take_events` has not handed out:
        those the outcome adds at the end (success or failure, the motions' ends, trial_end)."""
        taken = {(e["kind"], e["t_s"]) for e in self.events[:self._events_taken]}
        return [e for e in result.events if (e["kind"], e["t_s"]) not in taken]

    def close(self) -> None:
        self.world.close()

    def __enter__(self) -> TrialRunner:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _reachable(self, T_world_ee: np.ndarray) -> bool:
        # from here, as the arm would move: no retries from far-away postures
        _, position_error, rotation_error = self.world.solve_ik(T_world_ee, other_seeds=False)
        return position_error < 0.003 and rotation_error < 0.05  # tighter than the close tolerance

    def robot_snapshot(self) -> RobotSnapshot:
        w = self.world
        return RobotSnapshot(w.time, w.T_world_ee(), w.finger_width(), w.finger_speed())

    def observation(self) -> Observation:
        w = self.world
        velocity = w.path_velocity(self.config.policy_dt_s)
        if velocity is None:
            velocity = np.array(w.p.getBaseVelocity(w.object)[0])
        frames, self.frames = self.frames, []
        return Observation(
            time_s=w.time, step=self.step_index, remaining_steps=max(self.horizon - self.step_index, 0),
            T_world_ee=w.T_world_ee(), joint_positions=w.joint_positions(), finger_width_m=w.finger_width(),
            gripper_closed=self.executive.gripper_closed, frames=frames,
            privileged=PrivilegedState(w.T_world_obj(), velocity, self.grasps_obj, self._reachable),
        )

    def grasp_error_m(self) -> float | None:
        """The hand's point-matching distance to the nearest grasp of the trial's set (either
        finger assignment), from the simulator's poses; None when the set is empty."""
        if not len(self.grasps_obj):
            return None
        w = self.world
        grasps_world = w.T_world_obj() @ with_finger_swaps(self.grasps_obj)
        return float(point_matching_distances(w.T_world_ee(), grasps_world).min())

    def _event(self, kind: str, **detail) -> None:
        self.events.append({"t_s": float(self.world.time), "kind": kind, **({"detail": detail} if detail else {})})

    def apply(self, command: JointCommand) -> None:
        """A joint command at the robot: grasp attempts are counted from its gripper changes,
        protective stops from its stop flag."""
        w = self.world
        if command.gripper_closed != self.gripper_closed:
            w.set_gripper(closed=command.gripper_closed)
            if command.gripper_closed:
                self.attempts += 1
                reason = {"reason": self.close_reason} if self.close_reason is not None else {}
                self._event("grasp_close", attempt=self.attempts, **reason)
                self.close_reasons.append(self.close_reason)
                self.close_reason = None  # each close its own reason, never a stale one
                self.final_close_grasp_error_m = self.grasp_error_m()
            else:
                self._event("grasp_open", attempt=self.attempts)
            self._gripper_closed = command.gripper_closed
        if command.protective_stop and not self._stopped:
            self.protective_stops += 1
            self._event("protective_stop")
        self._stopped = command.protective_stop
        stop = command.halt or command.protective_stop
        if command.limits is not None:
            self.rated_limits = command.limits
            if stop or command.q_target is not None:
                w.follow_joints(None if stop else command.q_target, command.duration_s, command.limits,
                                command.speed_scale, command.acceleration_scale, command.jerk_scale)
        elif stop:
            w.command_joints(w.joint_positions(), command.duration_s)
        elif command.q_target is not None:
            w.command_joints(command.q_target, command.duration_s)

    def physics_step(self) -> bool:
        """One physics step with camera, judge and safety figures; True while the trial goes on."""
        w, c = self.world, self.config
        reflexes = w.reflexes
        contacts = w.step()
        if w.reflexes > reflexes:  # the robot's own protective stop (a contact held the arm back)
            self.protective_stops += 1
            self._event("protective_stop", reason="collision_reflex")
        self.judge.update(contacts)
        self.joint_meter.update(w.joint_velocities(), contacts.robot_contact)
        self.command_meter.update(w.follower.dq)
        if self.first_contact_time is None and (any(contacts.finger_contacts) or contacts.robot_pushes_object):
            self.first_contact_time = w.time
            self._event("first_contact")
        if w.release_time is not None and not self._release_logged:  # as it happens: the dashboard shows it live
            self.events.append({"t_s": float(w.release_time), "kind": "release"})
            self._release_logged = True
        if self.camera is not None and w.time >= self.next_frame_time - 1e-9:
            if not c.camera.faulty:
                self.frames.append(self.camera.render(w.scene_meshes(), self.camera_rng, capture_time=w.time))
            elif self.fault_rng.random() >= c.camera.drop_fraction:
                arrival = w.time + c.camera.latency_s + self.fault_rng.uniform(0.0, c.camera.latency_jitter_s)
                if self.in_transit:
                    arrival = max(arrival, self.in_transit[-1][0])
                self.in_transit.append((arrival, self.camera.render(w.scene_meshes(), self.camera_rng, capture_time=w.time)))
            self.next_frame_time += 1.0 / c.camera.fps
        while self.in_transit and self.in_transit[0][0] <= w.time + 1e-9:
            self.frames.append(self.in_transit.popleft()[1])
        if self._physics_steps % c.metrics_every == 0:
            ee = contacts.ee_position
            if w.time > self._last_ee_time:
                self.max_ee_speed = max(self.max_ee_speed, float(np.linalg.norm(ee - self._last_ee) / (w.time - self._last_ee_time)))
            self._last_ee, self._last_ee_time = ee, w.time
            closest = w.p.getClosestPoints(w.robot, w.hand, 1.0)
            if closest:
                self.min_hand_distance = min(self.min_hand_distance, min(pt[8] for pt in closest))
        self._physics_steps = (self._physics_steps + 1) % self.substeps
        return not self.judge.done

    def _act(self) -> Action:
        action = self.policy.act(self.observation())
        if action.close:
            self.close_reason = action.close_reason
        return action

    def step(self) -> bool:
        """One lock-step policy step; returns True while the trial goes on."""
        if self.judge.done:
            return False
        self.step_frames = list(self.frames)
        command = self.executive.step(self.robot_snapshot(), self._act)
        if self.executive.phase == "retreat":
            self.frames.clear()  # no policy reads frames while carrying; keep memory flat
        self.apply(self.to_joints(command, self))
        for _ in range(self.substeps):
            if not self.physics_step():
                break
        self.finish_policy_step()
        return not self.judge.done

    def timeline(self) -> list[dict]:
        """The trial's events in time order, closed by the outcome."""
        w, j = self.world, self.judge
        events = list(self.events)
        # the person stops at the path's end, once they have yielded to the robot, or on letting go
        path_end = w.motion.times[-1] if w.giver_time >= w.motion.times[-1] else None
        stops = [t for t in (path_end, w.giver_still_at, w.release_time) if t is not None]
        if w.motion.moving and stops:
            events.append({"t_s": float(min(stops)), "kind": "human_motion_stop"})
        end = j.success_time if j.outcome == "success" else j.failure_times.get(j.outcome, w.time)
        events.append({"t_s": float(end), "kind": "success" if j.outcome == "success" else "failure",
                       "detail": {"outcome": j.outcome}})
        events += [{"t_s": float(w.time), "kind": "robot_motion_stop"}, {"t_s": float(w.time), "kind": "trial_end"}]
        return sorted(events, key=lambda e: e["t_s"])

    def _joint_figures(self, limits: JointLimits) -> dict[str, float]:
        """The Trials JSON joint figures: measured, commanded, and measured over free motion."""
        return {**self.joint_meter.ratios(limits), **self.command_meter.ratios(limits, "max_commanded_joint"),
                **self.joint_meter.free_ratios(limits)}

    def result(self) -> TrialResult:
        j = self.judge
        return TrialResult(
            key=self.key, trial_seed=self.key.trial_seed, outcome=j.outcome, failures=list(j.failures),
            time_to_handover_s=j.success_time if j.outcome == "success" else None,
            grasp_attempts=self.attempts,
            min_hand_distance_m=float(max(self.min_hand_distance, 0.0)) if np.isfinite(self.min_hand_distance) else 1.0,
            max_ee_speed_mps=self.max_ee_speed, protective_stops=self.protective_stops, sim_time_s=self.world.time,
            grip=self.world.grip.label,
            events=self.timeline(), close_reasons=list(self.close_reasons),
            final_close_grasp_error_m=self.final_close_grasp_error_m,
            **(self._joint_figures(self.rated_limits) if self.rated_limits is not None else {}),
        )

    def run(self, before_step: Callable[[HandoverWorld], None] | None = None) -> TrialResult:
        """Run to the end; ``before_step`` sees the world before every policy step (video)."""
        try:
            while True:
                if before_step is not None:
                    before_step(self.world)
                if not self.step():
                    break
            return self.result()
        finally:
            self.close()
