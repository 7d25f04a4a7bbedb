"""Policy names usable on the command line (DESIGN.md): ``expert`` and ``servo`` now;
``gaddpg`` arrives with the policy issue."""

from __future__ import annotations

from policy.servo import ServoPolicy
from sim_handover.expert import ExpertPlanner
from sim_handover.interface import Policy

POLICY_NAMES = ("expert", "servo")


def make_policy(name: str) -> Policy:
    if name == "expert":
        return ExpertPlanner()
    if name == "servo":
        return ServoPolicy()
    raise SystemExit(f"unknown policy {name!r}; available: {', '.join(POLICY_NAMES)}")
