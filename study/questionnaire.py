"""Questionnaire configuration (TOML): Likert statements and their answer scale.

File layout::

    [scale]
    points = 7                      # integer >= 2
    labels = ["Strongly disagree", ..., "Strongly agree"]   # optional, `points` strings

    [[statements]]
    id = "fluent"                   # unique, non-empty
    text = "The robot and I worked fluently together."
    construct = "fluency"           # fluency | safety | awareness | trust
    reverse = false                 # optional: negatively worded, reverse-coded in summaries

:func:`load_questionnaire` reads and checks a file (the default set,
``study/default_questionnaire.toml``, when none is given); every error is a
:class:`QuestionnaireError` naming the file and the field.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

from core.errors import ConfigError

CONSTRUCTS = ("fluency", "safety", "awareness", "trust")
DEFAULT_QUESTIONNAIRE = Path(__file__).with_name("default_questionnaire.toml")


class QuestionnaireError(ConfigError, ValueError):
    """A questionnaire file that cannot be used; the message names the file and field."""


@dataclasses.dataclass(frozen=True)
class Statement:
    id: str
    text: str
    construct: str
    reverse: bool = False


@dataclasses.dataclass(frozen=True)
class Questionnaire:
    statements: tuple[Statement, ...]
    points: int
    labels: tuple[str, ...]
    source: str = ""

    @property
    def reverse_ids(self) -> tuple[str, ...]:
        return tuple(s.id for s in self.statements if s.reverse)

    def statement(self, statement_id: str) -> Statement | None:
        return next((s for s in self.statements if s.id == statement_id), None)


def _default_labels(points: int) -> tuple[str, ...]:
    if points == 7:
        return ("Strongly disagree", "Disagree", "Somewhat disagree", "Neutral",
                "Somewhat agree", "Agree", "Strongly agree")
    if points == 5:
        return ("Strongly disagree", "Disagree", "Neutral", "Agree", "Strongly agree")
    return tuple(str(i) for i in range(1, points + 1))


def parse_questionnaire(data: dict, source: str = "<questionnaire>") -> Questionnaire:
    """A :class:`Questionnaire` from parsed TOML ``data``; ``source`` names it in errors."""
    def err(field: str, expected: str, got) -> QuestionnaireError:
        return QuestionnaireError(f"{source}: field {field!r}: expected {expected}, got {got!r}")

    if not isinstance(data, dict):
        raise err("<root>", "a table", data)
    unknown = set(data) - {"scale", "statements"}
    if unknown:
        raise QuestionnaireError(f"{source}: unknown top-level keys {sorted(unknown)}; expected 'scale' and 'statements'")
    scale = data.get("scale")
    if not isinstance(scale, dict):
        raise err("scale", "a [scale] table with 'points'", scale)
    unknown = set(scale) - {"points", "labels"}
    if unknown:
        raise QuestionnaireError(f"{source}: unknown keys {sorted(unknown)} in [scale]; expected 'points', 'labels'")
    points = scale.get("points")
    if isinstance(points, bool) or not isinstance(points, int) or points < 2:
        raise err("scale.points", "an integer >= 2", points)
    labels = scale.get("labels")
    if labels is None:
        labels = _default_labels(points)
    elif not isinstance(labels, list) or len(labels) != points or \
            not all(isinstance(x, str) and x for x in labels):
        raise err("scale.labels", f"a list of {points} non-empty strings (one per scale point)", labels)
    statements = data.get("statements")
    if not isinstance(statements, list) or not statements:
        raise err("statements", "a non-empty array of [[statements]] tables", statements)
    out, seen = [], set()
    for i, st in enumerate(statements):
        where = f"statements[{i}]"
        if not isinstance(st, dict):
            raise err(where, "a table", st)
        unknown = set(st) - {"id", "text", "construct", "reverse"}
        if unknown:
            raise QuestionnaireError(f"{source}: unknown keys {sorted(unknown)} in {where}; "
                                     "expected 'id', 'text', 'construct', 'reverse'")
        for key in ("id", "text"):
            v = st.get(key)
            if not isinstance(v, str) or not v.strip():
                raise err(f"{where}.{key}", "a non-empty string", v)
        if st["id"] in seen:
            raise err(f"{where}.id", "a unique statement id", st["id"])
        seen.add(st["id"])
        construct = st.get("construct")
        if construct not in CONSTRUCTS:
            raise err(f"{where}.construct", f"one of {list(CONSTRUCTS)}", construct)
        reverse = st.get("reverse", False)
        if not isinstance(reverse, bool):
            raise err(f"{where}.reverse", "true or false", reverse)
        out.append(Statement(st["id"], st["text"].strip(), construct, reverse))
    return Questionnaire(tuple(out), points, tuple(labels), source)


def load_questionnaire(path: str | Path | None = None) -> Questionnaire:
    """Load and check a questionnaire TOML file (default: the shipped default set)."""
    path = Path(path) if path is not None else DEFAULT_QUESTIONNAIRE
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise QuestionnaireError(f"{path}: cannot read questionnaire file: {e.strerror or e}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise QuestionnaireError(f"{path}: not valid TOML: {e}") from None
    return parse_questionnaire(data, str(path))
