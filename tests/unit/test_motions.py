"""Human motions: the paper's settings as they were, turning waypoints, the limits, motion capture CSV."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.config import SpecError
from core.suite import SETTINGS
from sim_handover.mocap import MocapSpec, load_mocap_csv, load_motion_spec
from sim_handover.motions import (
    HUMAN_MAX_ACCELERATION_MPS2,
    HUMAN_MAX_ANGULAR_SPEED_RADPS,
    HUMAN_MAX_SPEED_MPS,
    Motion,
    MotionConfig,
    SampledMotion,
    TrialSpec,
    WaypointMotion,
    load_trial_spec,
    motion_peaks,
    rotvec_matrix,
    setting_motion,
)

REPO = Path(__file__).resolve().parents[2]
WAVE_CSV = REPO / "examples" / "motions" / "mocap_wave.csv"

# --- the paper's settings: bit for bit as before motions could turn ---------------------------

PAPER_POSITIONS = {  # setting_motion(setting, MotionConfig(), default_rng(7)).position(t), from the code before rotation
    'left': (
        (0.0, [0.6178774075972964, 0.21819442816016799, 0.29703898438022275]),
        (0.5, [0.6195324740374347, 0.22240228919661614, 0.301028365134972]),
        (1.3, [0.6193438142284063, 0.22144879127984562, 0.29993053258508273]),
        (2.0, [0.6204710806588202, 0.2170634302988895, 0.2981715085914939]),
        (3.5, [0.6213635746231083, 0.2214816875767725, 0.297012125482895]),
        (10.0, [0.6178774075972964, 0.21994748406806522, 0.3021121613598277]),
    ),
    'middle': (
        (0.0, [0.6178774075972964, -0.0018055718398320116, 0.29703898438022275]),
        (0.5, [0.6195324740374347, 0.002402289196616131, 0.301028365134972]),
        (1.3, [0.6193438142284063, 0.0014487912798456296, 0.29993053258508273]),
        (2.0, [0.6204710806588202, -0.002936569701110505, 0.2981715085914939]),
        (3.5, [0.6213635746231083, 0.0014816875767724913, 0.297012125482895]),
        (10.0, [0.6178774075972964, -5.251593193477444e-05, 0.3021121613598277]),
    ),
    'right': (
        (0.0, [0.6178774075972964, -0.22180557183983202, 0.29703898438022275]),
        (0.5, [0.6195324740374347, -0.21759771080338386, 0.301028365134972]),
        (1.3, [0.6193438142284063, -0.21855120872015438, 0.29993053258508273]),
        (2.0, [0.6204710806588202, -0.2229365697011105, 0.2981715085914939]),
        (3.5, [0.6213635746231083, -0.2185183124232275, 0.297012125482895]),
        (10.0, [0.6178774075972964, -0.22005251593193478, 0.3021121613598277]),
    ),
    'left_to_right': (
        (0.0, [0.6178774075972964, 0.21819442816016799, 0.29703898438022275]),
        (0.5, [0.6195324740374347, 0.2222367536487006, 0.301028365134972]),
        (1.3, [0.6193438142284063, 0.14567341409500298, 0.29993053258508273]),
        (2.0, [0.6204710806588202, -0.04023047039095404, 0.2981715085914939]),
        (3.5, [0.6213635746231083, -0.2185183124232275, 0.297012125482895]),
        (10.0, [0.6178774075972964, -0.22005251593193478, 0.3021121613598277]),
    ),
    'right_to_left': (
        (0.0, [0.6178774075972964, -0.22180557183983202, 0.29703898438022275]),
        (0.5, [0.6195324740374347, -0.21743217525546832, 0.301028365134972]),
        (1.3, [0.6193438142284063, -0.14277583153531173, 0.29993053258508273]),
        (2.0, [0.6204710806588202, 0.03435733098873303, 0.2981715085914939]),
        (3.5, [0.6213635746231083, 0.2214816875767725, 0.297012125482895]),
        (10.0, [0.6178774075972964, 0.21994748406806522, 0.3021121613598277]),
    ),
}
PAPER_TIMES = {"left": (0.0,), "middle": (0.0,), "right": (0.0,),
               "left_to_right": (0.4, 3.3333333333333335), "right_to_left": (0.4, 3.3333333333333335)}


@pytest.mark.parametrize("setting", SETTINGS)
def test_paper_settings_are_unchanged_bit_for_bit(setting):
    m = setting_motion(setting, MotionConfig(), np.random.default_rng(7))
    assert isinstance(m, Motion) and m.times == PAPER_TIMES[setting]
    assert m.moving == (setting in ("left_to_right", "right_to_left"))
    for t, expected in PAPER_POSITIONS[setting]:
        np.testing.assert_array_equal(m.position(t), expected)
        assert m.rotation(t) is m.rotation(t + 1.0)  # one constant: no work per step
        np.testing.assert_array_equal(m.rotation(t), np.eye(3))
    assert not m.rotates and motion_peaks(m)[2] == 0.0


def test_identity_rotation_cannot_be_changed_by_a_caller():
    r = setting_motion("middle", MotionConfig(), np.random.default_rng(0)).rotation(1.0)
    with pytest.raises(ValueError):
        r[0, 0] = 2.0


def test_position_returns_a_fresh_array():
    m = setting_motion("left", dataclasses.replace(MotionConfig(), tremor_m=0.0), np.random.default_rng(0))
    p = m.position(0.0)
    p[0] = 9.0
    assert m.position(0.0)[0] == MotionConfig().handover_x_m


# --- turning waypoints -------------------------------------------------------------------------


def test_rodrigues_matches_scipy():
    for v in ([0.0, 0.0, 0.0], [0.3, -0.2, 0.9], [math.pi, 0.0, 0.0], [1e-13, 0.0, 0.0]):
        np.testing.assert_allclose(rotvec_matrix(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-12)


def test_waypoint_rotation_follows_the_min_jerk_timing():
    turn = (0.0, 0.0, math.radians(60))
    m = WaypointMotion((1.0, 3.0), ((0.6, 0.0, 0.3), (0.6, 0.1, 0.3)), 0.0, 0.7, (0.0, 0.0, 0.0),
                       ((0.0, 0.0, 0.0), turn))
    assert m.moving and m.rotates
    np.testing.assert_allclose(m.rotation(0.0), np.eye(3), atol=1e-15)
    np.testing.assert_allclose(m.rotation(1.0), np.eye(3), atol=1e-15)
    np.testing.assert_allclose(m.rotation(2.0), rotvec_matrix((0.0, 0.0, math.radians(30))), atol=1e-12)
    np.testing.assert_allclose(m.rotation(9.0), rotvec_matrix(turn), atol=1e-12)
    s = 0.25**3 * (10 - 15 * 0.25 + 6 * 0.25**2)  # min-jerk at a quarter of the segment
    np.testing.assert_allclose(m.rotation(1.5), rotvec_matrix((0.0, 0.0, s * math.radians(60))), atol=1e-12)
    # min-jerk: the peak angular speed is 1.875x the mean
    assert motion_peaks(m)[2] == pytest.approx(1.875 * math.radians(60) / 2.0, rel=1e-3)


def test_a_turn_alone_is_a_moving_motion():
    m = WaypointMotion((0.5, 1.5, 2.5), ((0.6, 0.0, 0.3),) * 3, 0.0, 0.7, (0.0, 0.0, 0.0),
                       ((0.0, 0.0, 0.0), (0.0, 0.5, 0.0), (0.0, 0.0, 0.0)))
    assert m.moving and motion_peaks(m)[0] == 0.0
    # out and back: no longer "not moving" because it ends where it began
    back = WaypointMotion((0.5, 1.5, 2.5), ((0.6, 0.0, 0.3), (0.5, 0.0, 0.3), (0.6, 0.0, 0.3)), 0.0, 0.7, (0, 0, 0))
    assert back.moving


TURNING_SPEC = """\
    name = "turn"
    hold_s = 0.5
    tremor_m = 0.0
    [[waypoints]]
    t = 0.0
    position = [0.62, 0.20, 0.30]
    [[waypoints]]
    t = 2.0
    position = [0.62, -0.10, 0.30]
    rotation_deg = [0, 40, 0]
"""


def test_trial_spec_rotation_deg_interpolates(tmp_path, write_spec):
    spec = load_trial_spec(write_spec(tmp_path, "turn.toml", TURNING_SPEC))
    assert spec.waypoint_rotations_deg == ((0.0, 0.0, 0.0), (0.0, 40.0, 0.0))
    m = spec.motion(np.random.default_rng(0))
    np.testing.assert_allclose(m.rotation(0.5), np.eye(3), atol=1e-15)
    half = Rotation.from_matrix(m.rotation(1.5)).as_rotvec(degrees=True)  # the min-jerk midpoint
    np.testing.assert_allclose(half, [0.0, 20.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(m.position(1.5), [0.62, 0.05, 0.30], atol=1e-12)
    np.testing.assert_allclose(Rotation.from_matrix(m.rotation(5.0)).as_rotvec(degrees=True), [0, 40, 0], atol=1e-9)


def test_trial_spec_without_rotation_has_none(tmp_path, write_spec):
    flat = TURNING_SPEC.replace("    rotation_deg = [0, 40, 0]\n", "")
    spec = load_trial_spec(write_spec(tmp_path, "flat.toml", flat))
    assert spec.waypoint_rotations_deg == ()
    m = spec.motion(np.random.default_rng(0))
    assert m.rotation(1.5) is m.rotation(0.0)


@pytest.mark.parametrize("text,expectation", [
    ("rotation_deg = [0, 40]", "3 numbers"),
    ('rotation_deg = ["a", 0, 0]', "3 numbers"),
    ("rotation_deg = [0, 181, 0]", "at most 180"),
    ("rotation_deg = [150, 150, 0]", "at most 180"),
])
def test_trial_spec_rotation_deg_is_checked(tmp_path, text, expectation, write_spec):
    path = write_spec(tmp_path, "bad.toml", TURNING_SPEC.replace("rotation_deg = [0, 40, 0]", text))
    with pytest.raises(SpecError, match=expectation) as info:
        load_trial_spec(path)
    assert info.value.field == "waypoints[1].rotation_deg" and "bad.toml" in str(info.value)


def test_trial_spec_first_waypoint_is_the_starting_orientation(tmp_path, write_spec):
    path = write_spec(tmp_path, "first.toml", TURNING_SPEC.replace("position = [0.62, 0.20, 0.30]",
                                                              "position = [0.62, 0.20, 0.30]\nrotation_deg = [10, 0, 0]"))
    with pytest.raises(SpecError, match=r"\[0, 0, 0\] at the first waypoint") as info:
        load_trial_spec(path)
    assert info.value.field == "waypoints[0].rotation_deg"


def test_trial_spec_still_constructs_without_rotations():
    spec = TrialSpec("x", (0.0, 1.0), ((0.6, 0.0, 0.3), (0.6, 0.1, 0.3)), 0.0, 0.0, 0.7)
    assert spec.motion(np.random.default_rng(0)).rotation(0.5) is spec.motion(np.random.default_rng(0)).rotation(0.7)


# --- the limits ------------------------------------------------------------------------------


def test_human_limits_are_what_a_hand_does():
    assert 1.0 <= HUMAN_MAX_SPEED_MPS <= 1.5
    assert 5.0 <= HUMAN_MAX_ACCELERATION_MPS2 <= 15.0
    assert 2.0 <= HUMAN_MAX_ANGULAR_SPEED_RADPS <= 5.0


def test_motion_peaks_of_a_min_jerk_move():
    m = WaypointMotion((0.0, 1.0), ((0.6, -0.1, 0.3), (0.6, 0.1, 0.3)), 0.0, 0.7, (0.0, 0.0, 0.0))
    speed, accel, omega = motion_peaks(m, dt=1e-3)
    assert speed == pytest.approx(1.875 * 0.2, rel=1e-3)
    assert accel == pytest.approx(10 / math.sqrt(3) * 0.2, rel=1e-2)
    assert omega == 0.0


# --- sampled motions ---------------------------------------------------------------------------


def test_sampled_motion_passes_through_its_samples_and_holds_the_ends():
    t = np.linspace(1.0, 3.0, 21)
    p = np.stack([0.6 + 0.0 * t, 0.1 * np.sin(np.pi * (t - 1)), 0.3 + 0.0 * t], axis=1)
    m = SampledMotion(t, p, 0.0, 0.7, (0.0, 0.0, 0.0))
    assert m.times == (1.0, 3.0) and m.moving
    for k in (0, 5, 13, 20):
        np.testing.assert_allclose(m.position(t[k]), p[k], atol=1e-12)
    np.testing.assert_allclose(m.position(0.0), p[0])
    np.testing.assert_allclose(m.position(9.0), p[-1], atol=1e-12)
    np.testing.assert_allclose(m.position(1.55), [0.6, 0.1 * np.sin(np.pi * 0.55), 0.3], atol=1e-5)
    assert m.rotation(2.0) is m.rotation(0.0)


# --- motion capture CSV ----------------------------------------------------------------------


def mocap_wave_rows() -> str:
    """examples/motions/mocap_wave.csv: 4 s at 10 Hz; a lateral wave that leans toward the
    robot, and a wrist turn of up to 30 degrees about z, all at rest at both ends."""
    start = Rotation.from_euler("x", 90, degrees=True)  # how the capture frame sat on the object
    rows = ["t,x,y,z,qx,qy,qz,qw"]
    for k in range(41):
        t = k / 10
        e = math.sin(math.pi * t / 4) ** 2
        x, y, z = 0.62 - 0.06 * e, 0.12 * math.sin(math.pi * t) * e, 0.30 + 0.04 * e
        q = (Rotation.from_euler("z", 30 * e, degrees=True) * start).as_quat()
        rows.append(f"{t:.2f},{x:.5f},{y:.5f},{z:.5f}," + ",".join(f"{v:.6f}" for v in q))
    return "\n".join(rows) + "\n"


def test_the_example_csv_is_its_expression():
    assert WAVE_CSV.read_text() == mocap_wave_rows()


def test_mocap_reads_the_example():
    spec = load_mocap_csv(WAVE_CSV, MotionConfig(), hold_s=0.5)
    assert isinstance(spec, MocapSpec) and spec.name == "mocap_wave"
    assert spec.t[0] == 0.0 and spec.t[-1] == 4.0 and np.allclose(np.diff(spec.t), 0.01)
    m = spec.motion(np.random.default_rng(0))
    assert m.moving and 0.5 <= m.times[0] < m.times[-1] <= 4.5
    # relative orientation: identity at the start, though the first row is turned 90 degrees
    np.testing.assert_allclose(m.rotation(0.0), np.eye(3), atol=1e-12)
    np.testing.assert_allclose(m.rotation(0.5), np.eye(3), atol=1e-12)
    # half way: the recorded position, and the 30 degree turn about z
    np.testing.assert_allclose(m.position(2.5), [0.56, 0.0, 0.34], atol=1e-5)
    np.testing.assert_allclose(Rotation.from_matrix(m.rotation(2.5)).as_rotvec(degrees=True), [0, 0, 30], atol=1e-3)
    np.testing.assert_allclose(m.position(99.0), [0.62, 0.0, 0.30], atol=1e-5)
    speed, accel, omega = motion_peaks(m)
    assert speed <= HUMAN_MAX_SPEED_MPS and accel <= HUMAN_MAX_ACCELERATION_MPS2 and omega <= HUMAN_MAX_ANGULAR_SPEED_RADPS


def test_mocap_columns_in_any_order_extra_ignored(tmp_path, write_spec):
    path = write_spec(tmp_path, "cols.csv", """\
        frame,qw,qx,qy,qz,z,y,x,t,note
        1,1,0,0,0,0.3,0.0,0.6,0.0,a
        2,2,0,0,0,0.3,0.1,0.6,1.0,b

        3,1,0,0,0,0.3,0.0,0.6,2.0,c
    """)
    spec = load_mocap_csv(path, MotionConfig())
    m = spec.motion(np.random.default_rng(0))
    np.testing.assert_allclose(m.position(1.0), [0.6, 0.1, 0.3], atol=1e-12)
    np.testing.assert_allclose(m.rotation(1.0), np.eye(3), atol=1e-12)  # (2, 0, 0, 0) normalised


def test_load_motion_spec_dispatches_on_the_suffix(tmp_path, write_spec):
    assert isinstance(load_motion_spec(WAVE_CSV), MocapSpec)
    assert isinstance(load_motion_spec(write_spec(tmp_path, "turn.toml", TURNING_SPEC)), TrialSpec)
    with pytest.raises(SpecError, match="a .toml trial spec or a .csv"):
        load_motion_spec(tmp_path / "walk.json")


GOOD = "t,x,y,z,qx,qy,qz,qw\n0.0,0.6,0.0,0.3,0,0,0,1\n0.5,0.6,0.05,0.3,0,0,0,1\n1.0,0.6,0.1,0.3,0,0,0,1\n"
MALFORMED_CSV = {
    "not_a_number": (GOOD.replace("0.5,0.6,0.05,0.3,0,0,0,1", "0.5,0.6,0.05,0.3,0,0,0,abc"),
                     "line 3, column 'qw'", "expected a number, got 'abc'"),
    "missing_column": (GOOD.replace("t,x,y,z,qx,qy,qz,qw", "t,x,y,z,qx,qy,qz,w"), "line 1, column 'qw'", "header"),
    "short_row": (GOOD.replace("0.5,0.6,0.05,0.3,0,0,0,1", "0.5,0.6,0.05"), "line 3, column 'z'", "a number"),
    "time_not_increasing": (GOOD.replace("1.0,0.6,0.1", "0.5,0.6,0.1"), "line 4, column 't'", "greater than the previous"),
    "time_negative": (GOOD.replace("0.0,0.6,0.0", "-1.0,0.6,0.0"), "line 2, column 't'", ">= 0"),
    "zero_quaternion": (GOOD.replace("0.5,0.6,0.05,0.3,0,0,0,1", "0.5,0.6,0.05,0.3,0,0,0,0"), "line 3, columns 'qx'",
                        "non-zero length"),
    "outside_workspace": (GOOD.replace("1.0,0.6,0.1,0.3", "1.0,0.6,0.1,1.5"), "line 4, column 'z'", "workspace"),
    "too_few_rows": ("t,x,y,z,qx,qy,qz,qw\n0.0,0.6,0.0,0.3,0,0,0,1\n", "line 2", "at least 2 rows"),
    "nan": (GOOD.replace("0.5,0.6,0.05", "0.5,nan,0.05"), "line 3, column 'x'", "a finite number"),
    "teleport": ("t,x,y,z,qx,qy,qz,qw\n" + "".join(f"{k / 10},0.6,{0.3 if k >= 4 else 0.0},0.3,0,0,0,1\n" for k in range(8)),
                 "line 6, columns 'x', 'y', 'z'", "m/s at t = 0.3"),
    "duplicate_column": (GOOD.replace("t,x,y,z,qx,qy,qz,qw", "t,x,y,z,qx,qy,qz,qw,x"), "line 1, column 'x'", "once"),
    "empty": ("\n", "line 1", "header"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED_CSV))
def test_malformed_csv_names_file_line_and_column(tmp_path, case):
    text, field, expectation = MALFORMED_CSV[case]
    path = tmp_path / "walk.csv"
    path.write_text(text)
    with pytest.raises(SpecError) as info:
        load_mocap_csv(path, MotionConfig())
    msg = str(info.value)
    assert msg.startswith(f"{path}: {field}"), msg
    assert "expected" in msg and expectation in msg, msg
    assert info.value.field.startswith(field)


def test_mocap_error_reads_like_the_example():
    path = Path("walk.csv")
    from sim_handover.mocap import MocapError

    assert str(MocapError(path, "line 14, column 'qw'", "a number", "abc")) == \
        "walk.csv: line 14, column 'qw': expected a number, got 'abc'"


def test_mocap_missing_file(tmp_path):
    with pytest.raises(SpecError, match="an existing CSV file"):
        load_mocap_csv(tmp_path / "nowhere.csv", MotionConfig())
