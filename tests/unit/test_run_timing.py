"""What a training run cost in time (policy/training/timing.py) and the machine recorded with it."""

from __future__ import annotations

from app.version import cpu_model, machine_description
from policy.training.timing import UNRECORDED_MACHINE, recorded_seconds, time_report

CPU_A = "CPU A @ 2.00GHz, 2 cores"
CPU_B = "CPU B, 2 cores"


def _row(phase: str, machine: str | None, rollout_s: float, update_s: float, validation_s: float | None = None) -> dict:
    row = {"phase": phase, "rollout_s": rollout_s, "update_s": update_s}
    if machine is not None:
        row["machine"] = machine
    if validation_s is not None:
        row["validation_s"] = validation_s
    return row


RUN = [_row("bc", None, 60.0, 30.0), _row("bc", CPU_A, 120.0, 60.0),
       _row("dagger", CPU_A, 90.0, 60.0, validation_s=150.0), _row("dagger", CPU_B, 30.0, 30.0)]


def test_seconds_are_summed_per_machine_and_phase():
    seconds = recorded_seconds(RUN)
    assert list(seconds) == [UNRECORDED_MACHINE, CPU_A, CPU_B]  # in the order the run met them
    assert seconds[CPU_A] == {"bc": {"rollouts": 120.0, "updates": 60.0, "validations": 0.0},
                              "dagger": {"rollouts": 90.0, "updates": 60.0, "validations": 150.0}}
    assert seconds[CPU_B]["dagger"]["rollouts"] == 30.0 and "bc" not in seconds[CPU_B]


def test_the_report_totals_the_iterations_and_the_search():
    lines = time_report(RUN, search_s=600.0)
    assert lines[-1] == "total 20.5 min recorded"  # 630 s of iterations + 600 s of search
    assert "holdable-object search 10.0 min" in lines
    first = lines.index(f"{CPU_A}:")
    assert lines[first + 1].split() == ["bc", "1", "iterations", "3.0", "min", "(rollouts", "2.0,", "updates", "1.0)"]
    assert "validations 2.5" in lines[first + 2]
    unrecorded = time_report(RUN, search_s=None)
    assert unrecorded[-1] == "total 10.5 min recorded" and "not recorded" in unrecorded[-2]


def test_the_cpu_model_is_read_from_cpuinfo():
    cpuinfo = "processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Example CPU Model @ 2.00GHz\n"
    assert cpu_model(cpuinfo) == "Example CPU Model @ 2.00GHz"
    assert cpu_model("processor\t: 0\nmodel name\t: \n") is None
    assert machine_description().endswith(" cores") and not machine_description().startswith(",")
