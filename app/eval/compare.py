"""Trial-by-trial comparison of two Trials JSON documents (``handover compare A.json B.json``).

Trials are matched by (object, setting, repeat, seed): the same trial in two modes, two
policies or two software versions. Pure: documents in, a summary out.

Two policies on the same scenes differ in success only through the trials that one of them
wins and the other loses; the exact McNemar test asks how likely a split of those at least this
uneven is when neither policy is better (150 trials at 85% success carry a binomial standard
error of about 3 points, so single-run differences of that size say little).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from core.errors import InputError
from core.outcomes import joint_peak, over_limit

KEY_FIELDS = ("object", "setting", "repeat", "seed")
PLOT_FLOOR = 0.2  # a trial the arm hardly moved in (a stop at once) would stretch the log axes


@dataclasses.dataclass(frozen=True)
class Comparison:
    matched: int
    agree: int
    only_a: int
    only_b: int
    disagreements: list[dict]  # {"object", "setting", "repeat", "seed", "a", "b"}
    success_a: int  # of the matched trials
    success_b: int
    # the matched trials' measured joint peaks (largest fraction of a rated limit), where both
    # records have them: (object, setting, repeat, seed, peak in a, peak in b)
    joint_peaks: list[tuple] = dataclasses.field(default_factory=list)

    @property
    def agreement(self) -> float | None:
        return self.agree / self.matched if self.matched else None

    @property
    def success_only_a(self) -> int:
        return sum(d["a"] == "success" for d in self.disagreements)

    @property
    def success_only_b(self) -> int:
        return sum(d["b"] == "success" for d in self.disagreements)

    @property
    def mcnemar_p(self) -> float:
        return mcnemar_exact_p(self.success_only_a, self.success_only_b)


def mcnemar_exact_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: the chance, with each discordant trial a fair coin, of a
    split at least as uneven as ``only_a`` against ``only_b``."""
    n = only_a + only_b
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2**n
    return min(1.0, 2 * tail)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95% at the default ``z``): unlike the normal
    approximation it stays inside [0, 1] and keeps its coverage near 0% and 100%."""
    if n <= 0:
        raise ValueError(f"wilson_interval: n must be positive, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: successes must lie in [0, {n}], got {successes}")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def _key(trial: dict) -> tuple:
    return tuple(trial[f] for f in KEY_FIELDS)


def compare_trials(doc_a: dict, doc_b: dict) -> Comparison:
    a = {_key(t): t for t in doc_a["trials"]}
    b = {_key(t): t for t in doc_b["trials"]}
    common = sorted(a.keys() & b.keys())
    differ = [dict(zip(KEY_FIELDS, k), a=a[k]["outcome"], b=b[k]["outcome"]) for k in common
              if a[k]["outcome"] != b[k]["outcome"]]
    peaks = [(*k, joint_peak(a[k]), joint_peak(b[k])) for k in common]
    return Comparison(len(common), len(common) - len(differ), len(a.keys() - b.keys()), len(b.keys() - a.keys()),
                      differ, sum(a[k]["outcome"] == "success" for k in common),
                      sum(b[k]["outcome"] == "success" for k in common),
                      [row for row in peaks if row[-2] is not None and row[-1] is not None])


def machine_note(doc_a: dict, doc_b: dict, name_a: str, name_b: str) -> str | None:
    """A warning when the two documents record different machines: the same trials' outcomes
    differ across CPU types (float rounding in the policy, amplified by the trials), so part of
    any difference is the machine's, not the policies'."""
    machine_a, machine_b = doc_a.get("machine"), doc_b.get("machine")
    if machine_a is None or machine_b is None or machine_a == machine_b:
        return None
    return (f"note: {name_a} ran on {machine_a}, {name_b} on {machine_b}; outcomes of the same trials "
            "differ across CPU types, so compare policies on one machine")


def load_trials_document(path: Path) -> dict:
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: cannot read a Trials JSON document ({e})") from None
    if not isinstance(doc, dict) or not str(doc.get("schema", "")).startswith("handover.trials/"):
        raise InputError(f"{path}: field 'schema' must be 'handover.trials/1', got {doc.get('schema')!r}")
    return doc


def format_comparison(c: Comparison, name_a: str, name_b: str) -> str:
    lines = [f"{c.matched} trials in both; outcomes agree in {c.agree}"
             + (f" ({100 * c.agreement:.1f}%)" if c.matched else "")
             + f"; only in {name_a}: {c.only_a}, only in {name_b}: {c.only_b}"]
    if c.matched:
        lines.append(f"success {name_a} {100 * c.success_a / c.matched:.1f}%, {name_b} "
                     f"{100 * c.success_b / c.matched:.1f}%; success only in {name_a}: {c.success_only_a}, "
                     f"only in {name_b}: {c.success_only_b}; exact McNemar p = {c.mcnemar_p:.3f} (two-sided)")
    if c.joint_peaks:
        def over(peaks: list[float]) -> str:
            return f"{sum(map(over_limit, peaks))} (largest {max(peaks):.2f})"
        lines.append(f"measured joint figures over a rated limit, of {len(c.joint_peaks)} trials with them: "
                     f"{name_a} {over([r[-2] for r in c.joint_peaks])}, {name_b} {over([r[-1] for r in c.joint_peaks])}")
    lines += [f"  {d['object']}/{d['setting']}/r{d['repeat']} (seed {d['seed']}): {d['a']} vs {d['b']}"
              for d in c.disagreements]
    return "\n".join(lines)


def plot_joint_peaks(c: Comparison, name_a: str, name_b: str, out: Path) -> Path:
    """Each matched trial's measured joint peak in one document against the other (log axes),
    the rated limit drawn on both: a trial above the diagonal went further toward a limit in b."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FixedLocator, FormatStrFormatter, NullFormatter

    if not c.joint_peaks:
        raise InputError("no trial in both documents has its joint figures (run with the safety layer on)")
    a = [r[-2] for r in c.joint_peaks]
    b = [r[-1] for r in c.joint_peaks]
    low, high = PLOT_FLOOR, max(max(a + b) * 1.25, 1.5)
    fig, ax = plt.subplots(figsize=(5.5, 5.2))
    ax.scatter([max(x, low) for x in a], [max(y, low) for y in b], s=14, alpha=0.6, color="tab:blue", edgecolors="none")
    ax.plot([low, high], [low, high], color="0.6", lw=0.8, ls=":")
    ax.axvline(1.0, color="tab:red", lw=1.0)
    ax.axhline(1.0, color="tab:red", lw=1.0)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(low, high)
    ax.set_ylim(low, high)
    ticks = [t for t in (0.2, 0.5, 1, 2, 5, 10, 20, 50, 100) if low <= t <= high]
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_locator(FixedLocator(ticks))
        axis.set_major_formatter(FormatStrFormatter("%g"))
        axis.set_minor_formatter(NullFormatter())
    ax.set_xlabel(f"{name_a}: {sum(map(over_limit, a))} of {len(a)} trials over a limit")
    ax.set_ylabel(f"{name_b}: {sum(map(over_limit, b))} of {len(b)} trials over a limit")
    ax.set_title("each trial's measured joint peak, fraction of the rated limit\n"
                 f"(velocity, acceleration or jerk; red: the limit; below {PLOT_FLOOR} drawn at it)", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
