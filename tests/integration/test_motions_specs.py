"""Scripted human motions, user trial specs, and TOML overrides of the trial configuration."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from core.config import SpecError, as_dict, load_config
from core.suite import MOVING_SETTINGS, SETTINGS
from sim_handover.motions import WORKSPACE_MAX, WORKSPACE_MIN, MotionConfig, load_trial_spec, setting_motion
from sim_handover.trial.runner import TrialConfig

CFG = MotionConfig()
STATIC_Y = {"left": CFG.lateral_m, "middle": 0.0, "right": -CFG.lateral_m}


def sweep_end_s(config: MotionConfig = CFG) -> float:
    return config.move_delay_s + 2 * config.lateral_m / config.move_speed_mps


# --- settings --------------------------------------------------------------------------------


def test_settings_vocabulary():
    assert SETTINGS == ("left", "middle", "right", "left_to_right", "right_to_left")
    assert set(MOVING_SETTINGS) <= set(SETTINGS)


@pytest.mark.parametrize("setting", ["left", "middle", "right"])
def test_static_setting_stays_put_within_tremor(setting):
    m = setting_motion(setting, CFG, np.random.default_rng(3))
    assert not m.moving
    centre = np.array([CFG.handover_x_m, STATIC_Y[setting], CFG.handover_z_m])
    ts = np.linspace(0.0, 15.0, 301)
    pts = np.array([m.position(t) for t in ts])
    assert np.all(np.abs(pts - centre) <= CFG.tremor_m + 1e-12)
    # it does sway (a small natural tremor), it does not sit perfectly still
    assert np.ptp(pts, axis=0).max() > 0.2 * CFG.tremor_m


def test_static_setting_without_tremor_is_exactly_still():
    cfg = dataclasses.replace(CFG, tremor_m=0.0)
    m = setting_motion("left", cfg, np.random.default_rng(0))
    for t in (0.0, 1.0, 7.3):
        np.testing.assert_allclose(m.position(t), [cfg.handover_x_m, cfg.lateral_m, cfg.handover_z_m])


@pytest.mark.parametrize("setting,y0,y1", [
    ("left_to_right", CFG.lateral_m, -CFG.lateral_m),
    ("right_to_left", -CFG.lateral_m, CFG.lateral_m),
])
def test_moving_setting_sweeps_after_delay(setting, y0, y1):
    m = setting_motion(setting, CFG, np.random.default_rng(5))
    assert m.moving
    tol = CFG.tremor_m + 1e-12
    # before the move delay: at the start
    for t in np.linspace(0.0, CFG.move_delay_s, 11):
        p = m.position(t)
        assert abs(p[1] - y0) <= tol
        assert abs(p[0] - CFG.handover_x_m) <= tol and abs(p[2] - CFG.handover_z_m) <= tol
    # after the sweep: at the end
    end = sweep_end_s()
    for t in np.linspace(end, end + 5.0, 11):
        p = m.position(t)
        assert abs(p[1] - y1) <= tol
        assert abs(p[0] - CFG.handover_x_m) <= tol and abs(p[2] - CFG.handover_z_m) <= tol
    # half way through: in the middle (min-jerk is symmetric)
    assert abs(m.position((CFG.move_delay_s + end) / 2)[1]) <= tol


def test_left_to_right_goes_from_plus_y_to_minus_y_monotonically():
    cfg = dataclasses.replace(CFG, tremor_m=0.0)
    m = setting_motion("left_to_right", cfg, np.random.default_rng(0))
    ys = np.array([m.position(t)[1] for t in np.linspace(0, sweep_end_s(cfg) + 1, 200)])
    assert ys[0] > 0 > ys[-1]
    assert np.all(np.diff(ys) <= 1e-12)
    np.testing.assert_allclose([ys[0], ys[-1]], [cfg.lateral_m, -cfg.lateral_m])


def test_moving_setting_mean_speed_matches_config():
    cfg = dataclasses.replace(CFG, tremor_m=0.0)
    m = setting_motion("right_to_left", cfg, np.random.default_rng(0))
    duration = m.times[-1] - m.times[0]
    assert np.isclose(2 * cfg.lateral_m / duration, cfg.move_speed_mps)
    # min-jerk: the peak speed is 1.875x the mean
    dt = 1e-4
    mid = (m.times[0] + m.times[-1]) / 2
    v = (m.position(mid + dt)[1] - m.position(mid - dt)[1]) / (2 * dt)
    assert np.isclose(v, 1.875 * cfg.move_speed_mps, rtol=1e-3)


def test_unknown_setting():
    with pytest.raises(KeyError, match="unknown setting"):
        setting_motion("upside_down", CFG, np.random.default_rng(0))


def test_motion_is_seeded():
    a = setting_motion("middle", CFG, np.random.default_rng(1)).position(0.5)
    b = setting_motion("middle", CFG, np.random.default_rng(1)).position(0.5)
    c = setting_motion("middle", CFG, np.random.default_rng(2)).position(0.5)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


# --- trial specs -----------------------------------------------------------------------------


VALID_SPEC = """\
    name = "wave_in"
    hold_s = 0.5
    tremor_m = 0.0
    [[waypoints]]
    t = 0.0
    position = [0.62, 0.25, 0.30]
    [[waypoints]]
    t = 2.0
    position = [0.55, -0.10, 0.35]
"""


def test_load_trial_spec_valid(tmp_path, write_spec):
    spec = load_trial_spec(write_spec(tmp_path, "wave.toml", VALID_SPEC))
    assert spec.name == "wave_in"
    assert spec.waypoints_t == (0.0, 2.0)
    assert spec.waypoints == ((0.62, 0.25, 0.30), (0.55, -0.10, 0.35))
    assert spec.hold_s == 0.5 and spec.tremor_m == 0.0
    assert spec.tremor_hz == MotionConfig().tremor_hz  # default from the motion config
    m = spec.motion(np.random.default_rng(0))
    assert m.times == (0.5, 2.5)  # hold offset applied
    assert m.moving
    # held at the first waypoint for hold_s, then moving, then at the last waypoint
    np.testing.assert_allclose(m.position(0.0), [0.62, 0.25, 0.30])
    np.testing.assert_allclose(m.position(0.5), [0.62, 0.25, 0.30])
    assert not np.allclose(m.position(1.0), [0.62, 0.25, 0.30])
    np.testing.assert_allclose(m.position(1.5), [(0.62 + 0.55) / 2, (0.25 - 0.10) / 2, (0.30 + 0.35) / 2])
    np.testing.assert_allclose(m.position(2.5), [0.55, -0.10, 0.35])
    np.testing.assert_allclose(m.position(9.0), [0.55, -0.10, 0.35])


def test_trial_spec_defaults(tmp_path, write_spec):
    spec = load_trial_spec(write_spec(tmp_path, "still.toml", """\
        [[waypoints]]
        t = 0.0
        position = [0.6, 0.0, 0.3]
    """), MotionConfig(tremor_m=0.004, tremor_hz=1.1))
    assert spec.name == "still"  # the file stem
    assert spec.hold_s == 0.0
    assert spec.tremor_m == 0.004 and spec.tremor_hz == 1.1
    assert not spec.motion(np.random.default_rng(0)).moving


def test_trial_spec_runs_in_build_world(tmp_path, write_spec):
    from sim_handover.trial.runner import TrialKey, build_world

    spec = load_trial_spec(write_spec(tmp_path, "wave.toml", VALID_SPEC))
    world, _ = build_world(TrialKey("pen", spec.name, 0, 0), TrialConfig(), spec)
    try:
        np.testing.assert_allclose(world.T_world_obj()[:3, 3], [0.62, 0.25, 0.30], atol=1e-6)
    finally:
        world.close()


MALFORMED_TRIALS = {
    "waypoints_missing": ('name = "x"\nhold_s = 0.5\n', "waypoints", "missing"),
    "waypoints_empty": ('waypoints = []\n', "waypoints", "non-empty"),
    "waypoint_t_decreasing": (
        "[[waypoints]]\nt = 1.0\nposition = [0.6, 0.0, 0.3]\n"
        "[[waypoints]]\nt = 0.5\nposition = [0.6, 0.1, 0.3]\n",
        "waypoints[1].t", "greater than the previous"),
    "waypoint_t_repeated": (
        "[[waypoints]]\nt = 1.0\nposition = [0.6, 0.0, 0.3]\n"
        "[[waypoints]]\nt = 1.0\nposition = [0.6, 0.1, 0.3]\n",
        "waypoints[1].t", "greater than the previous"),
    "waypoint_t_negative": ("[[waypoints]]\nt = -1.0\nposition = [0.6, 0.0, 0.3]\n", "waypoints[0].t", ">= 0"),
    "waypoint_t_missing": ("[[waypoints]]\nposition = [0.6, 0.0, 0.3]\n", "waypoints[0].t", "missing"),
    "position_two_numbers": ("[[waypoints]]\nt = 0.0\nposition = [0.6, 0.0]\n", "waypoints[0].position", "3 numbers"),
    "position_not_numbers": ('[[waypoints]]\nt = 0.0\nposition = ["a", "b", "c"]\n', "waypoints[0].position", "3 numbers"),
    "position_outside_workspace": (
        "[[waypoints]]\nt = 0.0\nposition = [0.6, 0.0, 0.3]\n"
        "[[waypoints]]\nt = 1.0\nposition = [2.0, 0.0, 0.3]\n",
        "waypoints[1].position", "workspace"),
    "position_below_table": ("[[waypoints]]\nt = 0.0\nposition = [0.6, 0.0, -0.1]\n", "waypoints[0].position", "workspace"),
    "unknown_top_field": ("speed = 3\n[[waypoints]]\nt = 0.0\nposition = [0.6, 0.0, 0.3]\n", "speed", "known field"),
    "unknown_waypoint_field": ("[[waypoints]]\nt = 0.0\nposition = [0.6, 0.0, 0.3]\nvelocity = 1\n",
                               "waypoints[0].velocity", "known field"),
    "hold_negative": ("hold_s = -1\n[[waypoints]]\nt = 0.0\nposition = [0.6, 0.0, 0.3]\n", "hold_s", ">= 0"),
    "tremor_not_number": ('tremor_m = "lots"\n[[waypoints]]\nt = 0.0\nposition = [0.6, 0.0, 0.3]\n', "tremor_m", "a number"),
    "invalid_toml": ("[[waypoints]\nt = 0\n", "<file>", "valid TOML"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED_TRIALS))
def test_malformed_trial_spec_names_file_and_field(tmp_path, case, write_spec):
    text, field, expectation = MALFORMED_TRIALS[case]
    path = write_spec(tmp_path, f"bad_{case}.toml", text)
    with pytest.raises(SpecError) as info:
        load_trial_spec(path)
    msg = str(info.value)
    assert path.name in msg, msg
    assert f"'{field}'" in msg, msg
    assert "expected" in msg and expectation in msg, msg
    assert info.value.field == field


def test_workspace_bounds_are_sane():
    assert np.all(WORKSPACE_MIN < WORKSPACE_MAX)
    assert WORKSPACE_MIN[2] > 0  # above the table top
    centre = [CFG.handover_x_m, 0.0, CFG.handover_z_m]
    assert np.all(WORKSPACE_MIN <= centre) and np.all(centre <= WORKSPACE_MAX)


# --- configuration overrides -----------------------------------------------------------------


def test_load_config_defaults_without_file():
    assert load_config(TrialConfig, None) == TrialConfig()


def test_load_config_overrides(tmp_path, write_spec):
    path = write_spec(tmp_path, "cfg.toml", """\
        policy_dt_s = 0.1
        [world]
        physics_hz = 480
        table_size_m = [1.0, 1.5, 0.05]
        [judge]
        timeout_s = 5.0
        goal_position_m = [0.3, 0.1, 0.5]
    """)
    cfg = load_config(TrialConfig, path)
    assert cfg.world.physics_hz == 480 and isinstance(cfg.world.physics_hz, int)
    assert cfg.world.table_size_m == (1.0, 1.5, 0.05)
    assert cfg.judge.timeout_s == 5.0
    assert cfg.judge.goal_position_m == (0.3, 0.1, 0.5)
    assert cfg.policy_dt_s == 0.1
    # everything else keeps its default
    assert cfg.world.gripper_force_n == TrialConfig().world.gripper_force_n
    assert cfg.motion == TrialConfig().motion
    assert cfg.camera == TrialConfig().camera
    assert as_dict(cfg)["world"]["physics_hz"] == 480


def test_config_override_reaches_the_world(tmp_path, write_spec):
    from sim_handover.trial.runner import TrialKey, build_world

    cfg = load_config(TrialConfig, write_spec(tmp_path, "hz.toml", "[world]\nphysics_hz = 480\n"))
    world, _ = build_world(TrialKey("pen", "middle", 0, 0), cfg)
    try:
        assert world.dt == 1.0 / 480
        world.step()
        assert world.time == 1.0 / 480
    finally:
        world.close()


def test_the_expert_section_reaches_the_expert_and_the_training_teacher(tmp_path, write_spec):
    from app.policies import make_policy
    from policy.training.config import TrainConfig
    from policy.training.rollout import RecordingPolicy, RolloutJob
    from sim_handover.trial.runner import TrialKey

    cfg = load_config(TrialConfig, write_spec(tmp_path, "e.toml", "[expert]\napproach_blend = 5.0\n"))
    assert make_policy("expert", expert=cfg.expert).config.approach_blend == 5.0
    assert make_policy("expert").config == TrialConfig().expert  # the default planner otherwise
    train = load_config(TrainConfig, write_spec(tmp_path, "t.toml", "[trial.expert]\non_line = 1.0\n"))
    job = RolloutJob(TrialKey("pen", "middle", 0, 0), "expert", train.policy, train.trial)
    assert RecordingPolicy(job, None).expert.config.on_line == 1.0


@pytest.mark.parametrize("path", sorted((Path(__file__).resolve().parents[2] / "configs" / "trial").glob("*.toml")),
                         ids=lambda p: p.name)
def test_every_trial_config_in_the_repository_loads_and_changes_something(path):
    assert load_config(TrialConfig, path) != TrialConfig()


def test_differing_fields_names_what_a_record_ran_otherwise():
    import json

    from core.config import differing_fields

    record = json.loads(json.dumps(as_dict(TrialConfig())))
    assert differing_fields(record, TrialConfig()) == []
    changed = dataclasses.replace(TrialConfig(), policy_dt_s=0.1,
                                  judge=dataclasses.replace(TrialConfig().judge, goal_position_m=(0.3, 0.1, 0.5)))
    assert differing_fields(record, changed) == ["judge.goal_position_m", "policy_dt_s"]
    del record["expert"]  # a record from before the field: at its default, or not
    assert differing_fields(record, TrialConfig()) == []
    expert = dataclasses.replace(TrialConfig(), expert=dataclasses.replace(TrialConfig().expert, on_line=1.0))
    assert differing_fields(record, expert) == ["expert"]
    assert differing_fields(record | {"bogus": 1}, TrialConfig()) == ["bogus"]


def test_load_config_int_for_float_and_optional_bool(tmp_path, write_spec):
    cfg = load_config(TrialConfig, write_spec(tmp_path, "c.toml", "camera_on = true\n[judge]\ntimeout_s = 7\n"))
    assert cfg.judge.timeout_s == 7.0 and isinstance(cfg.judge.timeout_s, float)
    assert cfg.camera_on is True


MALFORMED_CONFIGS = {
    "unknown_world_key": ("[world]\nbogus = 1\n", "world.bogus", "known field"),
    "wrong_type": ('[judge]\ntimeout_s = "x"\n', "judge.timeout_s", "a number"),
    "unknown_section": ("[nonsense]\na = 1\n", "nonsense", "known field"),
    "float_for_int": ("[world]\nphysics_hz = 240.5\n", "world.physics_hz", "integer"),
    "section_not_table": ("world = 3\n", "world", "table"),
    "tuple_wrong_length": ("[judge]\ngoal_position_m = [0.3, 0.0]\n", "judge.goal_position_m", "3 values"),
    "bool_wrong_type": ('[world]\ngui = "yes"\n', "world.gui", "true or false"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED_CONFIGS))
def test_malformed_config_names_dotted_field(tmp_path, case, write_spec):
    text, field, expectation = MALFORMED_CONFIGS[case]
    path = write_spec(tmp_path, f"bad_{case}.toml", text)
    with pytest.raises(SpecError) as info:
        load_config(TrialConfig, path)
    msg = str(info.value)
    assert path.name in msg, msg
    assert f"'{field}'" in msg, msg
    assert "expected" in msg and expectation in msg, msg


def test_config_consistency_checks_name_the_file(tmp_path):
    from core.config import load_config
    from sim_handover.trial.runner import TrialConfig

    slow = tmp_path / "slow.toml"
    slow.write_text("[world]\nphysics_hz = 100\n")
    with pytest.raises(SpecError) as info:
        load_config(TrialConfig, slow)
    assert "slow.toml" in str(info.value) and "physics_hz" in str(info.value) and "240" in str(info.value)
    odd = tmp_path / "odd.toml"
    odd.write_text("policy_dt_s = 0.1234\n")
    with pytest.raises(SpecError) as info:
        load_config(TrialConfig, odd)
    assert "odd.toml" in str(info.value) and "whole number" in str(info.value)


def test_a_config_extends_another_table_by_table(tmp_path, write_spec):
    (tmp_path / "base").mkdir()
    write_spec(tmp_path / "base", "base.toml", "camera_on = true\n[judge]\ntimeout_s = 7\nsuccess_hold_s = 0.2\n")
    top = write_spec(tmp_path, "top.toml", 'extends = "base/base.toml"\n[judge]\ntimeout_s = 9\n')
    cfg = load_config(TrialConfig, top)
    assert cfg.camera_on is True and cfg.judge.timeout_s == 9.0 and cfg.judge.success_hold_s == 0.2  # merged, top wins
    loop = write_spec(tmp_path, "loop.toml", 'extends = "loop2.toml"\n')
    write_spec(tmp_path, "loop2.toml", 'extends = "loop.toml"\n')
    with pytest.raises(SpecError, match="extends"):
        load_config(TrialConfig, loop)
    with pytest.raises(SpecError, match="existing file"):
        load_config(TrialConfig, write_spec(tmp_path, "gone.toml", 'extends = "nowhere.toml"\n'))
