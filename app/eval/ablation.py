"""``handover ablation``: several policies on the very same trials, one table (the paper's
Tables 1-2 style), written as Markdown with the command that produced it.

A row is ``label=policy`` (any name ``handover trials --policy`` takes). The default rows are
the baselines and the snapshots the shipped training runs leave (``policy_<phase>.pt``, see
policy/training/loop.py): the session-6 recipe without the goal auxiliary losses after BC and
after BC + DAgger (``checkpoints/gaddpg_no_goal_aux``); the shipped recipe after BC and its
best validated DAgger snapshot (``checkpoints/gaddpg``, which has no TD3 phase); its recipe
with 48 DAgger iterations instead of 40, run on an AMD Zen 5 (``checkpoints/gaddpg_session22``,
shipped in session 22); that recipe with the object points of one camera frame instead of
the last eight (``checkpoints/gaddpg_session21``, shipped in session 21), further without the library and
weak-object weighting of the draws (``checkpoints/gaddpg_session17``, shipped in session 17)
and without the final approach (``checkpoints/gaddpg_session15``); its run 8 DAgger
iterations earlier (``checkpoints/gaddpg_session13``, shipped in session 13); the recipe with
twice the rollouts per iteration (``checkpoints/gaddpg_session14``, shipped in
session 14); TD3 from the session-15 run's iteration-43 state (``checkpoints/gaddpg_lead_td3``,
the lead recipe's run, whose iterations 0-43 are that run's); the policies of the
session-11 and session-6 recipes (``checkpoints/gaddpg_session11``,
``checkpoints/gaddpg_session6``) and the session-6 recipe without the hand points
(``checkpoints/gaddpg_no_hand``).
"""

from __future__ import annotations

from sim_handover.motions import MOVING_SETTINGS, SETTINGS

DEFAULT_ROWS = (
    "servo=servo",
    "expert (privileged)=expert",
    "BC=checkpoints/gaddpg_no_goal_aux/policy_bc.pt",
    "BC + DAgger=checkpoints/gaddpg_no_goal_aux/policy.pt",
    "BC + goal aux=checkpoints/gaddpg/policy_bc.pt",
    "BC + DAgger + goal aux=checkpoints/gaddpg/policy.pt",
    "BC + DAgger + goal aux, 48 DAgger iterations, trained on Zen 5 (session 22)=checkpoints/gaddpg_session22/policy.pt",
    "BC + DAgger + goal aux, single-frame points (session 21)=checkpoints/gaddpg_session21/policy.pt",
    "BC + DAgger + goal aux, uniform object draws (session 17)=checkpoints/gaddpg_session17/policy.pt",
    "BC + DAgger + goal aux, no final approach (session 15)=checkpoints/gaddpg_session15/policy.pt",
    "BC + DAgger + goal aux, 8 fewer DAgger iterations (session 13)=checkpoints/gaddpg_session13/policy.pt",
    "BC + DAgger + goal aux, twice the rollouts (session 14)=checkpoints/gaddpg_session14/policy.pt",
    "GA-DDPG (TD3 + goal aux on actor and critic)=checkpoints/gaddpg_lead_td3/policy.pt",
    "GA-DDPG, session 11 recipe (no lead)=checkpoints/gaddpg_session11/policy.pt",
    "GA-DDPG, session 6 recipe=checkpoints/gaddpg_session6/policy.pt",
    "GA-DDPG without hand points=checkpoints/gaddpg_no_hand/policy.pt",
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


def row_summary(doc: dict) -> dict:
    """The table's figures of one Trials JSON document."""
    trials = doc["trials"]
    static = [t for t in trials if t["setting"] not in MOVING_SETTINGS]
    summary = doc["summary"]
    return {
        "n": len(trials),
        "success": _rate(trials),
        "static": _rate(static),
        **{s: _rate([t for t in trials if t["setting"] == s]) for s in MOVING_SETTINGS},
        "hand_contact": summary["failure_rates"]["hand_contact"],
        "drop": summary["failure_rates"]["drop"],
        "timeout": summary["failure_rates"]["timeout"],
        "time_to_handover_s": summary["mean_time_to_handover_s"],
        "grasp_attempts": summary["mean_grasp_attempts"],
    }


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.1%}"


def ablation_markdown(rows: list[tuple[str, str, dict]], command: str, trials_note: str) -> str:
    """Markdown: the command, what the trials were, one line per (label, policy, row_summary)."""
    moving = [s.replace("_", " ") for s in MOVING_SETTINGS]
    header = ["row", "policy", "n", "success", "static", *moving, "hand contact", "drop", "timeout",
              "time to handover (s)", "grasp attempts"]
    lines = ["# Ablation", "", "Produced by:", "", "```", command, "```", "", trials_note, "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label, policy, s in rows:
        tth = "n/a" if s["time_to_handover_s"] is None else f"{s['time_to_handover_s']:.2f}"
        cells = [label, f"`{policy}`", str(s["n"]), _pct(s["success"]), _pct(s["static"]),
                 *[_pct(s[m]) for m in MOVING_SETTINGS], _pct(s["hand_contact"]), _pct(s["drop"]),
                 _pct(s["timeout"]), tth, f"{s['grasp_attempts']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", f"Static: the {', '.join(s for s in SETTINGS if s not in MOVING_SETTINGS)} settings together."]
    return "\n".join(lines) + "\n"
