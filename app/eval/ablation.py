"""``handover ablation``: several policies on the very same trials, one table (the paper's
Tables 1-2 style), written as the Ablation JSON with the command, seed, software and machine
that produced it; `handover results` renders it into docs/ablation.md, each row's success with
its 95% interval.

A row is ``label=policy`` (any name ``handover trials --policy`` takes). The default rows are
the baselines and the committed checkpoints, with the snapshots a training run leaves
(``policy_<phase>.pt``, see policy/training/loop.py): without the goal auxiliary losses after
BC and after BC + DAgger (``checkpoints/gaddpg_no_goal_aux``), the shipped policy after BC and
its best validated DAgger snapshot (``checkpoints/gaddpg``), TD3 with the goal auxiliary losses
on actor and critic in place of the last DAgger iterations (``checkpoints/gaddpg_td3``), and
without the hand points (``checkpoints/gaddpg_no_hand``); and the variety recipe's run
(``checkpoints/gaddpg_variety``, configs/train/gaddpg_variety.toml: generated objects and
motions, a faulty camera, 11,000 TD3 updates after DAgger) as DAgger left it and its best
validated TD3 snapshot. Each checkpoint's recipe.toml and
provenance.json say what made it: the three ablation checkpoints come from earlier recipes
than the shipped one, without some of its later parts (the aggregated points, the final
approach, the weighted object draws); configs/train/ablations/ holds the shipped recipe with
just each row's difference.
"""

from __future__ import annotations

from app.eval.compare import wilson_interval
from core.errors import InputError
from core.suite import MOVING_SETTINGS, SETTINGS

ABLATION_SCHEMA = "handover.ablation/1"

DEFAULT_ROWS = (
    "servo=servo",
    "expert (privileged)=expert",
    "BC=checkpoints/gaddpg_no_goal_aux/policy_bc.pt",
    "BC + DAgger=checkpoints/gaddpg_no_goal_aux/policy.pt",
    "BC + goal aux=checkpoints/gaddpg/policy_bc.pt",
    "BC + DAgger + goal aux=checkpoints/gaddpg/policy.pt",
    "GA-DDPG (TD3 + goal aux on actor and critic)=checkpoints/gaddpg_td3/policy.pt",
    "GA-DDPG without hand points=checkpoints/gaddpg_no_hand/policy.pt",
    "variety: BC + DAgger + goal aux=checkpoints/gaddpg_variety/policy_dagger.pt",
    "variety: GA-DDPG (+ TD3 with goal aux on actor and critic, hindsight goals)=checkpoints/gaddpg_variety/policy.pt",
)


def parse_rows(rows: tuple[str, ...]) -> list[tuple[str, str]]:
    """``("label=policy", ...)`` -> ``[(label, policy)]``; a bare policy is its own label."""
    parsed = []
    for row in rows:
        label, sep, policy = row.rpartition("=")
        label, policy = (label.strip(), policy.strip()) if sep else (row.strip(), row.strip())
        if not policy or not label:
            raise ValueError(f"ablation row {row!r}: expected label=policy")
        parsed.append((label, policy))
    labels = [label for label, _ in parsed]
    if len(set(labels)) != len(labels):
        raise ValueError(f"ablation rows: labels must differ, got {labels}")
    return parsed


def _rate(trials: list[dict], outcome: str = "success") -> float | None:
    return sum(t["outcome"] == outcome for t in trials) / len(trials) if trials else None


def motion_group(setting: str) -> str:
    """The column a trial's motion falls in: ``static`` for the paper's still hands, the paper's
    moving settings by name, a generated motion (``gen-<family>-<seed>``) by its family."""
    if setting in MOVING_SETTINGS:
        return setting
    if setting in SETTINGS:
        return "static"
    prefix, family, _ = (setting.split("-", 2) + ["", ""])[:3]
    return family if prefix == "gen" and family else setting


def row_summary(doc: dict) -> dict:
    """The table's figures of one Trials JSON document."""
    trials = doc["trials"]
    groups: dict[str, list[dict]] = {}
    for t in trials:
        groups.setdefault(motion_group(t["setting"]), []).append(t)
    summary = doc["summary"]
    return {
        "n": len(trials),
        "success": _rate(trials),
        "by_motion": {group: _rate(members) for group, members in groups.items()},
        "hand_contact": summary["failure_rates"]["hand_contact"],
        "drop": summary["failure_rates"]["drop"],
        "timeout": summary["failure_rates"]["timeout"],
        "time_to_handover_s": summary["mean_time_to_handover_s"],
        "grasp_attempts": summary["mean_grasp_attempts"],
    }


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.1%}"


def _by_motion(summary: dict) -> dict:
    """A row's success per motion column; documents written before ``by_motion`` carry the
    paper's static and moving settings as keys of their own."""
    if "by_motion" in summary:
        return summary["by_motion"]
    return {key: summary[key] for key in ("static", *MOVING_SETTINGS) if key in summary}


def _interval(summary: dict) -> str:
    """The success rate's 95% Wilson interval, from the row's trial count and rate."""
    n, rate = summary["n"], summary["success"]
    if not n or rate is None:
        return "n/a"
    low, high = wilson_interval(round(rate * n), n)
    return f"{low:.1%} to {high:.1%}"


def ablation_table(rows: list[tuple[str, str, dict]]) -> list[str]:
    """The Markdown table's lines, one per (label, policy, row_summary)."""
    by_motion = [_by_motion(s) for _, _, s in rows]
    groups = list(dict.fromkeys(group for row in by_motion for group in row))
    header = ["row", "policy", "n", "success", "95% interval", *(g.replace("_", " ") for g in groups),
              "hand contact", "drop", "timeout", "time to handover (s)", "grasp attempts"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for (label, policy, s), motion in zip(rows, by_motion):
        tth = "n/a" if s["time_to_handover_s"] is None else f"{s['time_to_handover_s']:.2f}"
        cells = [label, f"`{policy}`", str(s["n"]), _pct(s["success"]), _interval(s),
                 *[_pct(motion.get(g)) for g in groups], _pct(s["hand_contact"]), _pct(s["drop"]),
                 _pct(s["timeout"]), tth, f"{s['grasp_attempts']:.2f}"]
        lines.append("| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |")
    return lines


STATIC_NOTE = (f"Static: the {', '.join(s for s in SETTINGS if s not in MOVING_SETTINGS)} settings together; "
               "a generated motion counts under its family.")


def ablation_document(rows: list[tuple[str, str, str | None, dict]], *, command: str, seed: int, version: str,
                      machine: str, objects: list[str], settings: list[str], repeats: int, mode: str,
                      config: dict, suite: str | None = None, refused: dict[str, str] | None = None) -> dict:
    """The Ablation JSON: one entry per (label, policy, checkpoint, row_summary) with what the
    trials were (the same for every row: the suite they came from, if any, and the objects it
    refused before the batch) and the command line, seed, software and machine that ran them;
    `handover results` renders its table from this document."""
    return {"schema": ABLATION_SCHEMA, "command": command, "seed": seed, "version": version, "machine": machine,
            "mode": mode, "suite": suite, "objects": list(objects), "settings": list(settings), "repeats": repeats,
            "refused": dict(refused or {}), "config": config,
            "rows": [{"label": label, "policy": policy, "checkpoint": checkpoint, "summary": summary}
                     for label, policy, checkpoint, summary in rows]}


def document_rows(doc: dict) -> list[tuple[str, str, dict]]:
    """The (label, policy, row_summary) rows of an Ablation JSON document, for ``ablation_table``."""
    if doc.get("schema") != ABLATION_SCHEMA:
        raise InputError(f"not an Ablation JSON document (schema {doc.get('schema')!r}, expected {ABLATION_SCHEMA!r})")
    return [(row["label"], row["policy"], row["summary"]) for row in doc["rows"]]
