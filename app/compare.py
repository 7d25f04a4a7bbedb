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

KEY_FIELDS = ("object", "setting", "repeat", "seed")


@dataclasses.dataclass(frozen=True)
class Comparison:
    matched: int
    agree: int
    only_a: int
    only_b: int
    disagreements: list[dict]  # {"object", "setting", "repeat", "seed", "a", "b"}
    success_a: int  # of the matched trials
    success_b: int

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


def _key(trial: dict) -> tuple:
    return tuple(trial[f] for f in KEY_FIELDS)


def compare_trials(doc_a: dict, doc_b: dict) -> Comparison:
    a = {_key(t): t for t in doc_a["trials"]}
    b = {_key(t): t for t in doc_b["trials"]}
    common = sorted(a.keys() & b.keys())
    differ = [dict(zip(KEY_FIELDS, k), a=a[k]["outcome"], b=b[k]["outcome"]) for k in common
              if a[k]["outcome"] != b[k]["outcome"]]
    return Comparison(len(common), len(common) - len(differ), len(a.keys() - b.keys()), len(b.keys() - a.keys()),
                      differ, sum(a[k]["outcome"] == "success" for k in common),
                      sum(b[k]["outcome"] == "success" for k in common))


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
        raise SystemExit(f"error: {path}: cannot read a Trials JSON document ({e})") from None
    if not isinstance(doc, dict) or not str(doc.get("schema", "")).startswith("handover.trials/"):
        raise SystemExit(f"error: {path}: field 'schema' must be 'handover.trials/1', got {doc.get('schema')!r}")
    return doc


def format_comparison(c: Comparison, name_a: str, name_b: str) -> str:
    lines = [f"{c.matched} trials in both; outcomes agree in {c.agree}"
             + (f" ({100 * c.agreement:.1f}%)" if c.matched else "")
             + f"; only in {name_a}: {c.only_a}, only in {name_b}: {c.only_b}"]
    if c.matched:
        lines.append(f"success {name_a} {100 * c.success_a / c.matched:.1f}%, {name_b} "
                     f"{100 * c.success_b / c.matched:.1f}%; success only in {name_a}: {c.success_only_a}, "
                     f"only in {name_b}: {c.success_only_b}; exact McNemar p = {c.mcnemar_p:.3f} (two-sided)")
    lines += [f"  {d['object']}/{d['setting']}/r{d['repeat']} (seed {d['seed']}): {d['a']} vs {d['b']}"
              for d in c.disagreements]
    return "\n".join(lines)
