"""docs/results.md, docs/ablation.md and README's headline block are generated from the result JSON under results/:
the generator's tables carry the documents' numbers and provenance, --check notices a changed
number, and the committed documents equal what the committed JSON gives."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.eval.ablation import ablation_document, row_summary
from app.eval.compare import wilson_interval
from app.eval.results import (
    ABLATION_DOC,
    BEGIN_MARKER,
    BENCH_SCHEMA,
    END_MARKER,
    RESULTS_DOC,
    TRIALS_SCHEMA,
    ResultsError,
    repository_root,
    write_results,
)
from core.errors import InputError
from core.outcomes import summarize
from core.suite import HOUSEHOLD_OBJECTS, SETTINGS

ROOT = Path(__file__).resolve().parents[2]
STRONG = ("success", "success", "drop", "success", "hand_contact", "timeout", "success")
WEAK = ("success", "drop", "drop", "hand_contact", "timeout")


def _trial(obj: str, setting: str, i: int, cycle: tuple[str, ...]) -> dict:
    outcome = cycle[i % len(cycle)]
    return {"object": obj, "setting": setting, "repeat": 0, "seed": i, "outcome": outcome,
            "failures": [] if outcome == "success" else [outcome],
            "time_to_handover_s": 3.0 + 0.37 * (i % 5) if outcome == "success" else None,
            "grasp_attempts": 1 + i % 3}


def _trials_doc(policy: str, cycle: tuple[str, ...], objects=HOUSEHOLD_OBJECTS, settings=SETTINGS, machine="CPU A, 4 cores") -> dict:
    trials = [_trial(o, s, i, cycle) for i, (o, s) in enumerate((o, s) for o in objects for s in settings)]
    return {"schema": TRIALS_SCHEMA, "policy": policy, "checkpoint": None, "version": "1.0+gabc", "seed": 0,
            "mode": "lockstep", "config": {}, "machine": machine,
            "command": f"handover trials --policy {policy} --out results/trials/{policy}.json",
            "trials": trials, "summary": summarize(trials)}


def _bench_doc() -> dict:
    return {"schema": BENCH_SCHEMA, "command": "handover bench policy --out results/bench/policy.json", "seed": 0,
            "version": "1.0+gabc", "machine": "CPU B, 16 cores",
            "results": {"policy_actor_inference_ms": {"median": 4.3912, "p95": 5.0, "p99": 6.2817, "n": 200, "unit": "ms"},
                        "tracking_error_static_m": {"median": 0.00412, "p95": 0.01, "p99": 0.0153, "rmse": 0.0061,
                                                    "n": 90, "unit": "m"},
                        "not_a_distribution": 3}}


def _write(path: Path, doc: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1))


@pytest.fixture
def tree(tmp_path):
    """A repository root with two paper-suite runs, one smaller run, an ablation, a bench and a
    README with headline markers."""
    _write(tmp_path / "results/trials/expert.json", _trials_doc("expert", STRONG))
    _write(tmp_path / "results/trials/servo.json", _trials_doc("servo", WEAK, machine="CPU C, 2 cores"))
    _write(tmp_path / "results/trials/pen_only.json", _trials_doc("expert", WEAK, objects=("pen",), settings=("left",)))
    rows = [(label, policy, None, row_summary(_trials_doc(policy, cycle))) for label, policy, cycle in
            (("servo", "servo", WEAK), ("privileged", "expert", STRONG))]
    _write(tmp_path / "results/ablation.json",
           ablation_document(rows, command="handover ablation --repeats 1 --out results/ablation.json", seed=0,
                             version="1.0+gabc", machine="CPU D, 8 cores", objects=list(HOUSEHOLD_OBJECTS),
                             settings=list(SETTINGS), repeats=1, mode="lockstep", config={}))
    _write(tmp_path / "results/bench/policy.json", _bench_doc())
    (tmp_path / "README.md").write_text(f"# project\n\n{BEGIN_MARKER}\nstale\n{END_MARKER}\n\n## Layout\n")
    return tmp_path


def _table_rows(text: str, first_header: str) -> list[dict]:
    """The rows of the first Markdown table whose first header cell is ``first_header``, as dicts."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"| {first_header} |"))
    header = [c.strip() for c in lines[start].strip("|").split(" | ")]
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append(dict(zip(header, (c.strip() for c in line.strip().strip("|").split(" | ")))))
    return rows


def _section(text: str, title: str) -> str:
    return text.split(f"## {title}", 1)[1].split("\n## ", 1)[0]


def _pct(cell: str) -> float:
    return float(cell.rstrip("%")) / 100


def test_the_paper_suite_table_carries_each_run_and_its_provenance(tree):
    assert write_results(tree, check=False) == ["docs/results.md: written", "docs/ablation.md: written",
                                                "README.md: the results:headline block rewritten from results/"]
    page = (tree / RESULTS_DOC).read_text()
    headline = _section(page, "Suite: paper")
    rows = _table_rows(headline, "policy")
    assert [r["source"] for r in rows] == ["[results/trials/expert.json](../results/trials/expert.json)",
                                          "[results/trials/servo.json](../results/trials/servo.json)"]
    for row, name in zip(rows, ("expert", "servo")):
        s = json.loads((tree / f"results/trials/{name}.json").read_text())["summary"]
        assert int(row["trials"]) == s["n"] == len(HOUSEHOLD_OBJECTS) * len(SETTINGS)
        assert _pct(row["success"]) == pytest.approx(s["success_rate"], abs=5e-4)
        for kind in ("hand_contact", "drop", "timeout"):
            assert _pct(row[kind.replace("_", " ")]) == pytest.approx(s["failure_rates"][kind], abs=5e-4)
        assert float(row["time to handover (s)"]) == pytest.approx(s["mean_time_to_handover_s"], abs=5e-3)
        assert float(row["grasp attempts"]) == pytest.approx(s["mean_grasp_attempts"], abs=5e-3)
    assert rows[0]["success"] != rows[1]["success"]  # the two made-up runs differ, so the rows are not swapped
    provenance = {r["file"]: r for r in _table_rows(headline, "file")}
    servo = provenance["[results/trials/servo.json](../results/trials/servo.json)"]
    assert servo["machine"] == "CPU C, 2 cores" and servo["seed"] == "0"
    assert servo["command"] == "`handover trials --policy servo --out results/trials/servo.json`"
    # the run on one object and one setting is not the paper suite
    assert "pen_only" not in headline and "pen_only.json" in _section(page, "Other trial runs")


def test_objects_a_suite_refused_are_named_beside_its_figures(tree):
    doc = _trials_doc("expert", STRONG, objects=("proc-box-2000003",), settings=("gen-sweep-2000001",))
    doc.update(suite="generalization", refused={"proc-box-2000001": "every way of holding it covers its grasps"})
    _write(tree / "results/trials/generalization/expert.json", doc)
    write_results(tree, check=False)
    page = (tree / RESULTS_DOC).read_text()
    assert "- `proc-box-2000001`: every way of holding it covers its grasps" in _section(page, "Suite: generalization")
    expert = next(r for r in _table_rows(_section(page, "Headline: the named suites"), "policy")
                  if r["policy"] == "`expert`")
    assert expert["generalization"].endswith("of 1, 1 object refused")
    assert "refused" not in expert["paper"]


def test_ablation_and_bench_tables_carry_the_documents_numbers(tree):
    write_results(tree, check=False)
    page = (tree / RESULTS_DOC).read_text()
    assert "[ablation.md](ablation.md)" in _section(page, "Ablation")
    ablation_page = (tree / ABLATION_DOC).read_text()
    ablation = json.loads((tree / "results/ablation.json").read_text())
    rows = _table_rows(ablation_page, "row")
    assert [r["row"] for r in rows] == ["servo", "privileged"]
    for row, entry in zip(rows, ablation["rows"]):
        n, success = entry["summary"]["n"], entry["summary"]["success"]
        assert _pct(row["success"]) == pytest.approx(success, abs=5e-4)
        low, high = (_pct(end) for end in row["95% interval"].split(" to "))
        assert (low, high) == pytest.approx(wilson_interval(round(success * n), n), abs=5e-4)
        assert low < success < high
        assert _pct(row["static"]) == pytest.approx(entry["summary"]["by_motion"]["static"], abs=5e-4)
        assert int(row["n"]) == n
    assert _table_rows(ablation_page, "file")[0]["machine"] == "CPU D, 8 cores"

    bench = _bench_doc()["results"]
    figures = {r["figure"].strip("`"): r for r in _table_rows(_section(page, "Benchmarks"), "figure")}
    assert set(figures) == {"policy_actor_inference_ms", "tracking_error_static_m"}
    for name, row in figures.items():
        assert float(row["median"]) == pytest.approx(bench[name]["median"], rel=1e-3)
        assert float(row["p99"]) == pytest.approx(bench[name]["p99"], rel=1e-3)
        assert row["unit"] == bench[name]["unit"]
    assert float(figures["tracking_error_static_m"]["rmse"]) == pytest.approx(0.0061, rel=1e-3)
    assert _table_rows(_section(page, "Benchmarks"), "file")[0]["machine"] == "CPU B, 16 cores"


def test_an_ablation_on_a_suite_names_the_suite_and_what_it_refused(tree):
    rows = [("servo", "servo", None, row_summary(_trials_doc("servo", WEAK)))]
    _write(tree / "results/ablation.json",
           ablation_document(rows, command="handover ablation --suite generalization", seed=0, version="1.0+gabc",
                             machine="CPU D, 8 cores", objects=["proc-box-2000003"], settings=["gen-sweep-2000001"],
                             repeats=2, mode="lockstep", config={}, suite="generalization",
                             refused={"proc-box-2000001": "every way of holding it covers its grasps"}))
    write_results(tree, check=False)
    section = _section((tree / ABLATION_DOC).read_text(), "The `generalization` suite")
    trials = _table_rows(section, "trials per row")[0]
    assert trials["trials per row"] == "2, 1 object refused"
    assert trials["objects"] == trials["settings"] == "the `generalization` suite's"
    assert "- `proc-box-2000001`: every way of holding it covers its grasps" in section


def test_readme_block_is_the_headline_table_and_the_rest_of_the_readme_stays(tree):
    _write(tree / "results/trials/generalization/expert.json",
           {**_trials_doc("expert", WEAK, objects=("proc-box-2000000",), settings=("gen-jump-2000003",)),
            "suite": "generalization"})
    write_results(tree, check=False)
    readme = (tree / "README.md").read_text()
    assert readme.startswith("# project\n\n" + BEGIN_MARKER + "\n") and readme.endswith(END_MARKER + "\n\n## Layout\n")
    block = readme.split(BEGIN_MARKER, 1)[1].split(END_MARKER, 1)[0]
    assert "stale" not in block
    rows = _table_rows(block, "policy")
    assert [r["policy"] for r in rows] == ["`expert`", "`servo`"]
    page = (tree / RESULTS_DOC).read_text()
    paper = _table_rows(_section(page, "Suite: paper"), "policy")
    assert [r["paper"] for r in rows] == [f"[{p['success']}]({p['source'].split('(../')[1]} of {p['trials']}"
                                         for p in paper]
    generalization = _table_rows(_section(page, "Suite: generalization"), "policy")
    assert rows[0]["generalization"].startswith(f"[{generalization[0]['success']}](results/trials/generalization/")
    assert rows[1]["generalization"] == "n/a"
    assert _table_rows(_section(page, "Headline"), "policy") == [
        {**r, "paper": r["paper"].replace("](", "](../"), "generalization": r["generalization"].replace("](", "](../")}
        for r in rows]


def test_the_readme_headline_names_the_builtin_policies_and_results_md_every_run(tree):
    _write(tree / "results/trials/checkpoint_run.json", _trials_doc("runs/a/policy.pt", WEAK))
    write_results(tree, check=False)
    assert "runs/a/policy.pt" not in (tree / "README.md").read_text()
    headline = _table_rows(_section((tree / RESULTS_DOC).read_text(), "Headline"), "policy")
    assert sorted(r["policy"] for r in headline) == ["`expert`", "`runs/a/policy.pt`", "`servo`"]


def test_check_writes_nothing_and_names_the_documents_a_changed_number_touches(tree):
    write_results(tree, check=False)
    assert write_results(tree, check=True) == []
    page, readme = (tree / RESULTS_DOC).read_text(), (tree / "README.md").read_text()

    bench = json.loads((tree / "results/bench/policy.json").read_text())
    bench["results"]["policy_actor_inference_ms"]["p99"] = 7.5
    _write(tree / "results/bench/policy.json", bench)
    report = write_results(tree, check=True)
    assert len(report) == 1 and report[0].startswith("docs/results.md:") and "7.5" in report[0]

    trials = json.loads((tree / "results/trials/servo.json").read_text())
    trials["summary"]["success_rate"] += 0.02
    _write(tree / "results/trials/servo.json", trials)
    report = write_results(tree, check=True)
    assert [line.split(":")[0] for line in report] == ["docs/results.md", "README.md"]
    assert (tree / RESULTS_DOC).read_text() == page and (tree / "README.md").read_text() == readme

    assert len(write_results(tree, check=False)) == 2
    assert write_results(tree, check=True) == []


def test_readme_without_markers_is_left_alone(tree):
    (tree / "README.md").write_text("# project\n")
    assert write_results(tree, check=False) == ["docs/results.md: written", "docs/ablation.md: written"]
    assert (tree / "README.md").read_text() == "# project\n"


def test_unreadable_documents_and_broken_markers_raise(tree):
    assert issubclass(ResultsError, InputError)  # the command reports it as a bad input file
    (tree / "README.md").write_text(f"# project\n{END_MARKER}\n{BEGIN_MARKER}\n")
    with pytest.raises(ResultsError, match="README"):
        write_results(tree, check=True)
    (tree / "README.md").write_text("# project\n")
    _write(tree / "results/other.json", {"schema": "something/1"})
    with pytest.raises(ResultsError, match="unknown schema"):
        write_results(tree, check=True)
    with pytest.raises(ResultsError, match="no result documents"):
        write_results(tree / "elsewhere", check=True)


def test_the_writers_record_command_seed_version_and_machine(monkeypatch):
    from app.bench.benches import BENCH_SCHEMA as WRITTEN_BENCH_SCHEMA
    from app.bench.benches import _bench_document
    from core.provenance import command_line
    from sim_handover.trial.batch import TRIALS_SCHEMA as WRITTEN_TRIALS_SCHEMA
    from sim_handover.trial.batch import trials_document

    assert (TRIALS_SCHEMA, BENCH_SCHEMA) == (WRITTEN_TRIALS_SCHEMA, WRITTEN_BENCH_SCHEMA)
    argv = ["/some/env/bin/handover", "trials", "--policy", "expert", "--objects", "mug,pen"]
    monkeypatch.setattr("sys.argv", argv)
    assert command_line() == "handover trials --policy expert --objects mug,pen"
    assert command_line(["handover", "bench", "it's"]) == "handover bench 'it'\"'\"'s'"
    doc = trials_document([], "expert", None, "1.0", 7, "lockstep", {}, machine="CPU A")
    assert (doc["command"], doc["seed"], doc["version"], doc["machine"]) == (command_line(), 7, "1.0", "CPU A")
    assert trials_document([], "expert", None, "1.0", 7, "lockstep", {}, command="x")["command"] == "x"
    bench = _bench_document({}, seed=3)
    assert bench["command"] == command_line() and bench["seed"] == 3 and bench["version"] and bench["machine"]


def test_committed_documents_equal_what_the_committed_json_gives():
    assert repository_root() == ROOT  # where `handover results` reads and writes
    if not any((ROOT / "results").rglob("*.json")):
        pytest.skip("results/ holds no result JSON")
    assert write_results(ROOT, check=True) == [], "run `handover results` after changing results/"
