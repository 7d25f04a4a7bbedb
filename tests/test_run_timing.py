"""What a training run cost in time (policy/training/timing.py) and the machine recorded with it."""

from __future__ import annotations

from app.version import cpu_model, machine_description
from policy.training.timing import UNRECORDED_MACHINE, recorded_seconds, time_report

XEON = "Intel(R) Xeon(R) Processor @ 2.00GHz, 2 cores"
ZEN = "AMD EPYC 9B45, 2 cores"


def _row(phase: str, machine: str | None, rollout_s: float, update_s: float, validation_s: float | None = None) -> dict:
    row = {"phase": phase, "rollout_s": rollout_s, "update_s": update_s}
    if machine is not None:
        row["machine"] = machine
    if validation_s is not None:
        row["validation_s"] = validation_s
    return row


RUN = [_row("bc", None, 60.0, 30.0), _row("bc", XEON, 120.0, 60.0),
       _row("dagger", XEON, 90.0, 60.0, validation_s=150.0), _row("dagger", ZEN, 30.0, 30.0)]


def test_seconds_are_summed_per_machine_and_phase():
    seconds = recorded_seconds(RUN)
    assert list(seconds) == [UNRECORDED_MACHINE, XEON, ZEN]  # in the order the run met them
    assert seconds[XEON] == {"bc": {"rollouts": 120.0, "updates": 60.0, "validations": 0.0},
                             "dagger": {"rollouts": 90.0, "updates": 60.0, "validations": 150.0}}
    assert seconds[ZEN]["dagger"]["rollouts"] == 30.0 and "bc" not in seconds[ZEN]


def test_the_report_totals_the_iterations_and_the_search():
    lines = time_report(RUN, search_s=600.0)
    assert lines[-1] == "total 20.5 min recorded"  # 630 s of iterations + 600 s of search
    assert "holdable-object search 10.0 min" in lines
    xeon = lines.index(f"{XEON}:")
    assert lines[xeon + 1].split() == ["bc", "1", "iterations", "3.0", "min", "(rollouts", "2.0,", "updates", "1.0)"]
    assert "validations 2.5" in lines[xeon + 2]
    unrecorded = time_report(RUN, search_s=None)
    assert unrecorded[-1] == "total 10.5 min recorded" and "not recorded" in unrecorded[-2]


def test_the_cpu_model_is_read_from_cpuinfo():
    cpuinfo = "processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) Processor @ 2.00GHz\n"
    assert cpu_model(cpuinfo) == "Intel(R) Xeon(R) Processor @ 2.00GHz"
    assert cpu_model("processor\t: 0\nmodel name\t: \n") is None
    assert machine_description().endswith(" cores") and not machine_description().startswith(",")
