"""Variety in the world: the ways people hold things (small objects in a fingertip pinch, flat
ones on the palm), a giver who yields once the robot's fingers touch, the camera's transport
faults, and objects no one can offer refused once before a batch."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.transforms import transform_points
from sim_handover.expert import ExpertPlanner
from sim_handover.grasps import away_from_hand
from sim_handover.hand import candidate_grips, hand_parts_for
from sim_handover.objects import _box, _centred, _cyl, household_object
from sim_handover.procedural import procedural_object
from sim_handover.shapes import body_mesh
from sim_handover.trial.batch import refused_objects
from sim_handover.trial.lockstep import LockstepSafety
from sim_handover.trial.runner import (
    NotOfferable,
    TrialConfig,
    TrialKey,
    TrialRunner,
    grasp_set,
    object_grasps,
    offerable_grips,
)

CONFIG = TrialConfig()


def small(name: str, part):
    return _centred(name, [part], 0.02, 0.8, "test")


@pytest.mark.parametrize("model", [small("cube", _box(0.045, 0.045, 0.045)), small("pen cap", _cyl(0.01, 0.05)),
                                   small("gum", _box(0.05, 0.02, 0.004))], ids=lambda m: m.name)
def test_a_small_object_is_held_in_a_fingertip_pinch_that_leaves_grasps(model):
    grips = offerable_grips(model, CONFIG)
    assert grips and all(g.kind == "pinch" for g in grips)


def test_a_cube_too_small_for_the_fingers_to_close_past_the_fingertips_is_refused():
    # whichever way the 22 mm pads close on a 3 cm cube, they sweep the fingertips pinching it
    with pytest.raises(NotOfferable, match="closing from its 8 cm opening"):
        offerable_grips(small("cube", _box(0.03, 0.03, 0.03)), CONFIG)


def test_a_grasp_whose_closing_fingers_would_catch_a_fingertip_is_dropped():
    grasp = np.eye(4)[None]  # the object frame is the gripper's; its pads meet at z = 0.094
    beside_the_object = np.array([[0.0, 0.02, 0.094]])  # between the open fingers, off the object
    beside_the_fingers = np.array([[0.03, 0.02, 0.094]])  # outside the slab they sweep
    assert len(away_from_hand(grasp, beside_the_object, 0.003, CONFIG.grasps)) == 0
    assert len(away_from_hand(grasp, beside_the_fingers, 0.003, CONFIG.grasps)) == 1


def test_a_flat_object_may_lie_on_the_palm_under_its_near_half():
    plate = household_object("plate")
    palm = [g for g in candidate_grips(plate.extents) if g.kind == "palm"]
    assert palm and set(palm) <= set(offerable_grips(plate, CONFIG))
    grip = palm[0]
    hand = transform_points(grip.T_obj_hand(plate.extents), body_mesh(hand_parts_for(plate, grip)).vertices)
    up, along = grip.pinch_axis, grip.held_axis
    assert hand[:, up].max() <= -plate.extents[up] / 2 + 1e-6  # all of the hand below the object
    under = hand[np.abs(hand[:, along] * grip.held_sign) <= plate.extents[along] / 2]
    assert (under[:, along] * grip.held_sign).min() >= -1e-6  # the far half is free


def test_mirror_image_grips_keep_grasp_sets_of_their_own(tmp_path, monkeypatch):
    monkeypatch.setattr("sim_handover.trial.runner.GRASP_CACHE_DIR", tmp_path)
    monkeypatch.setattr("sim_handover.trial.runner._IN_MEMORY", {})
    shape = procedural_object("proc-l_shape-2000001")  # both ends of each axis take the same hand
    for grip in candidate_grips(shape.extents):
        hand = body_mesh(hand_parts_for(shape, grip)).transformed(grip.T_obj_hand(shape.extents))
        points, _ = hand.sample_surface(1500, np.random.default_rng(0))
        direct = away_from_hand(object_grasps(shape, CONFIG.grasps), points, CONFIG.grasps.hand_clearance_m,
                                CONFIG.grasps)
        np.testing.assert_array_equal(grasp_set(shape, grip, CONFIG.grasps), direct)


def test_an_object_without_grasps_is_refused_once_with_the_reason(monkeypatch):
    thick = _centred("block", [_box(0.2, 0.15, 0.12)], 0.5, 0.8, "test")  # nothing under 72 mm
    with pytest.raises(NotOfferable, match="block.*no grasp"):
        offerable_grips(thick, CONFIG)
    monkeypatch.setattr("sim_handover.trial.batch.resolve_object",
                        lambda name: thick if name == "block" else household_object(name))
    assert list(refused_objects(["block", "mug", "block"], CONFIG, progress=False)) == ["block"]


def test_frames_are_dropped_and_late_as_the_camera_config_says():
    camera = dataclasses.replace(CONFIG.camera, drop_fraction=0.5, latency_s=0.1, latency_jitter_s=0.03)
    runner = TrialRunner(TrialKey("mug", "middle", 0, 0), None, dataclasses.replace(CONFIG, camera=camera),
                         camera_on=True)
    try:
        arrived = []
        while runner.time_s < 2.0:
            runner.physics_step()
            arrived += [(runner.time_s, f.capture_time) for f in runner.take_frames()]
    finally:
        runner.close()
    captures = [c for _, c in arrived]
    assert captures == sorted(captures)  # in capture order
    assert all(now - capture >= 0.1 - 1e-9 and now - capture <= 0.13 + 1 / 240 + 1e-9 for now, capture in arrived)
    assert 6 <= len(arrived) <= 24  # about half of the 28 frames captured before 1.9 s


def test_a_camera_without_faults_delivers_every_frame_at_once():
    runner = TrialRunner(TrialKey("mug", "middle", 0, 0), None, CONFIG, camera_on=True)
    try:
        lags = []
        while runner.time_s < 1.0:
            runner.physics_step()
            lags += [runner.time_s - f.capture_time for f in runner.take_frames()]
    finally:
        runner.close()
    assert len(lags) == 16 and max(lags) < 1e-9  # 15 fps from the first step through 1 s


def test_a_wandering_giver_slows_to_a_stop_once_the_robot_touches_the_object():
    runner = TrialRunner(TrialKey("mug", "gen-wander-4", 0, 0), ExpertPlanner(), CONFIG, to_joints=LockstepSafety())
    world = runner.world
    try:
        while runner.step():
            pass
        result = runner.result()
    finally:
        runner.close()
    assert world.motion.times[-1] > CONFIG.judge.timeout_s  # the path itself never stops
    assert result.outcome == "success" and world.touched_at < world.release_time
    # on the person's own clock: the trial's until the touch, then half a yield more (a half-cosine
    # pace from 1 down to 0 over giver_yield_s), or less when they let go sooner
    yield_s = world.config.giver_yield_s
    assert world.touched_at <= world.giver_time <= world.touched_at + yield_s / 2 + world.dt
    if world.release_time >= world.touched_at + yield_s:
        assert world.giver_still_at == pytest.approx(world.touched_at + yield_s)
    stops = [e["t_s"] for e in result.events if e["kind"] == "human_motion_stop"]
    assert stops == [pytest.approx(min(world.release_time, world.giver_still_at or np.inf))]


def test_the_expert_sees_where_the_persons_path_takes_the_object_over_the_coming_step():
    runner = TrialRunner(TrialKey("mug", "gen-jump-4", 0, 0), None, CONFIG, camera_on=False)
    world, step_s = runner.world, CONFIG.policy_dt_s
    try:
        for _ in range(int(round(0.9 / world.dt))):  # into the path, not yet at a jump's start
            runner.physics_step()
        fastest = 0.0
        while runner.time_s < 4.0:
            start = world.T_world_obj_held(world.giver_time)[:3, 3]
            predicted = runner.observation().privileged.object_velocity
            for _ in range(runner.substeps):
                runner.physics_step()
            travelled = world.T_world_obj_held(world.giver_time)[:3, 3] - start
            np.testing.assert_allclose(predicted * step_s, travelled, atol=1e-9)  # nobody touched: pace 1
            fastest = max(fastest, float(np.linalg.norm(travelled)) / step_s)
        assert fastest > 0.3  # a jump's start is foreseen, not seen a step late
        world._release()
        assert world.path_velocity(step_s) is None  # let go: the object's own velocity takes over
    finally:
        runner.close()


def test_the_command_line_takes_generated_objects_and_motions_and_refuses_what_cannot_be_offered(tmp_path, capsys):
    from app.cli.main import main

    block = tmp_path / "block.toml"  # a 20 x 15 x 12 cm block: thicker than the gripper opens, every way
    (tmp_path / "block.obj").write_text("".join(f"v {x} {y} {z}\n" for x in (0, 0.2) for y in (0, 0.15) for z in (0, 0.12)))
    block.write_text('name = "block"\nmesh = "block.obj"\nmass_kg = 0.5\nfriction = 0.8\n')
    with pytest.raises(SystemExit) as stopped:
        main(["trials", "--policy", "expert", "--object-spec", str(block), "--no-progress"])
    err = capsys.readouterr().err
    assert stopped.value.code == 2 and "Traceback" not in err
    assert err.count("cannot be offered") == 2  # the refusal once, then the one-line error that nothing is left

    out = tmp_path / "t.json"
    main(["trials", "--policy", "expert", "--objects", "procedural:1", "--settings", "gen-jump-3", "--no-progress",
          "--out", str(out)])
    doc = __import__("json").loads(out.read_text())
    assert [(t["object"], t["setting"]) for t in doc["trials"]] == [("proc-box-0", "gen-jump-3")]
    assert doc["refused"] == {} and set(doc["timing_s"]) == {"objects", "trials"}


@pytest.mark.parametrize("argv, message", [
    (["--suite", "nope"], "unknown suite 'nope'"),
    (["--suite", "paper", "--objects", "mug"], "--suite brings its own"),
    (["--objects", "procedural:x"], "procedural:N"),
    (["--settings", "random:0"], "random:N"),
    (["--settings", "gen-dance-1"], "unknown setting"),
])
def test_bad_suite_and_generated_names_are_one_line_errors(argv, message, capsys):
    from app.cli.main import main

    with pytest.raises(SystemExit) as stopped:
        main(["trials", "--policy", "expert", "--no-progress", *argv])
    err = capsys.readouterr().err
    assert stopped.value.code == 2 and message in err and "Traceback" not in err
