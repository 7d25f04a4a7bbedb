"""Trial-by-trial comparison of two Trials JSON documents (``handover compare A.json B.json``).

Trials are matched by (object, setting, repeat, seed): the same trial in two modes, two
policies or two software versions. Pure: documents in, a summary out.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

KEY_FIELDS = ("object", "setting", "repeat", "seed")


@dataclasses.dataclass(frozen=True)
class Comparison:
    matched: int
    agree: int
    only_a: int
    only_b: int
    disagreements: list[dict]  # {"object", "setting", "repeat", "seed", "a", "b"}

    @property
    def agreement(self) -> float | None:
        return self.agree / self.matched if self.matched else None


def _key(trial: dict) -> tuple:
    return tuple(trial[f] for f in KEY_FIELDS)


def compare_trials(doc_a: dict, doc_b: dict) -> Comparison:
    a = {_key(t): t for t in doc_a["trials"]}
    b = {_key(t): t for t in doc_b["trials"]}
    common = sorted(a.keys() & b.keys())
    differ = [dict(zip(KEY_FIELDS, k), a=a[k]["outcome"], b=b[k]["outcome"]) for k in common
              if a[k]["outcome"] != b[k]["outcome"]]
    return Comparison(len(common), len(common) - len(differ), len(a.keys() - b.keys()), len(b.keys() - a.keys()),
                      differ)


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
    lines += [f"  {d['object']}/{d['setting']}/r{d['repeat']} (seed {d['seed']}): {d['a']} vs {d['b']}"
              for d in c.disagreements]
    return "\n".join(lines)
