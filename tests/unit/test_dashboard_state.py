"""The dashboard's pure parts: the model fed by messages, its panel texts, the control
message builders and the scene geometry."""

from __future__ import annotations

import numpy as np
import pytest

from app.bench.dashboard import STAGE_AGES_S, SyntheticSession
from app.dashboard.controls import (
    answers_from_params,
    estop_message,
    questionnaire_params,
    session_message,
    session_params,
)
from app.dashboard.draw import box_edge_segments, covariance_ellipsoid, gripper_outline_segments, has_estimate
from app.dashboard.state import DashboardConfig, DashboardState
from app.dashboard.text import grasp_markdown, latency_markdown, safety_markdown, trials_markdown
from app.recording.trial_events import TrialEventError
from app.runtime.messages import Array, Header, PolicyAction, RobotState, SafetyStatus, TrialEvent, topics
from core.transforms import GRIPPER_KEYPOINTS, make_pose, rotation_from_quat


@pytest.fixture(scope="module")
def synthetic():
    return SyntheticSession(n_background=200)


def feed(state, messages, now_s=1000.0):
    for topic, msg in messages:
        state.receive(topic, msg, now_s)


def header(seq=0, t=0.0):
    return Header(source="test", seq=seq, capture_time_s=t)


def test_trial_table_success_rate_and_time_to_handover(synthetic):
    state = DashboardState()
    feed(state, synthetic.trial_events("a", "mug", "left", "success", time_to_handover_s=4.0))
    feed(state, synthetic.trial_events("b", "pen", "right", "drop"))
    feed(state, synthetic.trial_events("c", "plate", "middle", "success", time_to_handover_s=6.0))
    feed(state, synthetic.trial_events("d", "spoon", "middle", "success", time_to_handover_s=9.0)[:2])  # running
    snap = state.snapshot()
    assert [t.object for t in snap.trials] == ["mug", "pen", "plate", "spoon"]
    assert [t.outcome for t in snap.trials] == ["success", "drop", "success", None]
    assert snap.success_rate == pytest.approx(2 / 3)
    assert snap.mean_time_to_handover_s == pytest.approx(5.0)
    assert snap.current_trial.object == "spoon"
    assert snap.handover_state == "approaching"
    text = trials_markdown(snap)
    assert "67%" in text and "5.00 s" in text and "running" in text and "| 4 | spoon |" in text


def test_handover_state_follows_the_trial_stream(synthetic):
    state = DashboardState()
    assert state.snapshot().handover_state == "waiting"
    seen = []
    for topic, msg in synthetic.trial_events("a", "mug", "left", "success", time_to_handover_s=4.0):
        state.receive(topic, msg, 0.0)
        seen.append(state.snapshot().handover_state)
    assert seen == ["waiting", "approaching", "grasping", "retreating", "done"]


def test_bad_trial_events_are_counted_and_refused(synthetic):
    state = DashboardState()
    orphan_end = synthetic.trial_events("x", "mug", "left", "success", time_to_handover_s=4.0)[-1]
    with pytest.raises(TrialEventError, match="no trial_start"):
        state.receive(*orphan_end, 0.0)
    no_uid = TrialEvent(header=header(), kind="trial_start", detail={"t_s": 0.0, "object": "mug"})
    with pytest.raises(TrialEventError, match="trial_uid"):
        state.receive(topics.TRIAL_EVENT, no_uid, 0.0)
    assert state.bad_events == 2 and state.snapshot().trials == ()


def test_receive_refuses_a_message_on_the_wrong_topic(synthetic):
    topic, msg = synthetic.frame(0, 0.0)[0]
    with pytest.raises(TypeError, match="robot/state"):
        DashboardState().receive(topics.ROBOT_STATE, msg, 0.0)


def test_latency_per_stage_from_capture_times(synthetic):
    state = DashboardState(DashboardConfig(latency_window=5))
    for seq in range(8):
        feed(state, synthetic.frame(seq, 0.1 * seq, now_s=100.0 + seq), now_s=100.0 + seq)
    latency = {s.stage: s for s in state.snapshot().latency}
    assert set(latency) == set(STAGE_AGES_S)
    for stage, age in STAGE_AGES_S.items():
        assert latency[stage].median_s == pytest.approx(age, abs=1e-6)
        assert latency[stage].n == 5  # the window
    text = latency_markdown(state.snapshot().latency)
    adds = (STAGE_AGES_S["perception"] - STAGE_AGES_S["camera"]) * 1e3
    assert f"| perception | {STAGE_AGES_S['perception'] * 1e3:.1f} |" in text and f"| {adds:.1f} |" in text
    assert text.splitlines()[-1].endswith("|  |")  # the robot's own clock: it adds to no stage


def test_goal_in_world_is_hand_pose_times_relative_goal():
    state = DashboardState()
    T_world_ee = make_pose([0.3, 0.1, 0.5], rotation_from_quat([0.9, 0.1, 0.3, 0.2] / np.linalg.norm([0.9, 0.1, 0.3, 0.2])))
    T_ee_goal = make_pose([0.0, 0.02, 0.1], np.eye(3))
    action = PolicyAction(header=header(), delta_pose=(0.0,) * 6, close=False, T_ee_goal=Array.from_numpy(T_ee_goal))
    state.receive(topics.POLICY_ACTION, action, 0.0)
    assert state.snapshot().T_world_goal is None  # no hand pose yet
    robot = RobotState(header=header(), joint_positions_rad=(0.0,) * 7, finger_width_m=0.08,
                       T_world_ee=Array.from_numpy(T_world_ee))
    state.receive(topics.ROBOT_STATE, robot, 0.0)
    state.receive(topics.POLICY_ACTION, action, 0.0)
    np.testing.assert_allclose(state.snapshot().T_world_goal, T_world_ee @ T_ee_goal)
    state.receive(topics.POLICY_ACTION, PolicyAction(header=header(), delta_pose=(0.0,) * 6, close=False), 0.0)
    assert state.snapshot().T_world_goal is None  # an action without a goal clears it


def test_grasp_score_series_is_read_when_present_and_reset_per_trial(synthetic):
    state = DashboardState(DashboardConfig(grasp_series_len=3))
    for i, score in enumerate([0.1, 0.2, 0.3, 0.5]):
        msg = PolicyAction(header=header(i, 10.0 + 0.15 * i), delta_pose=(0.0,) * 6, close=False, grasp_score=score,
                           grasp_threshold=0.8)
        state.receive(topics.POLICY_ACTION, msg, 0.0)
    snap = state.snapshot()
    np.testing.assert_allclose(snap.grasp_score, [0.2, 0.3, 0.5])
    np.testing.assert_allclose(snap.grasp_t_s, [0.15, 0.30, 0.45])
    assert snap.grasp_threshold == 0.8  # the gate's line, from the policy's own actions
    feed(state, synthetic.trial_events("a", "mug", "left", "success")[:1])
    assert len(state.snapshot().grasp_score) == 0
    state.receive(topics.POLICY_ACTION, PolicyAction(header=header(), delta_pose=(0.0,) * 6, close=False), 0.0)
    assert len(state.snapshot().grasp_score) == 0  # no score: no sample
    assert grasp_markdown(state.snapshot()) == "no grasp score yet"
    shown = PolicyAction(header=header(9, 12.0), delta_pose=(0.0,) * 6, close=False, grasp_score=0.4)
    state.receive(topics.POLICY_ACTION, shown, 0.0)
    snap = state.snapshot()
    assert snap.grasp_score.tolist() == [0.4] and snap.grasp_threshold is None  # a score shown, not gated
    assert "0.40" in grasp_markdown(snap) and "shown only" in grasp_markdown(snap)
    gated = PolicyAction(header=header(10, 12.15), delta_pose=(0.0,) * 6, close=False, grasp_score=0.9,
                         grasp_threshold=0.8)
    state.receive(topics.POLICY_ACTION, gated, 0.0)
    assert "closes at **0.80**" in grasp_markdown(state.snapshot())


def test_safety_text_names_latch_distance_and_reasons():
    assert safety_markdown(None) == "no safety status yet"
    text = safety_markdown(SafetyStatus(header=header(), protective_stop=True, estop_latched=True,
                                        hand_distance_m=0.123, reasons=("separation", "watchdog:camera")))
    assert "LATCHED" in text and "12.3 cm" in text and "separation, watchdog:camera" in text
    assert "no hand seen" in safety_markdown(SafetyStatus(header=header(), protective_stop=False, estop_latched=False))


def test_session_and_questionnaire_params_round_trip():
    assert session_params(participant=" P03 ", condition="", object="mug", setting="left") == \
        {"participant": "P03", "object": "mug", "setting": "left"}
    with pytest.raises(ValueError, match="unknown session fields"):
        session_params(name="x")
    params = questionnaire_params("P03", 7, {"fluent": 6, "safe": 2})
    assert answers_from_params(params) == ("P03", 7, {"fluent": 6, "safe": 2})
    for bad in ({"fluent": 8}, {"fluent": 0}, {"fluent": True}, {}):
        with pytest.raises(ValueError):
            questionnaire_params("P03", 7, bad)
    with pytest.raises(ValueError, match="participant"):
        questionnaire_params(" ", 7, {"fluent": 3})
    msg = session_message("start", {"object": "mug"}, source="dashboard", seq=3, now_s=5.0)
    assert (msg.command, msg.params, msg.header.seq) == ("start", {"object": "mug"}, 3)
    with pytest.raises(ValueError, match="not one of"):
        session_message("launch", {}, source="dashboard", seq=0, now_s=0.0)
    assert estop_message(True, "button", source="dashboard", seq=0, now_s=0.0).engaged is True


def test_gripper_outline_joins_the_reference_keypoints():
    segments = gripper_outline_segments()
    assert segments.shape == (4, 2, 3)
    ends = segments.reshape(-1, 3)
    for k in GRIPPER_KEYPOINTS:  # every keypoint is an end of some segment
        assert np.min(np.linalg.norm(ends - k, axis=1)) < 1e-6
    np.testing.assert_allclose(segments[0, 1], [0.0, 0.0, 0.075], atol=1e-7)  # stem to the finger base


def test_box_edges_are_the_twelve_axis_aligned_edges():
    edges = box_edge_segments([0.0, -1.0, 0.0], [1.0, 1.0, 2.0])
    assert edges.shape == (12, 2, 3)
    lengths = sorted(np.round(np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1), 6))
    assert lengths == [1.0] * 4 + [2.0] * 8
    assert np.all(np.sum(edges[:, 1] != edges[:, 0], axis=1) == 1)  # each along one axis
    with pytest.raises(ValueError, match="lower < upper"):
        box_edge_segments([0, 0, 0], [1, 0, 1])


def test_covariance_ellipsoid_axes_and_rotation():
    R = rotation_from_quat(np.array([0.8, 0.2, -0.4, 0.4]) / np.linalg.norm([0.8, 0.2, -0.4, 0.4]))
    sigmas = np.array([0.01, 0.02, 0.05])
    cov = R @ np.diag(sigmas**2) @ R.T
    full = np.zeros((6, 6))
    full[:3, :3] = cov
    full[3:, 3:] = np.eye(3)  # velocity block ignored
    wxyz, semi = covariance_ellipsoid(full, n_sigma=2.0)
    # the ellipsoid maps unit-sphere axes onto the covariance's principal axes
    R_e = rotation_from_quat(wxyz)
    np.testing.assert_allclose(R_e @ np.diag(semi**2) @ R_e.T, 4.0 * cov, atol=1e-10)
    np.testing.assert_allclose(sorted(semi), 2.0 * sigmas)
    with pytest.raises(ValueError, match="3x3 or 6x6"):
        covariance_ellipsoid(np.eye(2))


def test_a_track_has_an_estimate_to_draw_only_while_tracking_or_predicting():
    position, covariance = np.array([0.6, 0.0, 0.3]), np.eye(6) * 1e-4
    assert has_estimate("tracking", position, covariance) and has_estimate("predicting", position, covariance)
    assert not has_estimate("lost", position, covariance)
    # before its first measurement the tracker reports NaN (eigh of it raised in the render loop)
    assert not has_estimate("init", np.full(3, np.nan), np.full((6, 6), np.nan))
    assert not has_estimate("tracking", position, np.full((6, 6), np.inf))
