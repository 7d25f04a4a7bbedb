"""Policy names usable on the command line (DESIGN.md): ``expert`` now; ``servo`` and
``gaddpg`` arrive with the pipeline and policy issues."""

from __future__ import annotations

from sim_handover.expert import ExpertPlanner
from sim_handover.interface import Policy

POLICY_NAMES = ("expert",)


def make_policy(name: str) -> Policy:
    if name == "expert":
        return ExpertPlanner()
    raise SystemExit(f"unknown policy {name!r}; available: {', '.join(POLICY_NAMES)}")
