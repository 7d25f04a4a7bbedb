"""Dependencies point one way (docs/architecture.md, "Packages"): every import in the source tree is
checked against the allowed arrows, and the live nodes that run beside a real robot are imported in a
fresh interpreter to show that neither the simulator nor PyBullet comes along."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PROJECT = ("core", "perception", "safety", "study", "policy", "sim_handover", "app")

#: package (most specific prefix wins) -> the project packages its modules may import
ALLOWED = {
    "core": {"core"},
    "perception": {"core", "perception"},
    "safety": {"core", "safety"},
    "study": {"core", "study"},
    "policy": {"core", "perception", "policy"},
    "policy.training": {"core", "perception", "safety", "sim_handover", "policy"},
    "sim_handover": {"core", "sim_handover"},
    "sim_handover.trial": {"core", "perception", "safety", "policy", "sim_handover"},
    "app": set(PROJECT),
}
#: packages that must run without the simulator's physics engine
NO_PYBULLET = ("core", "perception", "safety", "study", "policy")
#: live nodes that run beside a real robot: importing them brings in neither the simulator nor PyBullet
ROBOT_SIDE_NODES = ("perception_node", "policy_node", "safety_node", "recorder_node", "dashboard_node", "mcap_node")


def _rule(module: str) -> str:
    return max((p for p in ALLOWED if module == p or module.startswith(p + ".")), key=len)


def _imports(path: Path, module: str) -> list[tuple[int, str]]:
    """Every imported module name of a file (absolute, relative ones resolved), with its line."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                name = f"{base}.{node.module}" if node.module else base
            else:
                name = node.module
            found.append((node.lineno, name))
            # `from pkg import module` imports pkg.module
            found += [(node.lineno, f"{name}.{a.name}") for a in node.names if (ROOT / name.replace(".", "/") / a.name).is_dir()
                      or (ROOT / name.replace(".", "/") / f"{a.name}.py").is_file()]
    return found


def _modules():
    for top in PROJECT:
        for path in sorted((ROOT / top).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            yield path, ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_every_import_follows_the_allowed_arrows():
    violations = []
    for path, module in _modules():
        rule = _rule(module)
        for line, name in _imports(path, module):
            top = name.split(".")[0]
            where = f"{path.relative_to(ROOT)}:{line} imports {name}"
            if top in PROJECT and top not in ALLOWED[rule]:
                violations.append(where)
            elif rule in ("policy", "sim_handover.trial") and name.startswith("policy.training"):
                violations.append(where + " (inference imports no training code)")
            elif top == "pybullet" and rule.split(".")[0] in NO_PYBULLET and rule != "policy.training":
                violations.append(where + " (needs no physics engine)")
    assert not violations, "imports against the arrows:\n" + "\n".join(violations)


def test_the_rules_catch_a_wrong_arrow(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("from sim_handover.world import HandoverWorld\nimport pybullet\n")
    names = [name for _, name in _imports(bad, "safety.bad")]
    assert names == ["sim_handover.world", "pybullet"]
    assert "sim_handover" not in ALLOWED[_rule("safety.bad")]
    assert _rule("policy.training.loop") == "policy.training" and _rule("policy.gaddpg") == "policy"


@pytest.mark.parametrize("node", ROBOT_SIDE_NODES)
def test_robot_side_node_imports_no_simulator(node):
    probe = (f"import sys, app.nodes.{node}; "
             "bad = sorted(m for m in sys.modules if m == 'pybullet' or m.split('.')[0] == 'sim_handover'); "
             "print(' '.join(bad))")
    done = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "", f"app.nodes.{node} brings in {done.stdout.strip()}"
