"""The outcome judge: (a) its rules over hand-made ContactState sequences, (b) scenes scripted
directly in the simulator (no expert), and a real expert handover checked against the
simulator's own contacts."""

from __future__ import annotations

import ast
import dataclasses
import inspect

import numpy as np
import pytest

import sim_handover.judge as judge_module
from core.interface import Action
from core.outcomes import FAILURES, OUTCOMES
from core.transforms import make_pose
from sim_handover.expert import ExpertPlanner
from sim_handover.judge import JudgeConfig, OutcomeJudge
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner, build_world
from sim_handover.world import FINGER_LINKS, ContactState

DT = 1.0 / 240
CFG = JudgeConfig()
GOAL = np.asarray(CFG.goal_position_m)
FAR = np.array([0.45, 0.0, 0.5])  # the home hand position: well outside the goal sphere
HOLD_STEPS = int(round(CFG.success_hold_s / DT))  # 24 steps of 1/240 s


def state(t, *, released=False, fingers=(False, False), pushes=False, hand=False, table=False,
          obj=(0.62, 0.0, 0.3), ee=FAR) -> ContactState:
    return ContactState(
        time=t, released=released, finger_contacts=tuple(fingers), finger_region_contacts=tuple(fingers),
        robot_pushes_object=pushes, robot_hand_contact=hand,
        robot_contact=any(fingers) or pushes or hand, object_table_contact=table,
        object_position=np.asarray(obj, dtype=float), ee_position=np.asarray(ee, dtype=float))


class Clock:
    """Accumulates time like the world does (t += dt), float error included."""

    def __init__(self):
        self.t = 0.0

    def tick(self) -> float:
        self.t += DT
        return self.t


def feed(judge: OutcomeJudge, clock: Clock, n: int, **kw) -> None:
    for _ in range(n):
        judge.update(state(clock.tick(), **kw))


HANDED_OVER = dict(released=True, fingers=(True, True), ee=GOAL + [0.05, 0.0, 0.0], obj=GOAL + [0.15, 0, 0])


# --- (a) rules over ContactState sequences ---------------------------------------------------


def test_vocabulary():
    assert FAILURES == ("hand_contact", "drop", "timeout")
    assert set(FAILURES) <= set(OUTCOMES) and "success" in OUTCOMES


def test_judge_reads_only_contact_state():
    """The judge module imports nothing from the simulator but the ContactState record."""
    tree = ast.parse(inspect.getsource(judge_module))
    imported = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sim_handover"):
            imported += [(node.module, a.name) for a in node.names]
        elif isinstance(node, ast.Import):
            assert not any(a.name.startswith("sim_handover") for a in node.names)
    assert imported == [("sim_handover.world", "ContactState")]
    params = list(inspect.signature(OutcomeJudge.update).parameters)
    assert params == ["self", "c"]


def test_timeout_at_timeout_s():
    cfg = dataclasses.replace(CFG, timeout_s=1.0)
    j, clock = OutcomeJudge(cfg, DT), Clock()
    feed(j, clock, 239)
    assert not j.done and j.failures == []
    feed(j, clock, 1)  # t = 240 * dt = 1.0 (up to float error)
    assert j.done
    assert j.failures == ["timeout"] and j.outcome == "timeout"
    assert np.isclose(j.failure_times["timeout"], 1.0)
    assert j.success_time is None


def test_updates_after_done_are_ignored():
    cfg = dataclasses.replace(CFG, timeout_s=0.05)
    j, clock = OutcomeJudge(cfg, DT), Clock()
    feed(j, clock, 12)
    assert j.done and j.outcome == "timeout"
    feed(j, clock, 5, hand=True)
    feed(j, clock, 30, **HANDED_OVER)
    assert j.failures == ["timeout"] and j.success_time is None and j.outcome == "timeout"


def test_success_only_after_success_hold():
    j, clock = OutcomeJudge(CFG, DT), Clock()
    feed(j, clock, 10)  # nothing yet
    feed(j, clock, HOLD_STEPS - 1, **HANDED_OVER)
    assert not j.done and j.success_time is None
    feed(j, clock, 1, **HANDED_OVER)
    assert j.done and j.outcome == "success" and j.failures == []
    assert np.isclose(j.success_time, (10 + HOLD_STEPS) * DT)


def test_success_hold_restarts_when_interrupted():
    j, clock = OutcomeJudge(CFG, DT), Clock()
    feed(j, clock, HOLD_STEPS - 1, **HANDED_OVER)
    feed(j, clock, 1, **{**HANDED_OVER, "fingers": (True, False)})  # one finger slips
    feed(j, clock, HOLD_STEPS - 1, **HANDED_OVER)
    assert not j.done
    feed(j, clock, 1, **HANDED_OVER)
    assert j.done and j.outcome == "success"


@pytest.mark.parametrize("missing", ["released", "left_finger", "right_finger", "goal"])
def test_success_needs_release_both_fingers_and_goal(missing):
    kw = dict(HANDED_OVER)
    if missing == "released":
        kw["released"] = False
    elif missing == "left_finger":
        kw["fingers"] = (False, True)
    elif missing == "right_finger":
        kw["fingers"] = (True, False)
    else:
        kw["ee"] = GOAL + [CFG.goal_radius_m + 0.01, 0, 0]
    cfg = dataclasses.replace(CFG, timeout_s=1.0)
    j, clock = OutcomeJudge(cfg, DT), Clock()
    feed(j, clock, 239, **kw)
    assert not j.done and j.success_time is None
    feed(j, clock, 1, **kw)
    assert j.outcome == "timeout"


def test_goal_is_judged_on_the_hand_position_not_the_object():
    """HandoverSim's rule: the end effector (holding the object) must reach the goal sphere."""
    j, clock = OutcomeJudge(CFG, DT), Clock()
    feed(j, clock, HOLD_STEPS, released=True, fingers=(True, True), ee=GOAL, obj=GOAL + [0.5, 0, 0])
    assert j.outcome == "success"
    j, clock = OutcomeJudge(dataclasses.replace(CFG, timeout_s=0.5), DT), Clock()
    feed(j, clock, 120, released=True, fingers=(True, True), ee=FAR, obj=GOAL)
    assert j.outcome == "timeout"


def test_hand_contact_ends_the_trial_as_in_handover_sim():
    j, clock = OutcomeJudge(CFG, DT), Clock()
    feed(j, clock, 5)
    assert not j.done
    feed(j, clock, 1, hand=True)
    assert j.done and j.failures == ["hand_contact"] and j.outcome == "hand_contact"
    assert np.isclose(j.failure_times["hand_contact"], 6 * DT)
    feed(j, clock, HOLD_STEPS, **HANDED_OVER)  # nothing after the end counts
    assert j.success_time is None and j.failures == ["hand_contact"]


def test_hand_contact_and_drop_in_one_step_are_both_flagged():
    j, clock = OutcomeJudge(CFG, DT), Clock()
    feed(j, clock, 1, hand=True, released=True, table=True)
    assert j.done and j.failures == ["hand_contact", "drop"] and j.outcome == "hand_contact"


def test_success_then_hand_contact_is_success():
    j, clock = OutcomeJudge(CFG, DT), Clock()
    feed(j, clock, HOLD_STEPS, **HANDED_OVER)
    assert j.done and j.outcome == "success"
    feed(j, clock, 5, **HANDED_OVER, hand=True)
    assert j.outcome == "success" and j.failures == []


def test_drop_when_released_not_held_and_on_table():
    j, clock = OutcomeJudge(CFG, DT), Clock()
    feed(j, clock, 20, released=True, obj=(0.6, 0.0, 0.2))  # falling: not yet a drop
    assert not j.done
    feed(j, clock, 1, released=True, table=True, obj=(0.6, 0.0, 0.02))
    assert j.done and j.failures == ["drop"] and j.outcome == "drop"
    assert np.isclose(j.failure_times["drop"], 21 * DT)


def test_drop_with_one_finger_still_touching():
    j, clock = OutcomeJudge(CFG, DT), Clock()
    feed(j, clock, 1, released=True, fingers=(True, False), table=True)
    assert j.outcome == "drop"


def test_drop_below_the_table_top_without_contact():
    """An object that fell past the table edge counts as dropped once below the table top."""
    j, clock = OutcomeJudge(CFG, DT), Clock()
    feed(j, clock, 1, released=True, obj=(1.2, 0.0, -0.01))
    assert j.outcome == "drop"


@pytest.mark.parametrize("kw", [
    dict(released=False, table=True),  # still in the person's hand, touching the table
    dict(released=True, fingers=(True, True), table=True),  # the robot holds it on the table
])
def test_no_drop(kw):
    j, clock = OutcomeJudge(dataclasses.replace(CFG, timeout_s=0.2), DT), Clock()
    feed(j, clock, 48, **kw)
    assert "drop" not in j.failures and j.outcome == "timeout"


# --- (b) scenes scripted in the simulator, without the expert --------------------------------

SCENE_KEY = TrialKey("medicine_box", "middle", 0, 0)
R_DOWN = np.diag([1.0, -1.0, -1.0])  # Panda hand pointing straight down


def _scene(key: TrialKey):
    config = TrialConfig()
    world, _ = build_world(key, config)
    try:
        yield world, config
    finally:
        world.close()


@pytest.fixture
def scene():
    yield from _scene(SCENE_KEY)


def run_until(world, judge, seconds, on_step=None):
    states = []
    for _ in range(int(round(seconds / world.dt))):
        c = world.step()
        judge.update(c)
        states.append(c)
        if on_step is not None:
            on_step(c)
        if judge.done:
            break
    return states


def test_scene_robot_driven_into_the_hand_is_hand_contact(scene):
    world, config = scene
    judge = OutcomeJudge(config.judge, world.dt)
    # a point on the person's forearm, past the palm (hand frame: x from the object to the wrist)
    forearm = (world.T_world_hand() @ np.array([0.15, 0.0, 0.0, 1.0]))[:3]
    world.command_ee_pose(make_pose(forearm + [0, 0, 0.25], R_DOWN), 1.0)
    run_until(world, judge, 1.25)
    assert judge.failures == []
    world.command_ee_pose(make_pose(forearm, R_DOWN), 1.0)  # down through the forearm
    states = run_until(world, judge, 2.0)
    touching = [c for c in states if c.robot_hand_contact]
    assert touching, "the robot never touched the hand proxy"
    assert "hand_contact" in judge.failures
    assert judge.failures[0] == "hand_contact" and judge.outcome == "hand_contact"
    # it came down on the forearm, away from the object: nothing was pushed or released
    assert not any(c.robot_pushes_object for c in states)
    assert not world.released
    # cross-check with the simulator itself at the first flagged step
    assert np.isclose(judge.failure_times["hand_contact"], touching[0].time)


# a seed whose held pose leaves the straight push below within the arm's reach
PUSH_SCENE_KEY = TrialKey("medicine_box", "middle", 0, 2)


@pytest.fixture
def push_scene():
    yield from _scene(PUSH_SCENE_KEY)


def test_scene_object_pushed_out_of_the_hand_is_drop(push_scene):
    """Pushing the object with the palm (a non-finger link) makes the person let go (the
    world's release rule), the robot backs off and the object falls onto the table."""
    world, config = push_scene
    judge = OutcomeJudge(config.judge, world.dt)
    T_obj, ext, grip = world.T_world_obj(), world.obj.extents, world.grip
    # approach the free end of the object along its held axis, open fingers straddling it
    z = T_obj[:3, grip.held_axis] * grip.held_sign
    side = max((i for i in range(3) if i != grip.held_axis), key=lambda i: ext[i])
    y = T_obj[:3, side]
    R = np.stack([np.cross(y, z), y, z], axis=1)
    near_end = T_obj[:3, 3] - z * ext[grip.held_axis] / 2
    palm_front = 0.066  # the palm's front face along the approach axis
    standoff = make_pose(near_end - z * (palm_front + 0.12), R)
    push = make_pose(near_end - z * (palm_front - 0.025), R)  # 25 mm into the object
    # the held pose is seeded and some poses put this straight push beyond the arm's joint limits
    assert world.solve_ik(standoff)[1] < 0.003 and world.solve_ik(push)[1] < 0.003
    world.command_ee_pose(standoff, 0.8)
    run_until(world, judge, 1.0)
    assert not world.released and judge.failures == []
    world.command_ee_pose(push, 1.0)
    released_by = []

    def back_off_once(c):
        if c.released and not released_by:
            released_by.append(c)
            world.command_ee_pose(standoff, 0.5)

    states = run_until(world, judge, 4.0, on_step=back_off_once)
    assert released_by, "the push never made the person let go"
    i = states.index(released_by[0])
    assert states[i - 1].robot_pushes_object and not states[i - 1].released  # released because pushed
    assert not all(states[i - 1].finger_contacts)
    assert judge.done
    assert judge.failures == ["drop"] and judge.outcome == "drop"
    end = states[-1]
    assert end.object_table_contact and not all(end.finger_contacts)
    assert end.object_position[2] < 0.1  # it is down on the table (top at z = 0)
    assert len(world.p.getContactPoints(world.object, world.table)) > 0


def test_scene_nothing_done_is_timeout(scene):
    world, config = scene
    judge_cfg = dataclasses.replace(config.judge, timeout_s=1.0)
    judge = OutcomeJudge(judge_cfg, world.dt)
    start = world.T_world_obj()[:3, 3]
    states = run_until(world, judge, 2.0)
    assert judge.done and judge.outcome == "timeout" and judge.failures == ["timeout"]
    assert np.isclose(states[-1].time, 1.0, atol=world.dt / 2)
    assert len(states) == 240
    # the person kept holding the object where it was (tremor only); the robot stayed home
    assert not world.released
    assert np.linalg.norm(world.T_world_obj()[:3, 3] - start) < 0.02
    assert not any(c.robot_hand_contact or c.robot_pushes_object or any(c.finger_contacts) for c in states)


class IdlePolicy:
    name = "idle"
    needs_camera = False

    def reset(self, seed):
        pass

    def act(self, obs):
        return Action(np.zeros(6))


def test_trial_runner_with_idle_policy_times_out():
    config = dataclasses.replace(TrialConfig(), judge=dataclasses.replace(JudgeConfig(), timeout_s=1.0))
    result = TrialRunner(SCENE_KEY, IdlePolicy(), config).run()
    assert result.outcome == "timeout" and result.failures == ["timeout"]
    assert result.time_to_handover_s is None and result.grasp_attempts == 0
    assert np.isclose(result.sim_time_s, 1.0, atol=1e-6)
    assert result.min_hand_distance_m > 0.05


def test_expert_handover_succeeds_and_the_simulator_agrees():
    runner = TrialRunner(SCENE_KEY, ExpertPlanner())
    try:
        while runner.step():
            pass
        result = runner.result()
        assert result.outcome == "success", result
        assert result.failures == []
        assert result.grasp_attempts >= 1
        assert result.time_to_handover_s is not None and 0 < result.time_to_handover_s <= result.sim_time_s
        assert result.min_hand_distance_m > 0
        w = runner.world
        p = w.p
        goal = np.asarray(runner.config.judge.goal_position_m)
        assert w.released and w.release_time < result.time_to_handover_s
        ee = w.T_world_ee()[:3, 3]
        obj = w.T_world_obj()[:3, 3]
        # the hand is at the goal (the judge's rule is on the hand, as in HandoverSim); the object
        # is in the gripper: the point between the finger pads lies within the object's extent
        assert np.linalg.norm(ee - goal) < runner.config.judge.goal_radius_m
        pad_centre = (w.T_world_ee() @ np.array([0.0, 0.0, runner.config.grasps.grasp_depth_m, 1.0]))[:3]
        reach = np.linalg.norm(w.obj.extents) / 2 + 0.01
        assert np.linalg.norm(obj - pad_centre) < reach
        assert np.linalg.norm(obj - goal) < runner.config.judge.goal_radius_m + runner.config.grasps.grasp_depth_m + reach
        # both finger links touch the object; it touches neither the table nor the person's hand
        for link in FINGER_LINKS:
            assert p.getContactPoints(w.robot, w.object, link, -1), f"finger link {link} not on the object"
        assert not p.getContactPoints(w.object, w.table)
        assert not p.getContactPoints(w.robot, w.hand)
        assert w.finger_width() > runner.config.executive.empty_grasp_width_m
        # the grasp is real: carried on to the goal point for another second, the object stays held
        w.command_ee_pose(make_pose(goal, w.T_world_ee()[:3, :3]), 0.5)
        for _ in range(int(1.0 / w.dt)):
            w.step()
        obj = w.T_world_obj()[:3, 3]
        assert np.linalg.norm(obj - goal) < 0.2
        assert obj[2] > 0.3
        for link in FINGER_LINKS:
            assert p.getContactPoints(w.robot, w.object, link, -1), f"finger link {link} let go"
    finally:
        runner.world.close()
