"""What several command groups share: choosing objects and settings, checking a policy name,
writing a JSON result."""

from __future__ import annotations

import json
from pathlib import Path

from app.policies import POLICY_NAMES, is_policy
from core.errors import PolicyError, UsageError


def choose(value: str, vocabulary: tuple[str, ...], what: str) -> list[str]:
    """``all`` or a comma-separated choice from ``vocabulary`` (objects: also ``pool_NNN``)."""
    if value == "all":
        return list(vocabulary)
    chosen = [v.strip() for v in value.split(",") if v.strip()]
    pool = set()
    if what == "object":
        from sim_handover.objects import pool_split

        pool = set(pool_split("train")) | set(pool_split("test"))
    unknown = [v for v in chosen if v not in vocabulary and v not in pool]
    if unknown or not chosen:
        raise UsageError(f"unknown {what} {', '.join(unknown) or value!r}; choose from: all, {', '.join(vocabulary)}"
                         + (", pool_000..pool_999" if what == "object" else ""))
    return chosen


def check_policy(policy: str) -> None:
    if not is_policy(policy):
        raise PolicyError(f"unknown policy {policy!r}; available now: {', '.join(POLICY_NAMES)} "
                          "or a checkpoint path (*.pt)")


def write_json(out: Path, doc: dict) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1))
    print(f"wrote {out}")
