"""What a training run cost in time: the seconds its metrics rows recorded, by machine, phase and
kind of work, and the holdable-object search before its first iteration (objects.json)."""

from __future__ import annotations

from collections import defaultdict

WORK = (("rollout_s", "rollouts"), ("update_s", "updates"), ("validation_s", "validations"))
UNRECORDED_MACHINE = "machine not recorded"  # rows written before runs recorded it


def _machine(row: dict) -> str:
    return row.get("machine") or UNRECORDED_MACHINE


def recorded_seconds(rows: list[dict]) -> dict[str, dict[str, dict[str, float]]]:
    """machine -> phase -> work -> seconds, summed over the rows (phases in run order); a run
    resumed on another machine keeps each machine's seconds apart."""
    seconds: dict[str, dict[str, dict[str, float]]] = defaultdict(lambda: defaultdict(lambda: defaultdict(float)))
    for row in rows:
        per_work = seconds[_machine(row)][row["phase"]]
        for key, work in WORK:
            per_work[work] += row.get(key) or 0.0
    return {m: {p: dict(w) for p, w in phases.items()} for m, phases in seconds.items()}


def time_report(rows: list[dict], search_s: float | None) -> list[str]:
    """Lines in minutes: each machine's phases with their rollouts, updates and validations, then
    the search and the total (the recipe's cost, as the training budget counts it)."""
    lines = []
    total = 0.0
    for machine, phases in recorded_seconds(rows).items():
        lines.append(f"{machine}:")
        for phase, works in phases.items():
            iterations = sum(1 for r in rows if r["phase"] == phase and _machine(r) == machine)
            phase_s = sum(works.values())
            parts = ", ".join(f"{work} {works[work] / 60:.1f}" for _, work in WORK if works.get(work))
            lines.append(f"  {phase:8s} {iterations:3d} iterations {phase_s / 60:6.1f} min ({parts})")
            total += phase_s
    if search_s is None:
        lines.append("holdable-object search: not recorded (objects.json copied in or written before it was)")
    else:
        lines.append(f"holdable-object search {search_s / 60:.1f} min")
        total += search_s
    lines.append(f"total {total / 60:.1f} min recorded")
    return lines
