"""The simulated Panda's identified inertials (sim_handover/panda_dynamics.py): what the URDF
copy holds, what PyBullet loads from it, and that the arm then follows a lawful trajectory."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pybullet as pb
import pybullet_data
import pytest

from safety.robot_model import PANDA_JOINT_LIMITS
from safety.trajectory import DEFAULT_PROFILE
from sim_handover.joint_meter import JointMeter
from sim_handover.kinematics import PANDA_URDF
from sim_handover.panda_dynamics import (
    ARM_LINKS,
    IDENTIFIED_INERTIALS,
    ROTOR_ARMATURE_KG_M2,
    identified_panda_urdf,
    identified_urdf_text,
)
from sim_handover.trial.runner import TrialConfig, TrialKey, build_world

SOURCE = Path(pybullet_data.getDataPath()) / PANDA_URDF


def test_the_copy_loads_with_the_identified_masses_and_inertias_and_the_rotor_discs():
    client = pb.connect(pb.DIRECT)
    try:
        robot = pb.loadURDF(identified_panda_urdf(), useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE,
                            physicsClientId=client)
        links = {pb.getJointInfo(robot, j, physicsClientId=client)[12].decode(): j
                 for j in range(pb.getNumJoints(robot, physicsClientId=client))}
        for name, (mass, com, (xx, yy, zz, *_)) in IDENTIFIED_INERTIALS.items():
            if name not in links:  # the base link
                continue
            info = pb.getDynamicsInfo(robot, links[name], physicsClientId=client)
            assert info[0] == pytest.approx(mass)
            # PyBullet diagonalises the tensor: its principal moments keep the trace (and it
            # would zero a tensor that breaks the triangle inequality); the arm links carry
            # their rotor disc, the armature about z and half of it about x and y
            rotor = 2 * ROTOR_ARMATURE_KG_M2 if name in ARM_LINKS else 0.0
            assert sum(info[2]) == pytest.approx(xx + yy + zz + rotor, rel=1e-4)
            np.testing.assert_allclose(info[3], com, atol=1e-6)
        # the geometry is pybullet_data's: the same collision meshes, found by absolute path
        for j in links.values():
            for shape in pb.getCollisionShapeData(robot, j, physicsClientId=client):
                if shape[4]:
                    assert Path(shape[4].decode()).is_file()
    finally:
        pb.disconnect(client)


def test_a_model_without_the_expected_links_is_refused(tmp_path):
    other = tmp_path / "other.urdf"
    other.write_text(SOURCE.read_text().replace('name="panda_link5"', 'name="some_link"'))
    with pytest.raises(ValueError, match=r"other.urdf: no links \['panda_link5'\]"):
        identified_urdf_text(other)


def _wrist_swings(identified: bool) -> dict[str, float]:
    """Measured joint figures (fractions of the rated limits) over six wrist swings planned
    within the HRI profile, the arm free of contacts."""
    config = TrialConfig()
    config = dataclasses.replace(config, world=dataclasses.replace(config.world, identified_inertials=identified))
    world, _ = build_world(TrialKey("medicine_box", "middle", 0, 0), config)
    try:
        meter = JointMeter(world.dt)
        home = world.joint_positions()
        for k in range(6):
            swing = np.array([0, 0, 0, 0, 0.4, -0.3, 0.5]) * (1 if k % 2 == 0 else -1)
            world.follow_joints(home + swing, 0.15, PANDA_JOINT_LIMITS, DEFAULT_PROFILE.velocity_fraction,
                                DEFAULT_PROFILE.acceleration_fraction, DEFAULT_PROFILE.jerk_fraction)
            for _ in range(int(0.6 / world.dt)):
                contacts = world.step()
                assert not (contacts.robot_hand_contact or contacts.robot_pushes_object or any(contacts.finger_contacts))
                meter.update(world.joint_velocities())
        return meter.ratios(PANDA_JOINT_LIMITS)
    finally:
        world.close()


def test_the_wrist_follows_a_lawful_trajectory_within_the_limits():
    """With pybullet_data's 0.1 kg m^2 on every link the 12 N m wrist motors saturate and the
    measured joints overshoot the limits the plan kept (velocity 1.1x, acceleration 1.1x when
    this test was written); with the identified inertials they stay within them."""
    placeholders = _wrist_swings(identified=False)
    assert placeholders["max_joint_acceleration_ratio"] > 1.0
    identified = _wrist_swings(identified=True)
    assert max(identified.values()) <= 1.0, identified
