"""``handover results``: docs/results.md, docs/ablation.md and the headline block of README.md,
generated from the result documents committed under results/.

Every figure the documents quote comes from a JSON file: a Trials JSON per policy
(``results/trials/<suite>/<policy>.json``, written by ``handover trials --suite ... --out``), the Ablation JSON
(``results/ablation.json``, ``handover ablation``) and a Bench JSON per bench
(``results/bench/<name>.json``, ``handover bench ... --out``). A document is recognised by its
``schema``, not by its folder. Each table is followed by the provenance of the documents behind
it (file, command line, seed, software version, machine), read from the documents themselves.
``write_results(root, check=True)`` writes nothing and names the documents that differ from what
the JSON gives; the test suite runs it on the committed tree.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from app.eval.ablation import ABLATION_SCHEMA, STATIC_NOTE, ablation_table, document_rows
from core.errors import InputError
from core.outcomes import FAILURES
from core.suite import HOUSEHOLD_OBJECTS, SETTINGS

RESULTS_DIR = "results"
RESULTS_DOC = "docs/results.md"
ABLATION_DOC = "docs/ablation.md"
README = "README.md"
BEGIN_MARKER = "<!-- results:headline -->"
END_MARKER = "<!-- /results:headline -->"

TRIALS_SCHEMA = "handover.trials/1"  # sim_handover.trial.batch writes it; read here without the batch runner
BENCH_SCHEMA = "handover.bench/1"  # app.bench.benches writes it; read here without the benches' imports


def repository_root() -> Path:
    """The checkout this package runs from: where results/, docs/ and README.md sit."""
    return Path(__file__).resolve().parents[2]


class ResultsError(InputError):
    """A result document that cannot be read or rendered, or a README whose headline markers are broken."""


@dataclasses.dataclass(frozen=True)
class ResultDoc:
    path: str  # relative to the repository root, with forward slashes
    doc: dict


@dataclasses.dataclass(frozen=True)
class Results:
    trials: list[ResultDoc]
    ablations: list[ResultDoc]
    benches: list[ResultDoc]


def load_results(root: Path) -> Results:
    """Every ``results/**/*.json`` under ``root``, sorted by path and grouped by schema."""
    folder = root / RESULTS_DIR
    files = sorted(folder.rglob("*.json")) if folder.is_dir() else []
    if not files:
        raise ResultsError(f"no result documents (*.json) under {folder}")
    groups: dict[str, list[ResultDoc]] = {TRIALS_SCHEMA: [], ABLATION_SCHEMA: [], BENCH_SCHEMA: []}
    for file in files:
        rel = file.relative_to(root).as_posix()
        try:
            doc = json.loads(file.read_text())
        except (OSError, ValueError) as e:
            raise ResultsError(f"{rel}: not readable as JSON ({e})") from None
        schema = doc.get("schema") if isinstance(doc, dict) else None
        if schema not in groups:
            raise ResultsError(f"{rel}: unknown schema {schema!r}; expected one of {', '.join(groups)}")
        groups[schema].append(ResultDoc(rel, doc))
    return Results(groups[TRIALS_SCHEMA], groups[ABLATION_SCHEMA], groups[BENCH_SCHEMA])


# --- formatting -------------------------------------------------------------------------------

def _missing(v) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def pct(v: float | None) -> str:
    return "n/a" if _missing(v) else f"{v:.1%}"


def fixed(v: float | None, digits: int = 2) -> str:
    return "n/a" if _missing(v) else f"{v:.{digits}f}"


def figure(v: float | None) -> str:
    """A measured figure at four significant digits (whole numbers from 1000 on)."""
    if _missing(v):
        return "n/a"
    return f"{v:.0f}" if abs(v) >= 1000 else f"{v:.4g}"


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _code(text: str | None) -> str:
    return f"`{text}`" if text else "n/a"


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(_cell(c) for c in cells) + " |"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return [_row(header), "|" + "---|" * len(header), *(_row(r) for r in rows)]


def _link(rel: str, prefix: str) -> str:
    return f"[{rel}]({prefix}{rel})"


def repo_path(path: str | None) -> str | None:
    """A checkpoint path as the repository names it (``checkpoints/...``), whatever folder the
    clone that ran the trials sat in."""
    if not path:
        return path
    parts = Path(path).parts
    if "checkpoints" in parts:
        i = len(parts) - 1 - parts[::-1].index("checkpoints")
        return Path(*parts[i:]).as_posix()
    return path


def provenance_table(docs: list[ResultDoc], prefix: str) -> list[str]:
    """One line per document: its file and the command line, seed, software version and machine it records."""
    rows = [[_link(d.path, prefix), _code(d.doc.get("command")), str(d.doc.get("seed", "n/a")),
             _code(d.doc.get("version")), d.doc.get("machine") or "n/a"] for d in docs]
    return ["Provenance:", "", *_table(["file", "command", "seed", "version", "machine"], rows)]


# --- trials -----------------------------------------------------------------------------------

def is_paper_suite(doc: dict) -> bool:
    """Every library object in every setting (``--objects all --settings all``)."""
    trials = doc.get("trials") or []
    return ({t["object"] for t in trials} == set(HOUSEHOLD_OBJECTS)
            and {t["setting"] for t in trials} == set(SETTINGS))


def trials_figures(doc: dict) -> dict:
    """The headline figures of one Trials JSON document (its ``summary``)."""
    s = doc["summary"]
    return {"n": s["n"], "success": s["success_rate"], **{f: s["failure_rates"][f] for f in FAILURES},
            "error": s.get("error_rate"), "time_to_handover_s": s["mean_time_to_handover_s"],
            "grasp_attempts": s["mean_grasp_attempts"]}


def trials_table(docs: list[ResultDoc], prefix: str) -> list[str]:
    header = ["policy", "checkpoint", "mode", "trials", "success", *(f.replace("_", " ") for f in FAILURES),
              "error", "time to handover (s)", "grasp attempts", "source"]
    rows = []
    for d in docs:
        f = trials_figures(d.doc)
        rows.append([_code(d.doc.get("policy")), _code(repo_path(d.doc.get("checkpoint"))), d.doc.get("mode", "n/a"),
                     str(f["n"]), pct(f["success"]), *(pct(f[k]) for k in FAILURES), pct(f["error"]),
                     fixed(f["time_to_handover_s"]), fixed(f["grasp_attempts"]), _link(d.path, prefix)])
    return _table(header, rows)


TRIALS_NOTE = ("Outcome rates are fractions of all trials; a trial can carry more than one failure kind. "
               "Time to handover: the mean over successful trials, from the start of robot motion. "
               "Grasp attempts: the mean over all trials.")


SUITE_ORDER = ("paper", "generalization", "faults", "validation")  # sim_handover/suites.py, read here without it
SUITE_NOTES = {
    "paper": "Every library object in every setting, 3 repeats (`--suite paper`, or `--objects all --settings all`).",
    "generalization": "The held-out generated objects x one held-out generated motion of each family "
                      "(`--suite generalization`): shapes and motions no training run draws.",
    "faults": "The paper suite with 20% of the camera's frames dropped and the rest 100 ms late (`--suite faults`).",
    "validation": "Generated objects and motions from the validation seeds (`--suite validation`).",
}


def suite_of(doc: dict) -> str | None:
    """The named suite a Trials JSON ran (older documents name none: the paper suite by its trials)."""
    return doc.get("suite") or ("paper" if is_paper_suite(doc) else None)


def by_suite(results: Results) -> dict[str, list[ResultDoc]]:
    groups = {name: [d for d in results.trials if suite_of(d.doc) == name] for name in SUITE_ORDER}
    return {name: docs for name, docs in groups.items() if docs}


def _refused_note(doc: dict) -> str:
    n = len(doc.get("refused") or {})
    return f", {n} object{'s' if n != 1 else ''} refused" if n else ""


def refused_lines(docs: list[ResultDoc]) -> list[str]:
    """The objects a suite's runs refused before their trials (no grip leaves a grasp), with why."""
    refused = {name: reason for d in docs for name, reason in (d.doc.get("refused") or {}).items()}
    if not refused:
        return []
    return ["Refused before the trials, so outside the trial counts above:", "",
            *(f"- `{name}`: {reason}" for name, reason in sorted(refused.items())), ""]


def headline_table(results: Results, prefix: str, named_only: bool = False) -> list[str]:
    """Each policy's success on each named suite, every cell linked to its Trials JSON; empty
    without suite runs. ``named_only``: only the policies `--policy` takes by name (no
    checkpoint paths), as README.md shows them."""
    suites = by_suite(results)
    if named_only:
        suites = {name: kept for name, docs in suites.items()
                  if (kept := [d for d in docs if "/" not in str(d.doc.get("policy"))])}
    if not suites:
        return []
    policies = list(dict.fromkeys((d.doc.get("policy"), d.doc.get("checkpoint")) for docs in suites.values()
                                  for d in docs))
    rows = []
    for policy, checkpoint in policies:
        cells = []
        for docs in suites.values():
            mine = [d for d in docs if (d.doc.get("policy"), d.doc.get("checkpoint")) == (policy, checkpoint)]
            cells.append(" ".join(f"[{pct(d.doc['summary']['success_rate'])}]({prefix}{d.path}) of {d.doc['summary']['n']}"
                                  + _refused_note(d.doc) for d in mine) or "n/a")
        rows.append([_code(policy), _code(repo_path(checkpoint)), *cells])
    return _table(["policy", "checkpoint", *suites], rows)


# --- ablation and benches ---------------------------------------------------------------------

def _names(chosen: list[str], vocabulary: tuple[str, ...]) -> str:
    return "all" if set(chosen) == set(vocabulary) else ", ".join(chosen)


def ablation_lines(d: ResultDoc, prefix: str) -> list[str]:
    doc = d.doc
    try:
        rows = document_rows(doc)
    except (InputError, KeyError) as e:
        raise ResultsError(f"{d.path}: {e}") from None
    n = len(doc["objects"]) * len(doc["settings"]) * doc["repeats"]
    suite = doc.get("suite")
    objects = f"the `{suite}` suite's" if suite else _names(doc["objects"], HOUSEHOLD_OBJECTS)
    settings = f"the `{suite}` suite's" if suite else _names(doc["settings"], SETTINGS)
    trials = _table(["trials per row", "objects", "settings", "repeats", "seed", "mode"],
                    [[str(n) + _refused_note(doc), objects, settings, str(doc["repeats"]), str(doc["seed"]), doc["mode"]]])
    return [*trials, "", *ablation_table(rows), "", STATIC_NOTE, "", *refused_lines([d]),
            *provenance_table([d], prefix)]


def bench_lines(d: ResultDoc, prefix: str) -> list[str]:
    """The figures of one Bench JSON document: median and p99 with their unit (and the RMSE where
    a figure has one); entries that are not a distribution are left out."""
    figures = {name: r for name, r in d.doc.get("results", {}).items() if isinstance(r, dict) and "median" in r}
    with_rmse = any("rmse" in r for r in figures.values())
    header = ["figure", "median", "p99", *(["rmse"] if with_rmse else []), "unit", "n", "what"]
    rows = [[f"`{name}`", figure(r["median"]), figure(r.get("p99")),
             *([figure(r.get("rmse"))] if with_rmse else []), r.get("unit", ""), str(r.get("n", "n/a")),
             r.get("note") or r.get("what") or ""] for name, r in figures.items()]
    return [*_table(header, rows), "", *provenance_table([d], prefix)]


# --- documents --------------------------------------------------------------------------------

GENERATED = "<!-- generated by `handover results` from results/**/*.json: edit those, not this file -->"
INTRO = ("Every figure on this page is read from a result document committed under [`results/`](../results/); "
         "`handover results` writes this page and `handover results --check` reports where it and the documents "
         "disagree. Each table is followed by the command line, seed, software version and machine its "
         "documents record.")
HEADLINE_NOTE = ("Success on each named suite (sim_handover/suites.py), lock-step with the safety layer unless "
                 "a suite's table says otherwise; each cell links the Trials JSON it comes from.")


def results_markdown(results: Results) -> str:
    """docs/results.md."""
    prefix = "../"
    lines = ["# Results", "", GENERATED, "", INTRO, ""]
    headline = headline_table(results, prefix)
    if headline:
        lines += ["## Headline: the named suites", "", HEADLINE_NOTE, "", *headline, ""]
    for name, docs in by_suite(results).items():
        lines += [f"## Suite: {name}", "", SUITE_NOTES[name], "", *trials_table(docs, prefix), "", TRIALS_NOTE, "",
                  *refused_lines(docs), *provenance_table(docs, prefix), ""]
    others = [d for d in results.trials if suite_of(d.doc) is None]
    if others:
        lines += ["## Other trial runs", "", *trials_table(others, prefix), "", TRIALS_NOTE, "",
                  *provenance_table(others, prefix), ""]
    if results.ablations:
        lines += ["## Ablation", "", f"Every row on the very same trials: [{Path(ABLATION_DOC).name}]({Path(ABLATION_DOC).name}).", ""]
    if results.benches:
        lines += ["## Benchmarks", ""]
        for d in results.benches:
            lines += [f"### {Path(d.path).stem}", "", *bench_lines(d, prefix), ""]
    return "\n".join(lines).rstrip("\n") + "\n"


ABLATION_INTRO = ("The paper's ablation questions asked of this project's policies: what imitation alone gives (BC), "
                  "what the learner's own states add (DAgger), what the goal-auxiliary task and the actor-critic "
                  "phase add, and what the hand points are worth. Every row of a table runs the very same trials "
                  "(objects, motions, seeds and camera), so two rows differ only by their policy. Each row's "
                  "recipe and provenance sit beside its checkpoint (`recipe.toml`, `provenance.json`). "
                  "The interval is the 95% Wilson score interval of the row's success rate; "
                  "`handover compare` on two rows' Trials JSON gives the paired (McNemar) test.")


def _ablation_title(d: ResultDoc) -> str:
    suite = d.doc.get("suite")
    if suite:
        return f"The `{suite}` suite"
    if set(d.doc["objects"]) == set(HOUSEHOLD_OBJECTS) and set(d.doc["settings"]) == set(SETTINGS):
        return "The library objects in the paper's settings"
    return Path(d.path).stem


def ablation_markdown(results: Results) -> str:
    """docs/ablation.md: one section per Ablation JSON, in path order."""
    prefix = "../"
    lines = ["# Ablation", "", GENERATED, "", ABLATION_INTRO, ""]
    for d in results.ablations:
        lines += [f"## {_ablation_title(d)}", "", *ablation_lines(d, prefix), ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def readme_block(results: Results) -> str:
    """What README.md holds between its headline markers (links relative to the repository root)."""
    body = headline_table(results, "", named_only=True) or ["No suite trial runs under results/ yet."]
    more = (f"Every suite's full table (checkpoints named by path too), commands, seeds, software and machines, "
            f"and the benchmarks: [docs/results.md]({RESULTS_DOC}); the ablation: [docs/ablation.md]({ABLATION_DOC}).")
    return "\n".join([BEGIN_MARKER, *body, "", more, END_MARKER])


def replace_block(text: str, block: str) -> str | None:
    """``text`` with the lines from the begin marker to the end marker replaced by ``block`` (None
    without markers)."""
    lines = text.split("\n")
    begins = [i for i, line in enumerate(lines) if line.strip() == BEGIN_MARKER]
    ends = [i for i, line in enumerate(lines) if line.strip() == END_MARKER]
    if not begins and not ends:
        return None
    if len(begins) != 1 or len(ends) != 1 or ends[0] < begins[0]:
        raise ResultsError(f"{README}: expected one {BEGIN_MARKER} line followed by one {END_MARKER} line")
    return "\n".join([*lines[:begins[0]], block, *lines[ends[0] + 1:]])


def _first_difference(found: str, expected: str) -> str:
    a, b = found.splitlines(), expected.splitlines()
    for i, (x, y) in enumerate(zip(a, b)):
        if x != y:
            return f"line {i + 1}: has {x!r}, the JSON gives {y!r}"
    return f"has {len(a)} lines, the JSON gives {len(b)}"


def write_results(root: Path, check: bool) -> list[str]:
    """Render docs/results.md, docs/ablation.md (when results/ holds an Ablation JSON) and
    README.md's headline block from ``root``/results/**/*.json.

    Returns one line per document that differed from what the JSON gives (empty: all agree).
    ``check``: write nothing, only report; otherwise rewrite what differed. README.md is left
    alone when it has no headline markers. Raises ``ResultsError`` for an unreadable document
    or broken markers."""
    results = load_results(root)
    expected = {RESULTS_DOC: results_markdown(results)}
    if results.ablations:
        expected[ABLATION_DOC] = ablation_markdown(results)
    readme = root / README
    if readme.is_file():
        updated = replace_block(readme.read_text(), readme_block(results))
        if updated is not None:
            expected[README] = updated
    report = []
    for rel, text in expected.items():
        path = root / rel
        found = path.read_text() if path.is_file() else None
        if found == text:
            continue
        what = "the results:headline block" if rel == README else "the page"
        if found is None:
            report.append(f"{rel}: missing" if check else f"{rel}: written")
        elif check:
            report.append(f"{rel}: {what} differs from results/ ({_first_difference(found, text)})")
        else:
            report.append(f"{rel}: {what} rewritten from results/")
        if not check:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    return report
