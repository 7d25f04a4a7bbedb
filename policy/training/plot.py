"""Training curves from a run's metrics.jsonl: losses, rollout and validation success, goal error per iteration."""

from __future__ import annotations

import json
from pathlib import Path


def read_metrics(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


# (title, metrics, log scale)
PANELS = (("losses", ("bc_loss", "heldout_bc_loss", "goal_loss", "critic_loss"), True),
          ("success (bc rollouts: the DART expert)", ("success", "validation_success"), False),
          ("goal error (m)", ("goal_error_m",), False),
          ("actor gradient norm per term (td3)", ("actor_bc_grad_norm", "actor_q_grad_norm"), True),
          ("critic (td3)", ("td_error", "critic_goal_error_m"), True),
          ("Q1: expert's and actor's actions (td3)", ("q_expert", "q_actor"), False))
COLUMNS = 3  # panels per row of the figure


def panels_with_data(rows: list[dict]) -> list[tuple]:
    """The panels to draw: the losses always, the others only where a row has one of their
    metrics (a run without td3 has no gradient norms, and an empty panel says nothing)."""
    return [PANELS[0]] + [p for p in PANELS[1:] if any(r.get(k) is not None for r in rows for k in p[1])]


def plot_training(metrics_path: Path, out_path: Path) -> Path:
    """Write a PNG of the curves (matplotlib, no display); returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics_path)
    panels = panels_with_data(rows)
    rows_n, cols_n = -(-len(panels) // COLUMNS), min(len(panels), COLUMNS)
    fig, grid = plt.subplots(rows_n, cols_n, figsize=(4.2 * cols_n, 3.2 * rows_n), squeeze=False)
    for ax in grid.flat[len(panels):]:
        ax.set_visible(False)
    axes = grid.flat[: len(panels)]
    for ax, (title, keys, log) in zip(axes, panels):
        for key in keys:
            pts = [(r["iteration"], r[key]) for r in rows if r.get(key) is not None]
            if pts:
                ax.plot(*zip(*pts), marker=".", label=key)
        ax.set_title(title)
        ax.set_xlabel("iteration")
        if log:
            ax.set_yscale("log")
        if ax.lines:
            ax.legend(fontsize=7)
    # shade the phases so the curves read against the schedule
    for ax in axes:
        for phase, colour in (("dagger", "#eef"), ("td3", "#efe"), ("hindsight", "#fee")):
            its = [r["iteration"] for r in rows if r.get("phase") == phase]
            if its:
                ax.axvspan(min(its) - 0.5, max(its) + 0.5, color=colour, zorder=0)
    fig.tight_layout()
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(out_path)
    return out_path
