"""The PyBullet handover world: table, Panda, the held object and the human-hand proxy.

World frame = robot base (x toward the person, y to the robot's left, z up); the table top
is the z = 0 plane in front of the robot. Until release, the object follows the person's
hand through the person's hold: a compliant wrench of limited strength (sim_handover/hold.py);
the hand itself is a static body moved kinematically. After release the hold loosens to
nothing, the object is a free dynamic body and the hand pulls back toward the person.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pybullet as pb
import pybullet_data
from pybullet_utils.bullet_client import BulletClient

from core.camera import Label
from core.interface import JointLimits
from core.panda import ARM_JOINTS, FINGER_JOINTS, FINGER_OPEN_M, HAND_LINK, HOME_JOINTS
from core.transforms import invert, make_pose, transform_points
from sim_handover.camera import LabelledMesh
from sim_handover.follower import JointFollower
from sim_handover.hand import Grip, HoldPose, R_world_hand, hand_parts_for
from sim_handover.hold import BodyState, HoldGains, HoldTarget, hold_wrench
from sim_handover.kinematics import PANDA_URDF, PandaKinematics, pb_from_pose, pose_from_pb, quiet_stdout
from sim_handover.motions import Motion
from sim_handover.objects import MAX_PARTS, ObjectModel
from sim_handover.panda_dynamics import identified_panda_urdf
from sim_handover.shapes import Part, TriMesh, body_mesh

FINGER_LINKS = (9, 10)
GRAVITY = (0.0, 0.0, -9.81)
ARM_FORCES = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
# fingers still this long after a close command have not started yet, not stalled
FINGER_START_S = 0.05
# Release region in each finger's frame (HandoverSim): x +-11 mm, y +-9 mm, z 0..55 mm
RELEASE_REGION_MIN = np.array([-0.011, -0.009, 0.0])
RELEASE_REGION_MAX = np.array([0.011, 0.009, 0.055])


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    physics_hz: int = 240
    gui: bool = False
    home_joints: tuple[float, ...] = HOME_JOINTS  # core/panda.py
    # position-error gain of the joint controller, which also gets the reference velocity: at
    # 0.6 a wrist joint lagging a few mrad was pulled back so hard that its measured
    # acceleration overshot the Panda's limit for a step (1.2-2.5x; planned 0.45x)
    arm_position_gain: float = 0.15
    # the arm's identified link inertias and its motors' rotor inertia
    # (sim_handover/panda_dynamics.py) instead of pybullet_data's placeholders (0.1 kg m^2 on
    # every link), under which the 12 N m wrist joints cannot follow a lawful trajectory
    identified_inertials: bool = True
    # collision reflex (as the Panda's): a joint this far behind its reference means a contact
    # resists the arm; it re-plans from where it is and brakes to rest (0: off)
    reflex_tracking_error_rad: float = 0.1
    gripper_force_n: float = 60.0  # per finger; the Panda gripper holds 70 N continuously
    # Closing is the Panda gripper's grasp: the fingers move in pushing with at most
    # gripper_contact_force_n, and the grip builds to gripper_force_n over gripper_force_ramp_s
    # once both fingers touch the object or the fingers stall (one finger on an off-centre
    # object, the other closed past it). A finger meeting the held object alone at full force
    # pushes the wrist to about twice its rated acceleration. Equal to gripper_force_n: the
    # fingers close at full force from the start.
    gripper_contact_force_n: float = 10.0
    gripper_force_ramp_s: float = 0.1
    finger_stall_mps: float = 0.005  # the two fingers' speeds together
    finger_friction: float = 1.5
    grip_force_n: float = 40.0  # the person's hold on the object: the most force it puts up
    # The hold is a spring and a damper about the person's path (sim_handover/hold.py; the gains
    # are a modelling choice, not fitted to people); it gives way to the fingers instead of
    # answering their first touch with the whole grip_force_n.
    hold_stiffness_n_per_m: float = 500.0
    hold_damping_ns_per_m: float = 10.0
    hold_rotational_stiffness_nm_per_rad: float = 2.0
    hold_rotational_damping_nms_per_rad: float = 0.05
    hold_torque_nm: float = 5.0  # HandoverSim's per-axis torque on its held objects
    table_size_m: tuple[float, float, float] = (0.9, 1.4, 0.05)
    table_centre_x_m: float = 0.6
    release_hold_s: float = 0.1
    # the person opens the hand over this time once the release rule fires (the hold's force
    # ramps to zero), then withdraws: a hold dropped in one physics step jolted the wrist
    # holding the object to 2-4x its rated acceleration
    hand_opening_s: float = 0.2
    hand_retract_speed_mps: float = 0.25
    # a moving person slows to a stop over this long once the robot touches the object, as
    # people do within a few tenths of a second (0: the person keeps moving)
    giver_yield_s: float = 0.3

    def __post_init__(self):
        if self.hand_opening_s < 0:
            raise ValueError(f"hand_opening_s must be at least 0, got {self.hand_opening_s}")
        if not 0 < self.gripper_contact_force_n <= self.gripper_force_n:
            raise ValueError(f"gripper_contact_force_n must be in (0, gripper_force_n = {self.gripper_force_n}], "
                             f"got {self.gripper_contact_force_n}")
        if self.gripper_force_ramp_s < 0:
            raise ValueError(f"gripper_force_ramp_s must be at least 0, got {self.gripper_force_ramp_s}")
        for name in ("giver_yield_s", "hold_stiffness_n_per_m", "hold_damping_ns_per_m", "hold_rotational_stiffness_nm_per_rad",
                     "hold_rotational_damping_nms_per_rad", "hold_torque_nm", "grip_force_n"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be at least 0, got {getattr(self, name)}")
        if self.physics_hz < 240:
            raise ValueError(f"physics_hz of at least 240 (contacts need it), got {self.physics_hz}")


def hold_gains(config: WorldConfig) -> HoldGains:
    """The compliant hold's full gains, its strength grip_force_n."""
    return HoldGains(config.hold_stiffness_n_per_m, config.hold_damping_ns_per_m,
                     config.hold_rotational_stiffness_nm_per_rad, config.hold_rotational_damping_nms_per_rad,
                     config.grip_force_n, config.hold_torque_nm)


@dataclasses.dataclass
class ContactState:
    """Everything the release rule and the outcome judge read, from contacts and poses only."""

    time: float
    released: bool
    finger_contacts: tuple[bool, bool]  # each finger touches the object (anywhere)
    finger_region_contacts: tuple[bool, bool]  # ... inside the region between the fingers
    robot_pushes_object: bool  # a robot link other than the finger pads touches the object
    robot_hand_contact: bool  # any robot link touches the human hand
    robot_contact: bool  # any robot link touches anything (the object, the hand, the table)
    object_table_contact: bool
    object_position: np.ndarray
    ee_position: np.ndarray


@functools.lru_cache(maxsize=None)
def _obj_mesh(path: str) -> TriMesh:
    vertices, faces = [], []
    for line in open(path):
        if line.startswith("v "):
            vertices.append([float(v) for v in line.split()[1:4]])
        elif line.startswith("f "):
            idx = [int(tok.split("/")[0]) - 1 for tok in line.split()[1:]]
            faces += [[idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1)]
    return TriMesh(np.array(vertices), np.array(faces, dtype=np.int64))


class HandoverWorld:
    def __init__(self, config: WorldConfig, obj: ObjectModel, grip: Grip, hold: HoldPose, motion: Motion):
        self.config, self.obj, self.grip, self.motion = config, obj, grip, motion
        self.dt = 1.0 / config.physics_hz
        self.time = 0.0
        with quiet_stdout():
            self.p = BulletClient(pb.GUI if config.gui else pb.DIRECT)
        self._client_id = self.p._client
        self._arm_gains = [config.arm_position_gain] * len(ARM_JOINTS)
        p = self.p
        p.setAdditionalSearchPath(pybullet_data.getDataPath())
        p.setPhysicsEngineParameter(fixedTimeStep=self.dt, numSolverIterations=50, deterministicOverlappingPairs=1)
        p.setGravity(*GRAVITY)

        size = np.asarray(config.table_size_m)
        self.table_parts = [Part("box", tuple(size), make_pose((config.table_centre_x_m, 0, -size[2] / 2)))]
        self.table = self._create_body(self.table_parts, mass=0.0, rgba=(0.55, 0.45, 0.35, 1))
        self.kinematics = PandaKinematics(config.home_joints)
        urdf = identified_panda_urdf() if config.identified_inertials else PANDA_URDF
        self.robot = p.loadURDF(urdf, [0, 0, 0], useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE)
        for link in FINGER_LINKS:
            p.changeDynamics(self.robot, link, lateralFriction=config.finger_friction,
                             spinningFriction=0.01, frictionAnchor=True)
        self.reset_arm(np.asarray(config.home_joints))
        self.set_gripper(closed=False, instant=True)

        # held object and the hand holding it
        self.T_obj_hand = grip.T_obj_hand(obj.extents)
        R_hand = R_world_hand(hold)
        self.R_world_obj_start = R_hand @ self.T_obj_hand[:3, :3].T
        self.R_world_obj = self.R_world_obj_start  # where the person holds it turned now
        # the person's own time along their path: the trial's until the robot touches the
        # object, then slowing to a stop over giver_yield_s
        self.giver_time = 0.0
        self.touched_at: float | None = None
        self.giver_still_at: float | None = None  # when a yielding person came to rest
        self.object = self._create_body(list(obj.parts), mass=obj.mass_kg, rgba=(0.2, 0.5, 0.9, 1),
                                        friction=obj.friction)
        self.hand_parts = hand_parts_for(obj, grip)
        self.hand = self._create_body(self.hand_parts, mass=0.0, rgba=(0.9, 0.75, 0.6, 1))
        p.setCollisionFilterPair(self.object, self.hand, -1, -1, 0)
        T_obj = self.T_world_obj_held(0.0)
        pos, orn = pb_from_pose(T_obj)
        p.resetBasePositionAndOrientation(self.object, pos, orn)
        dynamics = p.getDynamicsInfo(self.object, -1)
        R_com_inertia = pose_from_pb((0.0, 0.0, 0.0), dynamics[4])[:3, :3]
        self._inertia_com = R_com_inertia @ np.diag(dynamics[2]) @ R_com_inertia.T  # in the object's frame
        self._hold_gains = hold_gains(config)
        # the person's path at the last two steps (the compliant hold's feedforward)
        self._path = (self.motion.position(-self.dt), self.motion.position(0.0))
        self.hold_strength_n: float | None = config.grip_force_n  # the most force the hold puts up; None: let go
        self._place_hand(T_obj @ self.T_obj_hand)
        T_world_hand = T_obj @ self.T_obj_hand
        self._hand_orn_xyzw = pb_from_pose(T_world_hand)[1]
        self._hand_offset_world = T_world_hand[:3, 3] - T_obj[:3, 3]
        self.released = False
        self.release_time: float | None = None
        self._release_timer = 0.0
        self.T_world_hand_at_release: np.ndarray | None = None
        self._arm_from = self.joint_positions()
        self._arm_to = self._arm_from.copy()
        self._arm_t0, self._arm_t1 = 0.0, 0.0
        self.follower = JointFollower(self._arm_from, self.dt)
        self.reference_q = self._arm_from.copy()  # what the joint controller tracks now
        self.reflexes = 0  # collision reflexes so far

    # --- bodies ---------------------------------------------------------------------------

    def _create_body(self, parts: list[Part], mass: float, rgba, friction: float = 0.8) -> int:
        p = self.p
        col_ids, vis_ids = [], []
        for part in parts:
            pos, orn = pb_from_pose(part.pose)
            if part.kind == "box":
                kw = dict(shapeType=pb.GEOM_BOX, halfExtents=[s / 2 for s in part.size])
                vkw = kw
            elif part.kind == "cylinder":
                kw = dict(shapeType=pb.GEOM_CYLINDER, radius=part.size[0], height=part.size[1])
                vkw = dict(shapeType=pb.GEOM_CYLINDER, radius=part.size[0], length=part.size[1])
            elif part.kind == "sphere":
                kw = dict(shapeType=pb.GEOM_SPHERE, radius=part.size[0])
                vkw = kw
            else:
                mesh = part.mesh().transformed(invert(part.pose))
                kw = dict(shapeType=pb.GEOM_MESH, vertices=mesh.vertices.tolist())
                vkw = dict(shapeType=pb.GEOM_MESH, vertices=mesh.vertices.tolist(),
                           indices=mesh.triangles.reshape(-1).tolist())
            col_ids.append((kw, pos, orn))
            vis_ids.append((vkw, pos, orn))
        if len(parts) == 1:
            kw, pos, orn = col_ids[0]
            col = p.createCollisionShape(collisionFramePosition=pos, collisionFrameOrientation=orn, **kw)
            vkw, _, _ = vis_ids[0]
            vis = p.createVisualShape(rgbaColor=rgba, visualFramePosition=pos, visualFrameOrientation=orn, **vkw) \
                if self.config.gui else -1
        else:
            if any(part.kind == "hull" for part in parts):
                raise ValueError("a body with several parts must use primitives only")
            if len(parts) > MAX_PARTS:
                # PyBullet silently drops the children past this many
                raise ValueError(f"a body may have at most {MAX_PARTS} parts, got {len(parts)}")
            col = p.createCollisionShapeArray(
                shapeTypes=[k["shapeType"] for k, _, _ in col_ids],
                halfExtents=[k.get("halfExtents", [0, 0, 0]) for k, _, _ in col_ids],
                radii=[k.get("radius", 0.0) for k, _, _ in col_ids],
                lengths=[k.get("height", 0.0) for k, _, _ in col_ids],
                collisionFramePositions=[pos for _, pos, _ in col_ids],
                collisionFrameOrientations=[orn for _, _, orn in col_ids],
            )
            vis = p.createVisualShapeArray(
                shapeTypes=[k["shapeType"] for k, _, _ in col_ids],
                halfExtents=[k.get("halfExtents", [0, 0, 0]) for k, _, _ in col_ids],
                radii=[k.get("radius", 0.0) for k, _, _ in col_ids],
                lengths=[k.get("height", 0.0) for k, _, _ in col_ids],
                rgbaColors=[rgba] * len(parts),
                visualFramePositions=[pos for _, pos, _ in col_ids],
                visualFrameOrientations=[orn for _, _, orn in col_ids],
            ) if self.config.gui else -1
        body = p.createMultiBody(baseMass=mass, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis)
        p.changeDynamics(body, -1, lateralFriction=friction, spinningFriction=0.002, rollingFriction=0.0001)
        return body

    def _place_hand(self, T_world_hand: np.ndarray) -> None:
        pos, orn = pb_from_pose(T_world_hand)
        self.p.resetBasePositionAndOrientation(self.hand, pos, orn)

    # --- poses ----------------------------------------------------------------------------

    def T_world_obj_held(self, t: float) -> np.ndarray:
        """Where the person's hand keeps the object at time t of their path (before release)."""
        return make_pose(self.motion.position(t), self.motion.rotation(t) @ self.R_world_obj_start)

    def path_velocity(self, horizon_s: float) -> np.ndarray | None:
        """The person's mean velocity along their path over the next ``horizon_s`` at their
        pace now (m/s, world frame); None once they let go."""
        if self.released:
            return None
        ahead = self.giver_time + horizon_s * self._giver_pace(self.time)
        return (self.motion.position(ahead) - self.motion.position(self.giver_time)) / horizon_s

    def T_world_obj(self) -> np.ndarray:
        return pose_from_pb(*self.p.getBasePositionAndOrientation(self.object))

    def T_world_hand(self) -> np.ndarray:
        return pose_from_pb(*self.p.getBasePositionAndOrientation(self.hand))

    def T_world_ee(self) -> np.ndarray:
        state = self.p.getLinkState(self.robot, HAND_LINK, computeForwardKinematics=True)
        return pose_from_pb(state[4], state[5])

    def joint_positions(self) -> np.ndarray:
        return np.array([s[0] for s in self.p.getJointStates(self.robot, ARM_JOINTS)])

    def joint_velocities(self) -> np.ndarray:
        return np.array([s[1] for s in pb.getJointStates(self.robot, ARM_JOINTS, physicsClientId=self._client_id)])

    def finger_width(self) -> float:
        return float(sum(s[0] for s in self.p.getJointStates(self.robot, FINGER_JOINTS)))

    def finger_speed(self) -> float:
        return float(sum(abs(s[1]) for s in self.p.getJointStates(self.robot, FINGER_JOINTS)))

    # --- robot control --------------------------------------------------------------------

    def reset_arm(self, q: np.ndarray) -> None:
        for j, qj in zip(ARM_JOINTS, q):
            self.p.resetJointState(self.robot, j, float(qj))
        self.p.setJointMotorControlArray(self.robot, ARM_JOINTS, pb.POSITION_CONTROL, targetPositions=list(q),
                                         forces=ARM_FORCES)
        self._arm_from = np.asarray(q, dtype=float).copy()
        self._arm_to = self._arm_from.copy()

    def solve_ik(self, T_world_ee: np.ndarray, iterations: int = 8, other_seeds: bool = True) -> tuple[np.ndarray, float, float]:
        """Joint positions reaching the hand pose from the arm's current posture, with the
        residual position (m) and orientation (rad) errors (see ``PandaKinematics.solve_ik``)."""
        return self.kinematics.solve_ik(T_world_ee, self.joint_positions(), iterations, other_seeds)

    def command_joints(self, q_target: np.ndarray, duration_s: float) -> None:
        """Move to q_target by linear interpolation over duration_s (smooth, rate-limited)."""
        self.follower.reset(self.reference_q)
        self._arm_from = self.joint_positions()
        self._arm_to = np.asarray(q_target, dtype=float)
        self._arm_t0, self._arm_t1 = self.time, self.time + max(duration_s, self.dt)

    def follow_joints(self, q_target: np.ndarray | None, duration_s: float, limits: JointLimits,
                      speed_scale: float = 1.0, acceleration_scale: float = 1.0, jerk_scale: float = 1.0) -> None:
        """Follow a jerk-limited trajectory to ``q_target`` (sim_handover/follower.py), re-planned
        from the trajectory's state, within the scaled limits; ``None`` brakes to rest."""
        if not self.follower.moving:
            self.follower.reset(self.reference_q)  # continue from what the controller tracks now
        self._arm_t1 = self._arm_t0  # no linear interpolation runs beside it
        if q_target is None:
            self.follower.halt(limits, acceleration_scale, jerk_scale)
        else:
            self.follower.move_to(q_target, duration_s, limits, speed_scale, acceleration_scale, jerk_scale)

    def command_ee_pose(self, T_world_ee: np.ndarray, duration_s: float) -> float:
        """IK to the target hand pose and move there over duration_s; returns the IK error."""
        q, error, _ = self.solve_ik(T_world_ee)
        self.command_joints(q, duration_s)
        return error

    def set_gripper(self, closed: bool, instant: bool = False) -> None:
        target = 0.0 if closed else FINGER_OPEN_M
        if instant:
            for j in FINGER_JOINTS:
                self.p.resetJointState(self.robot, j, target)
        self.gripper_closed = closed
        self._closed_at = self.time
        self._grip_building_since: float | None = None  # when the grip began to build, closing
        self._drive_fingers(self.config.gripper_contact_force_n if closed else self.config.gripper_force_n)

    def _drive_fingers(self, force_n: float) -> None:
        self._finger_force_n = force_n
        target = 0.0 if self.gripper_closed else FINGER_OPEN_M
        pb.setJointMotorControlArray(self.robot, FINGER_JOINTS, pb.POSITION_CONTROL,
                                     targetPositions=[target, target], forces=[force_n] * 2,
                                     targetVelocities=[0.0, 0.0], positionGains=[0.02, 0.02],
                                     physicsClientId=self._client_id)

    def _grip_force(self, t: float) -> float:
        """The closing fingers' force at time ``t`` once the grip builds."""
        c = self.config
        built = min((t - self._grip_building_since) / c.gripper_force_ramp_s, 1.0) if c.gripper_force_ramp_s > 0 else 1.0
        return c.gripper_contact_force_n + built * (c.gripper_force_n - c.gripper_contact_force_n)

    def _grip_may_build(self, contacts: ContactState) -> bool:
        """Both fingers touch the object, or the fingers have stalled (the first steps after the
        close command start them from rest)."""
        if all(contacts.finger_contacts):
            return True
        return (self.time - self._closed_at >= FINGER_START_S - 1e-9
                and self.finger_speed() < self.config.finger_stall_mps)

    # --- the person's hold -----------------------------------------------------------------

    def _hold(self, position: np.ndarray, moving: bool, strength: float) -> None:
        """Hold the object at ``position`` over the next step with ``strength`` of the full
        hold (0: the hand has let go); ``moving``: the person's path goes on to there."""
        cid = self._client_id
        if not strength > 0:
            self.hold_strength_n = None
            return
        self.hold_strength_n = self.config.grip_force_n * strength
        before, now = self._path
        if moving:
            velocity = (position - now) / self.dt
            acceleration = (position - 2 * now + before) / self.dt**2
        else:
            velocity = acceleration = np.zeros(3)
        com, orn = pb.getBasePositionAndOrientation(self.object, physicsClientId=cid)
        linear, angular = pb.getBaseVelocity(self.object, physicsClientId=cid)
        R = pose_from_pb(com, orn)[:3, :3]
        gains = self._hold_gains if strength == 1.0 else self._hold_gains.scaled(strength)
        force, torque = hold_wrench(
            BodyState(np.asarray(com), np.asarray(linear), R, np.asarray(angular)),
            HoldTarget(position, velocity, acceleration, self.R_world_obj),
            gains, self.obj.mass_kg, R @ self._inertia_com @ R.T, GRAVITY, self.dt)
        pb.applyExternalForce(self.object, -1, force.tolist(), com, pb.WORLD_FRAME, physicsClientId=cid)
        pb.applyExternalTorque(self.object, -1, torque.tolist(), pb.WORLD_FRAME, physicsClientId=cid)
        if moving:
            self._path = (self._path[1], position)

    # --- stepping -------------------------------------------------------------------------

    def step(self) -> ContactState:
        """One physics step: move the person's hand, the arm's interpolated target, then
        simulate and read contacts. Applies the release rule."""
        cid = self._client_id
        t_next = self.time + self.dt
        if not self.released:
            self.giver_time += self.dt * self._giver_pace(t_next)
            position = self.motion.position(self.giver_time)
            if self.motion.rotates:
                self.R_world_obj = self.motion.rotation(self.giver_time) @ self.R_world_obj_start
                T_world_hand = make_pose(position, self.R_world_obj) @ self.T_obj_hand
                self._hand_orn_xyzw = pb_from_pose(T_world_hand)[1]
                self._hand_offset_world = T_world_hand[:3, 3] - position
            self._hold(position, moving=True, strength=1.0)
            pb.resetBasePositionAndOrientation(self.hand, position + self._hand_offset_world, self._hand_orn_xyzw,
                                               physicsClientId=cid)
        else:
            opening = t_next - self.release_time
            if self.hold_strength_n is not None:
                # the hand stays where it let go
                self._hold(self._path[1], moving=False, strength=max(1 - opening / self.config.hand_opening_s, 0.0)
                           if self.config.hand_opening_s > 0 else 0.0)
            retract = self.T_world_hand_at_release.copy()
            back = self.config.hand_retract_speed_mps * min(max(opening - self.config.hand_opening_s, 0.0), 1.0)
            retract[:3, 3] += retract[:3, 0] * back
            self._place_hand(retract)
        if self.follower.moving:
            q, dq, _ = self.follower.step()
            self.reference_q = q
            pb.setJointMotorControlArray(self.robot, ARM_JOINTS, pb.POSITION_CONTROL, targetPositions=q.tolist(),
                                         targetVelocities=dq.tolist(), forces=ARM_FORCES,
                                         positionGains=self._arm_gains, physicsClientId=cid)
        elif self._arm_t1 > self._arm_t0:
            span = self._arm_t1 - self._arm_t0
            s = min(max((t_next - self._arm_t0) / span, 0.0), 1.0)
            q = self._arm_from + s * (self._arm_to - self._arm_from)
            dq = (self._arm_to - self._arm_from) / span if s < 1.0 else np.zeros(len(ARM_JOINTS))
            self.reference_q = q
            pb.setJointMotorControlArray(self.robot, ARM_JOINTS, pb.POSITION_CONTROL, targetPositions=q.tolist(),
                                         targetVelocities=dq.tolist(), forces=ARM_FORCES,
                                         positionGains=self._arm_gains, physicsClientId=cid)
        if self.gripper_closed and self._grip_building_since is not None:
            force = self._grip_force(t_next)
            if force != self._finger_force_n:  # only while the grip builds, not every step after
                self._drive_fingers(force)
        pb.stepSimulation(physicsClientId=cid)
        self.time = t_next
        if self.follower.moving and not self.follower.reflexing and self.config.reflex_tracking_error_rad > 0:
            q = self.joint_positions()
            if np.abs(q - self.reference_q).max() > self.config.reflex_tracking_error_rad:
                self.follower.reflex(q)
                self.reflexes += 1
        contacts = self.contact_state()
        if self.touched_at is None and (any(contacts.finger_contacts) or contacts.robot_pushes_object):
            self.touched_at = self.time
        if self.gripper_closed and self._grip_building_since is None and self._grip_may_build(contacts):
            self._grip_building_since = self.time
        self._apply_release_rule(contacts)
        return contacts

    def _giver_pace(self, t: float) -> float:
        """How fast the person moves along their path at time t: 1 until the robot touches the
        object, then a half-cosine down to 0 over giver_yield_s (no jolt at either end)."""
        yield_s = self.config.giver_yield_s
        if self.touched_at is None or yield_s <= 0:
            return 1.0
        s = (t - self.touched_at) / yield_s
        if s < 1.0:
            return 0.5 * (1.0 + np.cos(np.pi * s))
        if self.giver_still_at is None:
            self.giver_still_at = self.touched_at + yield_s
        return 0.0

    def _apply_release_rule(self, c: ContactState) -> None:
        if self.released:
            return
        # HandoverSim's rule: both fingers inside the region between them, or another robot
        # part pushing the object, held for release_hold_s (its code times the push too)
        if all(c.finger_region_contacts) or c.robot_pushes_object:
            self._release_timer += self.dt
            if self._release_timer >= self.config.release_hold_s - 1e-9:
                self._release()
        else:
            self._release_timer = 0.0

    def _release(self) -> None:
        self.released = True
        self.release_time = self.time
        self.T_world_hand_at_release = self.T_world_hand()

    def contact_state(self) -> ContactState:
        # called every physics step: the raw module with the client id, no wrapper lookups
        cid = self._client_id
        robot_obj = pb.getContactPoints(self.robot, self.object, physicsClientId=cid)
        finger_any, finger_region = [False, False], [False, False]
        for i, link in enumerate(FINGER_LINKS):
            on_finger = [c[5] for c in robot_obj if c[3] == link]
            if on_finger:
                finger_any[i] = True
                state = pb.getLinkState(self.robot, link, computeForwardKinematics=True, physicsClientId=cid)
                local = transform_points(invert(pose_from_pb(state[4], state[5])), np.array(on_finger))
                finger_region[i] = bool(np.all((local >= RELEASE_REGION_MIN) & (local <= RELEASE_REGION_MAX), axis=1).any())
        robot_hand = len(pb.getContactPoints(self.robot, self.hand, physicsClientId=cid)) > 0
        robot_table = len(pb.getContactPoints(self.robot, self.table, physicsClientId=cid)) > 0
        return ContactState(
            time=self.time,
            released=self.released,
            finger_contacts=(finger_any[0], finger_any[1]),
            finger_region_contacts=(finger_region[0], finger_region[1]),
            robot_pushes_object=any(c[3] not in FINGER_LINKS for c in robot_obj),
            robot_hand_contact=robot_hand,
            robot_contact=bool(robot_obj) or robot_hand or robot_table,
            object_table_contact=len(pb.getContactPoints(self.object, self.table, physicsClientId=cid)) > 0,
            object_position=np.array(pb.getBasePositionAndOrientation(self.object, physicsClientId=cid)[0]),
            ee_position=np.array(pb.getLinkState(self.robot, HAND_LINK, computeForwardKinematics=True,
                                                 physicsClientId=cid)[4]),
        )

    # --- rendering ------------------------------------------------------------------------

    @functools.cached_property
    def _robot_link_meshes(self) -> list[tuple[int, TriMesh, np.ndarray]]:
        """(link, mesh in the link's inertial frame) for every robot collision mesh."""
        out = []
        for link in range(-1, self.p.getNumJoints(self.robot)):
            for shape in self.p.getCollisionShapeData(self.robot, link):
                filename = shape[4].decode() if isinstance(shape[4], bytes) else shape[4]
                if not filename:
                    continue
                T_local = pose_from_pb(shape[5], shape[6])
                out.append((link, _obj_mesh(filename), T_local))
        return out

    @functools.cached_property
    def _static_meshes(self) -> dict[str, TriMesh]:
        return {"object": self.obj.mesh, "hand": body_mesh(self.hand_parts), "table": body_mesh(self.table_parts)}

    def scene_bodies(self) -> list[tuple[str, TriMesh, np.ndarray, Label]]:
        """(name, mesh in its own frame, T_world_mesh, label) for every rendered body; the
        meshes never change within a trial, only the poses (live views update just those)."""
        p = self.p
        links = sorted({link for link, _, _ in self._robot_link_meshes if link >= 0})
        # one call for all links: per-call overhead dominates at 15-30 frames per second
        states = dict(zip(links, p.getLinkStates(self.robot, links, computeForwardKinematics=True)))
        base = pose_from_pb(*p.getBasePositionAndOrientation(self.robot))
        bodies = []
        for link, mesh, T_local in self._robot_link_meshes:
            T_link = base if link == -1 else pose_from_pb(states[link][0], states[link][1])
            bodies.append((f"robot/link{link + 1}", mesh, T_link @ T_local, Label.ROBOT))
        bodies.append(("object", self._static_meshes["object"], self.T_world_obj(), Label.OBJECT))
        bodies.append(("hand", self._static_meshes["hand"], self.T_world_hand(), Label.HAND))
        bodies.append(("table", self._static_meshes["table"], np.eye(4), Label.BACKGROUND))
        return bodies

    def scene_meshes(self) -> list[LabelledMesh]:
        """World-frame triangle meshes of every body, labelled for the camera."""
        return [
            LabelledMesh(transform_points(T, mesh.vertices).astype(np.float32), mesh.triangles.astype(np.uint32), int(label))
            for _, mesh, T, label in self.scene_bodies()
        ]

    def close(self) -> None:
        if self.p is not None:
            self.p.disconnect()
            self.p = None
            self.kinematics.close()
