"""What several command groups share: choosing objects and settings, checking a policy name,
writing a JSON result."""

from __future__ import annotations

import functools
import json
from pathlib import Path

from app.policies import POLICY_NAMES, is_policy
from core.errors import PolicyError, UsageError


def _generated(value: str, prefix: str, names, what: str) -> list[str] | None:
    """``prefix:N`` -> N generated names from the training seeds; None when not that form."""
    if not value.startswith(prefix + ":"):
        return None
    count = value.removeprefix(prefix + ":")
    if not count.isdigit() or int(count) < 1:
        raise UsageError(f"--{what}s {value!r}: expected {prefix}:N with N a positive whole number")
    return names(int(count), "train")


def choose(value: str, vocabulary: tuple[str, ...], what: str) -> list[str]:
    """``all`` or a comma-separated choice from ``vocabulary``; objects also take ``pool_NNN``,
    ``proc-<family>-<seed>`` and ``procedural:N``, settings ``gen-<family>-<seed>`` and ``random:N``
    (N generated from the training seeds)."""
    if value == "all":
        return list(vocabulary)
    if what == "object":
        from sim_handover.objects import pool_split
        from sim_handover.procedural import procedural_names, procedural_object

        generated = _generated(value, "procedural", procedural_names, what)
        known = set(pool_split("train")) | set(pool_split("test"))
        make, form = procedural_object, "pool_000..pool_999, proc-<family>-<seed>, procedural:N"
    else:
        from sim_handover.motion_families import generated_motion, generated_motion_names

        generated = _generated(value, "random", generated_motion_names, what)
        known, form = set(), "gen-<family>-<seed>, random:N"
        make = functools.partial(_check_motion, generated_motion)
    if generated is not None:
        return generated
    chosen = [v.strip() for v in value.split(",") if v.strip()]
    unknown = [v for v in chosen if v not in vocabulary and v not in known and not _makes(make, v)]
    if unknown or not chosen:
        raise UsageError(f"unknown {what} {', '.join(unknown) or value!r}; choose from: all, {', '.join(vocabulary)}, "
                         + form)
    return chosen


def _check_motion(generated_motion, name: str) -> None:
    import numpy as np

    from sim_handover.motions import MotionConfig

    generated_motion(name, MotionConfig(), np.random.default_rng(0))


def _makes(make, name: str) -> bool:
    try:
        make(name)
    except (KeyError, ValueError):
        return False
    return True


def check_policy(policy: str) -> None:
    if not is_policy(policy):
        raise PolicyError(f"unknown policy {policy!r}; available now: {', '.join(POLICY_NAMES)} "
                          "or a checkpoint path (*.pt)")


def write_json(out: Path, doc: dict) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1))
    print(f"wrote {out}")
