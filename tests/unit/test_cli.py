"""The ``handover`` command: the project's errors become one line and exit status 2 in one place,
and no library module ends the process itself."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from app.cli.main import ERROR_STATUS, main
from core.config import SpecError
from core.errors import ConfigError, HandoverError, InputError, Terminated

ROOT = Path(__file__).resolve().parents[2]
LIBRARY = ("core", "perception", "safety", "study", "policy", "sim_handover", "app")


def test_a_project_error_is_one_line_on_stderr_and_status_2(capsys):
    with pytest.raises(SystemExit) as stopped:
        main(["trials", "--policy", "no_such_policy", "--no-progress"])
    assert stopped.value.code == ERROR_STATUS == 2
    err = capsys.readouterr().err
    assert err.startswith("handover: unknown policy 'no_such_policy'") and "Traceback" not in err


def test_a_bad_config_file_is_reported_by_the_same_handler(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[judge]\nno_such_field = 1\n")
    with pytest.raises(SystemExit) as stopped:
        main(["trials", "--policy", "expert", "--config", str(bad), "--no-progress"])
    assert stopped.value.code == 2
    assert capsys.readouterr().err.startswith(f"handover: {bad}: field 'judge.no_such_field'")


def test_a_terminated_run_exits_with_the_signals_status(monkeypatch, tmp_path):
    def terminated(path):
        raise Terminated(15)  # as policy/training/loop.py's SIGTERM handler raises

    monkeypatch.setattr("app.eval.compare.load_trials_document", terminated)
    with pytest.raises(SystemExit) as stopped:
        main(["compare", str(tmp_path / "a.json"), str(tmp_path / "b.json")])
    assert stopped.value.code == 128 + 15


def test_the_library_errors_share_one_base():
    assert issubclass(SpecError, ConfigError) and issubclass(SpecError, ValueError)
    from app.recording.mcap_io import McapFileError
    from policy.checkpoint import CheckpointError
    from study.questionnaire import QuestionnaireError
    from study.schema import MigrationError

    for error in (McapFileError, CheckpointError, QuestionnaireError, MigrationError):
        assert issubclass(error, HandoverError), error
    assert issubclass(CheckpointError, InputError) and issubclass(QuestionnaireError, ValueError)
    # a SIGTERM unwinds past `except Exception`, as KeyboardInterrupt does
    assert not issubclass(Terminated, Exception) and Terminated(15).signum == 15


def _exits(path: Path, root: Path = ROOT) -> list[str]:
    """Where a module raises SystemExit or calls sys.exit / exit / quit."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Raise) and node.exc is not None:
            target = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
            if isinstance(target, ast.Name) and target.id == "SystemExit":
                found.append(f"{path.relative_to(root)}:{node.lineno} raises SystemExit")
        elif isinstance(node, ast.Call):
            f = node.func
            if (isinstance(f, ast.Attribute) and f.attr == "exit" and isinstance(f.value, ast.Name)
                    and f.value.id == "sys") or (isinstance(f, ast.Name) and f.id in ("exit", "quit")):
                found.append(f"{path.relative_to(root)}:{node.lineno} calls {ast.unparse(f)}")
    return found


def test_the_exit_check_finds_both_ways_out(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import sys\ndef f():\n    raise SystemExit('no')\ndef g():\n    sys.exit(1)\n")
    assert _exits(bad, tmp_path) == ["bad.py:3 raises SystemExit", "bad.py:5 calls sys.exit"]


def test_only_the_command_line_ends_the_process():
    cli = ROOT / "app" / "cli"
    found = [hit for top in LIBRARY for path in sorted((ROOT / top).rglob("*.py")) if cli not in path.parents
             for hit in _exits(path)]
    assert not found, "library code that ends the process (raise a core.errors error instead):\n" + "\n".join(found)
