"""Study figures (matplotlib, Agg backend, PNG): the object x setting success table (the
paper's systematic-evaluation table), time-to-handover distributions by setting, grasp
attempts, and a diverging stacked bar chart of Likert agreement per statement."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _order(values) -> list:
    return list(dict.fromkeys(values))


def success_table_figure(trials: Sequence[Mapping], path: Path) -> Path:
    """Heatmap of success rate per object (rows) x setting (columns), cells 'successes/n',
    with per-object and per-setting totals, as in the paper's Table 6."""
    objects, settings = _order(t["object"] for t in trials), _order(t["setting"] for t in trials)
    s = np.zeros((len(objects), len(settings)))
    n = np.zeros_like(s)
    for t in trials:
        i, j = objects.index(t["object"]), settings.index(t["setting"])
        n[i, j] += 1
        s[i, j] += t["outcome"] == "success"
    rate = np.divide(s, n, out=np.full_like(s, np.nan), where=n > 0)
    fig, ax = plt.subplots(figsize=(1.6 * len(settings) + 3.5, 0.45 * len(objects) + 1.8))
    im = ax.imshow(rate, cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
    for i in range(len(objects)):
        for j in range(len(settings)):
            ax.text(j, i, f"{int(s[i, j])}/{int(n[i, j])}" if n[i, j] else "-", ha="center", va="center", fontsize=9)
    row_tot = [f"{o}  ({s[i].sum() / n[i].sum():.0%})" if n[i].sum() else o for i, o in enumerate(objects)]
    col_tot = [f"{st}\n{s[:, j].sum() / n[:, j].sum():.0%}" if n[:, j].sum() else st for j, st in enumerate(settings)]
    ax.set_xticks(range(len(settings)), col_tot, fontsize=8)
    ax.set_yticks(range(len(objects)), row_tot, fontsize=8)
    total = f"{s.sum() / n.sum():.1%}" if n.sum() else "n/a"
    ax.set_title(f"Success by object and setting (overall {total}, n={int(n.sum())})", fontsize=10)
    fig.colorbar(im, ax=ax, fraction=0.04, label="success rate")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def time_distribution_figure(trials: Sequence[Mapping], path: Path) -> Path:
    """Box plot plus jittered points of time to handover (successful trials) per setting."""
    settings = _order(t["setting"] for t in trials)
    data = [[t["time_to_handover_s"] for t in trials if t["setting"] == st and t["outcome"] == "success"
             and t["time_to_handover_s"] is not None] for st in settings]
    fig, ax = plt.subplots(figsize=(1.3 * max(len(settings), 2) + 2, 3.6))
    if any(data):
        ax.boxplot([d if d else [np.nan] for d in data], showfliers=False)
        rng = np.random.default_rng(0)
        for j, d in enumerate(data, start=1):
            ax.scatter(j + rng.uniform(-0.12, 0.12, len(d)), d, s=14, alpha=0.7, color="tab:blue", zorder=3)
    else:
        ax.text(0.5, 0.5, "no successful trials", ha="center", va="center", transform=ax.transAxes)
    ax.set_xticks(range(1, len(settings) + 1), [f"{st}\n(n={len(d)})" for st, d in zip(settings, data)], fontsize=8)
    ax.set_ylabel("time to handover [s]")
    ax.set_title("Time to handover by setting (successful trials)", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def attempts_figure(trials: Sequence[Mapping], path: Path) -> Path:
    """Histogram of grasp attempts per trial, stacked by outcome (success / not)."""
    xs = [int(t["grasp_attempts"]) for t in trials]
    hi = max(xs + [1])
    bins = np.arange(-0.5, hi + 1.5)
    ok = [int(t["grasp_attempts"]) for t in trials if t["outcome"] == "success"]
    bad = [int(t["grasp_attempts"]) for t in trials if t["outcome"] != "success"]
    fig, ax = plt.subplots(figsize=(5, 3.4))
    ax.hist([ok, bad], bins=bins, stacked=True, label=["success", "other outcome"],
            color=["tab:green", "tab:red"], rwidth=0.85)
    ax.set_xticks(range(0, hi + 1))
    ax.set_xlabel("grasp attempts per trial")
    ax.set_ylabel("trials")
    ax.set_title(f"Grasp attempts (mean {np.mean(xs):.2f})" if xs else "Grasp attempts", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def likert_figure(likert: Sequence[Mapping], labels: Sequence[str], path: Path) -> Path:
    """Diverging stacked bars: per statement, the share of each answer, disagreement to the
    left of zero and agreement to the right, the neutral point split across zero."""
    rows = list(likert)[::-1]          # first statement on top
    points = max(int(r["scale"]) for r in rows)
    labels = list(labels) if len(labels) == points else [str(v) for v in range(1, points + 1)]
    colors = plt.get_cmap("RdBu")(np.linspace(0.1, 0.9, points))
    mid = (points + 1) / 2
    fig, ax = plt.subplots(figsize=(9, 0.5 * len(rows) + 1.8))
    for y, r in enumerate(rows):
        n = r["n"]
        shares = [r.get(f"count_{v}", 0) / n for v in range(1, points + 1)]
        left = -sum(shares[v - 1] for v in range(1, points + 1) if v < mid) - \
            (shares[int(mid) - 1] / 2 if mid == int(mid) else 0)
        for v, sh in enumerate(shares, start=1):
            ax.barh(y, sh, left=left, color=colors[v - 1], edgecolor="white", linewidth=0.5,
                    label=labels[v - 1] if y == 0 else None)
            left += sh
    ax.axvline(0, color="black", linewidth=0.8)
    ax.set_yticks(range(len(rows)),
                  [f"{r['text']}{' (R)' if r.get('reverse') else ''}  [n={r['n']}]" for r in rows], fontsize=8)
    ax.set_xlim(-1, 1)
    ax.set_xticks(np.linspace(-1, 1, 5), ["100%", "50%", "0", "50%", "100%"])
    ax.set_xlabel("share of answers (disagree | agree)")
    ax.set_title("Questionnaire agreement per statement ((R) reverse-coded in summaries)", fontsize=10)
    ax.legend(ncol=min(points, 7), fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.25), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def make_figures(trials: Sequence[Mapping], likert: Sequence[Mapping], questionnaire, out_dir: Path) -> dict[str, Path]:
    """All figures that the data allows; name -> PNG path."""
    out_dir = Path(out_dir)
    figs: dict[str, Path] = {}
    if trials:
        figs["success_by_object_setting"] = success_table_figure(trials, out_dir / "success_by_object_setting.png")
        figs["time_to_handover"] = time_distribution_figure(trials, out_dir / "time_to_handover.png")
        figs["grasp_attempts"] = attempts_figure(trials, out_dir / "grasp_attempts.png")
    if likert:
        figs["likert"] = likert_figure(likert, questionnaire.labels, out_dir / "likert.png")
    return figs
