"""The suite's two parts and its markers.

``tests/unit/``: pure code, in-process, no simulator trials, no processes, no network.
``tests/integration/``: simulated trials, real Zenoh on loopback, node processes, a headless
browser; every test there carries the ``integration`` marker. ``slow`` marks the tests that take
more than about five seconds: ``pytest -m "not slow"`` is the quick run.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

INTEGRATION = Path(__file__).resolve().parent / "integration"


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: takes more than about five seconds; deselect with -m 'not slow'")
    config.addinivalue_line("markers", "integration: under tests/integration (simulator, processes, network)")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if INTEGRATION in Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.integration)


@pytest.fixture
def write_spec():
    """``write_spec(folder, name, text)``: a spec file holding ``text`` dedented; its path."""
    def write(folder: Path, name: str, text: str) -> Path:
        path = folder / name
        path.write_text(textwrap.dedent(text))
        return path
    return write
