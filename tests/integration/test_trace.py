"""`handover trace`: the per-step distances and step agreement, and that tracing leaves the trial as it was."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from app.eval.trace import TracingPolicy, plot_trace, trace_document, trace_row
from app.policies import make_policy
from core.errors import InputError, UsageError
from core.interface import Action, Observation, PrivilegedState
from core.transforms import make_pose
from sim_handover.judge import JudgeConfig
from sim_handover.trial.lockstep import LockstepSafety
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner


def _obs(T_world_ee: np.ndarray) -> Observation:
    return Observation(time_s=0.3, step=2, remaining_steps=10, T_world_ee=T_world_ee, joint_positions=np.zeros(7),
                       finger_width_m=0.08, gripper_closed=False, frames=[],
                       privileged=PrivilegedState(np.eye(4), np.zeros(3), np.zeros((0, 4, 4)), lambda T: True))


def test_trace_row_measures_distances_to_the_grasps_and_the_expert():
    hand = make_pose((0.4, 0.0, 0.3))
    grasp = make_pose((0.5, 0.0, 0.3))
    ahead = np.linalg.inv(hand) @ grasp  # the grasp relative to the hand: 10 cm ahead
    policy = Action(np.array([0.02, 0.0, 0.0, 0, 0, 0]), T_ee_goal=ahead)
    expert = Action(np.array([0.04, 0.0, 0.0, 0, 0, 0]), T_ee_goal=ahead)
    row = trace_row(_obs(hand), policy, expert, grasp[None])
    assert row["hand_to_grasp_m"] == pytest.approx(0.1)  # a translation moves every keypoint by it
    assert row["goal_to_grasp_m"] == pytest.approx(0.0, abs=1e-12)
    assert row["goal_to_expert_m"] == pytest.approx(0.0, abs=1e-12)
    assert row["goal_ahead_m"] == pytest.approx(0.1)
    assert (row["policy_step_m"], row["expert_step_m"]) == pytest.approx((0.02, 0.04))
    assert row["step_cosine"] == pytest.approx(1.0)
    backwards = dataclasses.replace(expert, delta=-expert.delta, T_ee_goal=make_pose((0.0, 0.05, 0.0)))
    row = trace_row(_obs(hand), policy, backwards, grasp[None])
    assert row["step_cosine"] == pytest.approx(-1.0)
    assert row["goal_to_expert_m"] == pytest.approx(0.1 + 0.05)  # eq. 2 sums the axes' absolute offsets


def test_trace_row_leaves_out_what_a_step_does_not_have():
    hand = make_pose((0.4, 0.0, 0.3))
    still = Action(np.zeros(6))  # no goal head (servo, expert without a grasp), no motion
    row = trace_row(_obs(hand), still, Action(np.array([0.03, 0, 0, 0, 0, 0])), np.zeros((0, 4, 4)))
    assert row["hand_to_grasp_m"] is None and row["goal_to_grasp_m"] is None and row["goal_ahead_m"] is None
    assert row["step_cosine"] is None and row["policy_step_m"] == 0.0


def test_a_traced_trial_ends_as_the_same_trial_untraced(tmp_path):
    config = TrialConfig(judge=dataclasses.replace(JudgeConfig(), timeout_s=3.0))
    key = TrialKey("medicine_box", "middle", 0, 0)
    plain = TrialRunner(key, make_policy("servo"), config, to_joints=LockstepSafety()).run()
    tracer = TracingPolicy(make_policy("servo"))
    traced = TrialRunner(key, tracer, config, to_joints=LockstepSafety()).run()
    assert traced.to_json() == plain.to_json()
    assert [r["step"] for r in tracer.rows] == list(range(len(tracer.rows))) and len(tracer.rows) >= 15
    assert all(r["hand_to_grasp_m"] > 0 for r in tracer.rows)
    doc = trace_document(traced.to_json(), tracer.rows, "servo", None, "test", {})
    json.dumps(doc)  # plain JSON values only
    assert plot_trace(doc, tmp_path / "trace.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_trace_follows_the_trials_of_a_trials_file_under_their_configuration(tmp_path, capsys):
    from app.cli.trials import trace, trials

    config = tmp_path / "short.toml"
    config.write_text("[judge]\ntimeout_s = 3.0\n")
    trials_json = tmp_path / "trials.json"
    trials("servo", objects="medicine_box,plate", settings="middle", config=config, out=trials_json, progress=False)
    with pytest.raises(UsageError, match=r"another trial configuration \(judge.timeout_s differ\)"):
        trace("servo", trials=trials_json, outcome="all", out=tmp_path / "refused")
    with pytest.raises(UsageError, match="no --object or --setting"):
        trace("servo", trials=trials_json, object="mug", config=config, out=tmp_path / "refused")
    trace("servo", trials=trials_json, outcome="all", config=config, out=tmp_path / "traces", progress=False)
    summary = json.loads((tmp_path / "traces" / "summary.json").read_text())
    listed = json.loads(trials_json.read_text())["trials"]
    assert [(t["object"], t["outcome"], t["seed"]) for t in summary["trials"]] == \
        [(t["object"], t["outcome"], t["seed"]) for t in listed]
    assert sum(g["trials"] for g in summary["groups"].values()) == 2
    assert sorted(p.name for p in (tmp_path / "traces").iterdir()) == [
        "medicine_box_middle_r0.json", "medicine_box_middle_r0.png", "plate_middle_r0.json", "plate_middle_r0.png",
        "summary.json"]
    assert "success" in capsys.readouterr().out


def test_trace_refuses_what_is_not_one_trial(tmp_path):
    from app.cli.trials import trace

    for kwargs, error, message in (({"object": "all", "setting": "left"}, UsageError, "one object per trial"),
                                   ({"object": "mug", "setting": "sideways"}, UsageError, "unknown setting"),
                                   ({"object": "mug"}, UsageError, "give --object and --setting"),
                                   ({"trials": tmp_path / "missing.json"}, InputError, "no such file")):
        with pytest.raises(error, match=message):
            trace("servo", out=tmp_path / "t", **kwargs)


def test_approach_summary_splits_the_approach_at_the_standoff():
    from app.eval.trace import approach_summary

    def row(step, hand, cosine, ratio, **extra):
        return {"step": step, "gripper_closed": False, "close": False, "hand_to_grasp_m": hand, "step_cosine": cosine,
                "policy_step_m": 0.04 * ratio, "expert_step_m": 0.04, "goal_to_grasp_m": 0.02} | extra
    rows = [row(0, 0.3, None, 0.0), row(1, 0.25, 0.9, 1.0), row(2, 0.15, 0.7, 0.5), row(3, 0.05, -0.2, 0.25),
            row(4, 0.04, 0.0, 0.25), row(5, 0.03, 0.0, 0.0, close=True), row(6, 0.03, 0.0, 0.0, gripper_closed=True)]
    summary = approach_summary(rows)
    assert summary["far"] == {"steps": 2, "step_cosine": pytest.approx(0.8), "step_ratio": pytest.approx(0.75),
                              "goal_to_grasp_m": pytest.approx(0.02)}
    assert summary["near"]["steps"] == 2 and summary["near"]["step_cosine"] == pytest.approx(-0.1)
