"""``handover trace``: trials followed step by step beside the expert, to see why they fail.

Each policy step records, from the simulator's poses: how far the hand is from the nearest
grasp of the trial's grasp set, how far the policy's predicted grasp (its goal head; none for
policies without one) is from the nearest grasp and from the grasp the expert re-plans from the
same state (what DAgger would label there), how far the policy and the expert would move the
hand, and how alike the two directions are (the cosine between the translations). The expert
here plans with the trial's remaining steps, not a learner's attempt budget, so near an
attempt's end it may head for the standoff where training's labels go straight for the
grasp. Planning reads the simulator but changes nothing in it: a traced trial ends as the
same trial untraced.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.interface import Action, Observation, Policy
from core.transforms import point_matching_distances
from sim_handover.expert import ExpertConfig, ExpertPlanner
from sim_handover.grasps import with_finger_swaps

SCHEMA = "handover.trace/1"
MIN_STEP_M = 1e-3
NEAR_M = 0.1  # the approach splits here: about the expert's standoff plus a step


def trace_row(obs: Observation, action: Action, expert: Action, grasps_world: np.ndarray) -> dict:
    """One step's distances (metres, the point-matching distance of GA-DDPG's Eq. 2) and step sizes."""
    T = obs.T_world_ee
    row = {"step": obs.step, "t_s": float(obs.time_s), "gripper_closed": bool(obs.gripper_closed),
           "close": bool(action.close), "close_reason": action.close_reason,
           "hand_to_grasp_m": float(point_matching_distances(T, grasps_world).min()) if len(grasps_world) else None,
           "policy_step_m": float(np.linalg.norm(action.delta[:3])), "expert_step_m": float(np.linalg.norm(expert.delta[:3])),
           "step_cosine": None, "goal_to_grasp_m": None, "goal_to_expert_m": None, "goal_ahead_m": None}
    if min(row["policy_step_m"], row["expert_step_m"]) > MIN_STEP_M:  # the direction of a standstill says nothing
        row["step_cosine"] = float(action.delta[:3] @ expert.delta[:3] / (row["policy_step_m"] * row["expert_step_m"]))
    if action.T_ee_goal is not None:
        goal_world = T @ action.T_ee_goal
        row["goal_ahead_m"] = float(np.linalg.norm(action.T_ee_goal[:3, 3]))
        if len(grasps_world):
            row["goal_to_grasp_m"] = float(point_matching_distances(goal_world, grasps_world).min())
        if expert.T_ee_goal is not None:
            row["goal_to_expert_m"] = float(point_matching_distances(goal_world, (T @ expert.T_ee_goal)[None])[0])
    return row


def _median(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


def approach_summary(rows: list[dict], near_m: float = NEAR_M) -> dict:
    """Medians of the approach steps (fingers open, not closing, after the first), split at
    ``near_m`` from the nearest grasp: how well the policy follows the expert far from and near
    the grasp (direction cosine, its step over the expert's) and the goal head's distance to the
    nearest grasp."""
    approach = [r for r in rows if not r["gripper_closed"] and not r["close"] and r["step"] > 0
                and r["hand_to_grasp_m"] is not None]
    summary = {}
    for part, steps in (("far", [r for r in approach if r["hand_to_grasp_m"] >= near_m]),
                        ("near", [r for r in approach if r["hand_to_grasp_m"] < near_m])):
        summary[part] = {
            "steps": len(steps), "step_cosine": _median(r["step_cosine"] for r in steps),
            "step_ratio": _median(r["policy_step_m"] / r["expert_step_m"] for r in steps if r["expert_step_m"] > MIN_STEP_M),
            "goal_to_grasp_m": _median(r["goal_to_grasp_m"] for r in steps)}
    return summary


class TracingPolicy:
    """Acts as the wrapped policy; records each step beside a privileged expert's plan."""

    def __init__(self, policy: Policy, expert: ExpertConfig = ExpertConfig()):
        self.policy = policy
        self.name = f"trace-{policy.name}"
        self.needs_camera = policy.needs_camera
        self.expert = ExpertPlanner(expert)
        self.rows: list[dict] = []

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)
        self.expert.reset(seed)
        self.rows = []

    def act(self, obs: Observation) -> Action:
        action = self.policy.act(obs)
        s = obs.privileged
        self.rows.append(trace_row(obs, action, self.expert.act(obs), s.T_world_obj @ with_finger_swaps(s.grasps_obj)))
        return action


def trace_document(result: dict, rows: list[dict], policy: str, checkpoint: str | None, version: str,
                   config: dict) -> dict:
    return {"schema": SCHEMA, "policy": policy, "checkpoint": checkpoint, "version": version, "config": config,
            "trial": result, "approach": approach_summary(rows), "steps": rows}


def outcome_group(outcome: str) -> str:
    """``success``, or ``failure`` for every other outcome of a trial."""
    return "success" if outcome == "success" else "failure"


def group_summary(docs: list[dict]) -> dict:
    """Per outcome group (success, failure): the medians over trials of each trial's approach figures."""
    groups = {}
    for name in ("success", "failure"):
        members = [d["approach"] for d in docs if outcome_group(d["trial"]["outcome"]) == name]
        groups[name] = {"trials": len(members)} | {
            f"{part}_{key}": _median(m[part][key] for m in members)
            for part in ("far", "near") for key in ("steps", "step_cosine", "step_ratio", "goal_to_grasp_m")}
    return groups


def format_group_summary(groups: dict) -> str:
    keys = [k for k in next(iter(groups.values())) if k != "trials"]
    lines = [f"{'':8} {'trials':>6} " + " ".join(f"{k:>20}" for k in keys)]
    for name, g in groups.items():
        cells = " ".join(f"{'-' if g[k] is None else format(g[k], '.3g'):>20}" for k in keys)
        lines.append(f"{name:8} {g['trials']:>6} {cells}")
    return "\n".join(lines)


def plot_trace(doc: dict, out: Path) -> Path:
    """Three panels over the trial's policy steps: distances to the grasps, step sizes, and the
    cosine between the policy's and the expert's translations; closes marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = doc["steps"]
    steps = [r["step"] for r in rows]

    def series(key: str) -> list[float]:
        return [np.nan if r[key] is None else r[key] for r in rows]

    fig, (top, bottom, agreement) = plt.subplots(3, 1, figsize=(7.5, 7.0), sharex=True,
                                                 gridspec_kw={"height_ratios": (3, 2, 1.3)})
    for key, label in (("hand_to_grasp_m", "hand to nearest grasp"), ("goal_to_grasp_m", "goal head to nearest grasp"),
                       ("goal_to_expert_m", "goal head to the expert's grasp"), ("goal_ahead_m", "goal head ahead of the hand")):
        top.plot(steps, series(key), marker=".", label=label)
    top.set_ylabel("distance (m)")
    top.set_yscale("log")
    for key, label in (("policy_step_m", "policy"), ("expert_step_m", "expert from the same state")):
        bottom.plot(steps, series(key), marker=".", label=label)
    bottom.set_ylabel("translation per step (m)")
    agreement.plot(steps, series("step_cosine"), marker=".", color="tab:purple")
    agreement.set_ylim(-1.05, 1.05)
    agreement.set_ylabel("cos(policy, expert)")
    agreement.set_xlabel("policy step")
    panels = (top, bottom, agreement)
    for r in rows:
        if r["close"]:
            for ax in panels:
                ax.axvline(r["step"], color="k", lw=0.8, ls="--")
            top.annotate(r["close_reason"] or "close", (r["step"], top.get_ylim()[1]), fontsize=7, rotation=90,
                         va="top", ha="right")
    for ax in panels:
        ax.grid(alpha=0.3)
    for ax in (top, bottom):
        ax.legend(fontsize=7)
    trial = doc["trial"]
    top.set_title(f"{doc['policy']}: {trial['object']} / {trial['setting']} / repeat {trial['repeat']} "
                  f"(seed {trial['seed']}): {trial['outcome']}", fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

