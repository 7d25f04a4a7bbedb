"""The numbered examples of examples/ run as their docstrings say (`python examples/NN_....py`),
with small arguments, and print what they claim to show."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

from app.runtime.transport import free_loopback_port
from core.outcomes import OUTCOMES

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"
RESULT = re.compile(r"^(?P<policy>[\w+.]+): (?P<outcome>\w+), time to handover (?P<time>[\d.]+ s|none), "
                    r"grasp attempts (?P<attempts>\d+)", re.MULTILINE)


def run_example(name: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(EXAMPLES / name), *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300, check=False)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def results(stdout: str) -> dict[str, re.Match]:
    """The trial results an example printed, by policy, each checked for a consistent outcome."""
    found = {m["policy"]: m for m in RESULT.finditer(stdout)}
    for m in found.values():
        assert m["outcome"] in OUTCOMES, m.group(0)
        assert (m["time"] != "none") == (m["outcome"] == "success"), m.group(0)  # a time only for a handover
        assert m["outcome"] != "success" or int(m["attempts"]) >= 1, m.group(0)
    return found


def test_every_example_is_listed_with_a_docstring_that_says_how_to_run_it():
    scripts = sorted(p.name for p in EXAMPLES.glob("[0-9][0-9]_*.py"))
    assert len(scripts) >= 4
    listing = (EXAMPLES / "README.md").read_text()
    for n, name in enumerate(scripts, 1):
        assert name.startswith(f"{n:02d}_"), "examples are numbered 01, 02, ... without gaps"
        assert f"{n}. [`{name}`]" in listing
        doc = ast.get_docstring(ast.parse((EXAMPLES / name).read_text()))
        assert doc and f".venv/bin/python examples/{name}" in doc


@pytest.mark.slow
def test_trial_from_python_prints_each_policys_outcome():
    found = results(run_example("01_trial_from_python.py", "--object", "mug", "--setting", "middle",
                                "--policies", "expert", "servo").stdout)
    assert sorted(found) == ["expert", "servo"]


@pytest.mark.slow
def test_custom_object_runs_the_shipped_flashlight_and_a_box_written_at_run_time():
    flashlight = run_example("02_custom_object.py").stdout
    assert "object flashlight: 4.0 x 4.0 x 18.0 cm, 0.2 kg" in flashlight  # the spec's mesh at its scale
    box = run_example("02_custom_object.py", "--box", "3", "5", "12", "--setting", "middle").stdout
    assert "object box: 3.0 x 5.0 x 12.0 cm, 0.15 kg" in box
    assert list(results(flashlight)) == ["expert"] and list(results(box)) == ["expert"]


@pytest.mark.slow
def test_custom_motion_follows_the_written_spec_and_reports_a_bad_one():
    out = run_example("03_custom_motion.py", "--hold-s", "0.3", "--move-s", "1.5", "--tremor-m", "0.002").stdout
    assert "wave_in: at 0.30 s after the robot starts, the object at [0.62, 0.25, 0.3]" in out
    assert "wave_in: at 1.80 s after the robot starts, the object at [0.55, -0.1, 0.35]" in out
    assert list(results(out)) == ["expert"]
    bad = run_example("03_custom_motion.py", "--move-s", "0", check=False)
    assert bad.returncode != 0 and "waypoints[1].t" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.slow
def test_generated_variety_describes_and_runs_a_generated_object_and_motion_and_a_recording():
    out = run_example("05_generated_variety.py", "--object", "proc-tool-3", "--motion", "gen-jump-3").stdout
    assert re.search(r"^object proc-tool-3: [\d.]+ x [\d.]+ x [\d.]+ cm", out, re.MULTILINE)
    assert re.search(r"^motion gen-jump-3: moves [\d.]+-[\d.]+ s, peak [\d.]+ m/s", out, re.MULTILINE)
    assert "motion mocap_wave: recorded" in out
    assert len(RESULT.findall(out)) == 2 and list(results(out)) == ["expert"]
    tiny = run_example("05_generated_variety.py", "--object", "proc-box-3").stdout  # 2.5 x 1.0 x 0.5 cm
    assert re.search(r"^refused: object 'proc-box-3' .* cannot be offered", tiny, re.MULTILINE)
    assert not RESULT.findall(tiny)


@pytest.mark.slow
def test_replay_into_dashboard_serves_the_page_and_delivers_the_recording():
    port = free_loopback_port()
    out = run_example("04_replay_into_dashboard.py", "--port", str(port), "--seconds", "4").stdout
    assert re.search(r"^recorded mug/middle \((\w+)\)", out, re.MULTILINE)[1] in OUTCOMES
    assert re.search(rf"^dashboard at http://127\.0\.0\.1:{port}: HTTP 200$", out, re.MULTILINE)
    sent = ast.literal_eval(re.search(r"^replayed \d+ messages .*?: (\{.*\})$", out, re.MULTILINE)[1])
    received = ast.literal_eval(re.search(r"^dashboard received: (\{.*?\}), renders (\d+)", out, re.MULTILINE)[1])
    assert set(sent) == {"camera/cloud", "robot/state", "trial/event"}
    assert received["trial/event"] == sent["trial/event"] >= 3  # events are never dropped: start, ..., end
    assert all(0 < received[t] <= sent[t] for t in sent)
    assert "bad trial events 0" in out
