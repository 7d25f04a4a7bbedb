"""The trial runner as a stepping object: the calls the live simulator node drives it with
(sim_handover/trial/runner.py) hand out every policy step, frame and event exactly once."""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
import pytest

from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner


def test_stepping_calls_hand_out_policy_steps_frames_and_events_once():
    config = TrialConfig(judge=dataclasses.replace(TrialConfig().judge, timeout_s=1.0))
    with TrialRunner(TrialKey("mug", "left_to_right", 0, 0), None, config, camera_on=True) as runner:
        due, events, frame_times = [], [], []
        steps = 0
        while True:
            if runner.policy_step_due:
                due.append(steps)
                reading = runner.robot_reading()
                assert reading.time_s == runner.time_s and not reading.gripper_closed
                assert reading.T_world_ee.shape == (4, 4) and len(reading.joint_positions) == 7
                runner.finish_policy_step()
            going = runner.physics_step()
            steps += 1
            frame_times += [f.capture_time for f in runner.take_frames()]
            events += runner.take_events()
            if not going:
                break
        assert runner.done and runner.take_frames() == [] and runner.take_events() == []
        result = runner.result()
        remaining = runner.remaining_events(result)
        end_s = runner.time_s
    assert result.outcome == "timeout" and end_s == pytest.approx(config.judge.timeout_s, abs=1.5 / config.world.physics_hz)
    assert due == list(range(0, steps, runner.substeps)) and runner.step_index == len(due)
    fps = config.camera.fps
    assert abs(len(frame_times) - end_s * fps) <= 1.5 and np.all(np.diff(frame_times) > 0)
    # what came out as the trial ran and what the outcome added make up its timeline, each event once
    key = lambda e: (e["kind"], e["t_s"])  # noqa: E731
    assert collections.Counter(map(key, events + remaining)) == collections.Counter(map(key, result.events))
    assert {e["kind"] for e in events} >= {"trial_start", "robot_motion_start", "human_motion_start"}
    assert {e["kind"] for e in remaining} >= {"failure", "robot_motion_stop", "trial_end"}
