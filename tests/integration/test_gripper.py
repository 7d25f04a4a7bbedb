"""The simulated gripper's grasp (sim_handover/world.py): the fingers move in with a light push
until both touch the object (or stall), then the grip builds to full force over a ramp."""

from __future__ import annotations

import dataclasses

import pybullet as pb
import pytest

from core.transforms import make_pose
from sim_handover.trial.runner import TrialConfig, TrialKey, build_world, grasp_set
from sim_handover.world import FINGER_JOINTS, WorldConfig

KEY = TrialKey("medicine_box", "middle", 0, 0)  # a still hand: the grasp below stays put
OFF_CENTRE_M = 0.012  # the hand this far to one side: one finger meets the box first
# a stiff hold keeps the box where the first finger meets it, so the finger meets resistance at
# once and the forces measured are the gripper's own (the default hold gives way to a push)
GRIPPER_WORLD = WorldConfig(hold_stiffness_n_per_m=50_000.0, hold_rotational_stiffness_nm_per_rad=200.0)


def _close(world_config: WorldConfig, off_centre_m: float, approach: bool = True, seconds: float = 0.6):
    """Bring the hand to a top grasp of the held box, ``off_centre_m`` along the fingers' axis
    (or leave it at home, ``approach`` False), close, and record each physics step: the fingers'
    contacts with the box, their motors' applied forces, and when the grip began to build."""
    config = dataclasses.replace(TrialConfig(), world=world_config)
    world, _ = build_world(KEY, config)
    try:
        if approach:
            grasps = [world.T_world_obj() @ g for g in grasp_set(world.obj, world.grip, config.grasps)]
            top = max(grasps, key=lambda T: -T[2, 2])  # approaching most nearly straight down
            for pose, duration in ((top @ make_pose((0, 0, -0.08)), 2.0), (top @ make_pose((0, off_centre_m, 0)), 1.0)):
                world.command_ee_pose(pose, duration)
                for _ in range(int((duration + 0.3) / world.dt)):
                    contacts = world.step()
            assert not any(contacts.finger_contacts), "the fingers touched the box before closing"
        world.set_gripper(closed=True)
        steps = []
        for _ in range(int(seconds / world.dt)):
            contacts = world.step()
            forces = [abs(s[3]) for s in pb.getJointStates(world.robot, FINGER_JOINTS, physicsClientId=world._client_id)]
            steps.append((world.time, contacts.finger_contacts, world._grip_building_since, forces))
        return steps, world.dt
    finally:
        world.close()


def test_one_finger_pushes_lightly_then_the_grip_builds_over_the_ramp():
    c = GRIPPER_WORLD
    steps, dt = _close(c, OFF_CENTRE_M)
    one_finger = [s for s in steps if sum(s[1]) == 1 and s[2] is None]
    assert len(one_finger) >= 10, "the off-centre hand should meet the box with one finger first"
    assert 0.9 * c.gripper_contact_force_n <= max(max(f) for *_, f in one_finger) <= c.gripper_contact_force_n + 1e-6
    both = [s for s in steps if all(s[1])]
    assert both, "the second finger never reached the box"
    started = both[0][2]
    assert started == pytest.approx(both[0][0])  # the grip builds from the step both fingers touch
    for t, _, since, forces in steps:
        if since is not None:  # never above the ramp
            assert max(forces) <= c.gripper_contact_force_n + (c.gripper_force_n - c.gripper_contact_force_n) * min(
                (t - since) / c.gripper_force_ramp_s + 1e-9, 1.0) + 1e-6
    full = [t for t, _, since, forces in steps if since is not None and max(forces) >= 0.99 * c.gripper_force_n]
    assert full and full[0] - started <= c.gripper_force_ramp_s + 3 * dt


def test_at_full_force_from_the_start_the_first_finger_pushes_hard():
    """Why the grip starts light: with no contact phase (gripper_contact_force_n =
    gripper_force_n) the first finger to meet the box pushes it, and so the wrist, with far more
    than the light push."""
    c = GRIPPER_WORLD
    steps, _ = _close(dataclasses.replace(c, gripper_contact_force_n=c.gripper_force_n), OFF_CENTRE_M)
    one_finger = [max(f) for _, touching, _, f in steps if sum(touching) == 1]
    assert one_finger and max(one_finger) > 1.2 * c.gripper_contact_force_n


def test_fingers_closing_on_nothing_build_the_grip_once_they_stall():
    c = GRIPPER_WORLD
    steps, dt = _close(c, 0.0, approach=False, seconds=1.5)
    assert not any(any(touching) for _, touching, _, _ in steps)
    moving = [max(f) for _, _, since, f in steps if since is None]
    started = [t for t, _, since, _ in steps if since is not None]
    assert started, "closed fingers never counted as stalled"
    assert started[0] - steps[0][0] > 10 * dt  # not at once: the fingers first ran to their closed stop
    assert max(moving) <= c.gripper_contact_force_n + 1e-6


@pytest.mark.parametrize("field, value", [("gripper_contact_force_n", 0.0), ("gripper_contact_force_n", 61.0),
                                          ("gripper_force_ramp_s", -0.1)])
def test_bad_gripper_settings_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        WorldConfig(**{field: value})
