"""``handover run`` end to end: every node a supervised process, trials recorded, Ctrl-C stops all."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import psutil
import pytest

from app.runtime.transport import free_loopback_port
from study.store import StudyStore

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_live_session_runs_records_serves_and_stops_cleanly(tmp_path):
    port, db = free_loopback_port(), tmp_path / "study.db"
    proc = subprocess.Popen([sys.executable, "-m", "app.cli.main", "run", "--port", str(port), "--db", str(db)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    children: list[psutil.Process] = []
    try:
        deadline = time.monotonic() + 150
        trials: list[dict] = []
        while time.monotonic() < deadline and not trials:
            time.sleep(2)
            assert proc.poll() is None, proc.stdout.read()
            if db.exists():
                with StudyStore(db) as store:
                    trials = store.trials()
        assert trials, "no trial finished within the time limit"
        assert trials[0]["outcome"] in ("success", "drop", "timeout", "hand_contact")
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as page:
            assert page.status == 200
        children = psutil.Process(proc.pid).children(recursive=True)
        names = {" ".join(c.cmdline()).split(" node ")[-1].split()[0] for c in children if " node " in " ".join(c.cmdline())}
        # the shipped learned policy in a node of its own
        assert names == {"sim", "perception", "policy", "safety", "recorder", "dashboard"}
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out
    time.sleep(0.5)
    assert not [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE], out


def test_keyboard_estop_words():
    from app.runtime.graph import keyboard_command

    assert keyboard_command("\n") is True and keyboard_command(" E \n") is True and keyboard_command("stop") is True
    assert keyboard_command("reset\n") is False
    assert keyboard_command("r") is None and keyboard_command("hello") is None  # only the explicit word releases
