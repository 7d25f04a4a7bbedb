"""The live view of ``handover run``: pure helpers, and one real trial served over HTTP and
the viser websocket on a loopback port."""

from __future__ import annotations

import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import psutil
import pytest

from app.live_view import (
    MESH_COLORS,
    POINT_COLORS,
    Tally,
    error_result,
    mesh_color,
    point_colors,
    pose_to_viser,
    serve_live_trials,
    status_markdown,
    trial_keys,
    view_points,
)
from sim_handover.camera import Label
from sim_handover.outcomes import OUTCOMES
from sim_handover.transforms import make_pose, rotation_from_quat
from sim_handover.trial import TrialConfig, TrialKey
from study.store import StudyStore

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- pure helpers ---------------------------------------------------------------------------


def test_mesh_colours_by_label():
    assert mesh_color(Label.ROBOT) == MESH_COLORS[Label.ROBOT]
    assert mesh_color(int(Label.OBJECT)) == MESH_COLORS[Label.OBJECT]
    assert len({mesh_color(label) for label in Label}) == len(Label)  # all distinct
    r, g, b = mesh_color(Label.OBJECT)
    assert b > r and b > g  # object blue
    r, g, b = mesh_color(Label.ROBOT)
    assert max(r, g, b) - min(r, g, b) < 20  # robot grey


def test_point_colours_by_label():
    labels = np.array([Label.OBJECT, Label.HAND, Label.BACKGROUND, Label.ROBOT, Label.OBJECT], np.uint8)
    colors = point_colors(labels)
    assert colors.shape == (5, 3) and colors.dtype == np.uint8
    assert tuple(colors[0]) == POINT_COLORS[Label.OBJECT] == tuple(colors[4])
    assert tuple(colors[1]) == POINT_COLORS[Label.HAND]
    assert POINT_COLORS[Label.OBJECT] != POINT_COLORS[Label.HAND]


def test_view_points_keeps_foreground_and_thins_background():
    labels = np.array([Label.BACKGROUND] * 1000 + [Label.OBJECT] * 50 + [Label.HAND] * 30 + [Label.ROBOT] * 20, np.uint8)
    points = np.arange(len(labels) * 3, dtype=np.float32).reshape(-1, 3)
    kept_points, kept_labels = view_points(points, labels, max_background=100)
    for label, n in ((Label.OBJECT, 50), (Label.HAND, 30), (Label.ROBOT, 20)):
        assert np.sum(kept_labels == label) == n
    assert 0 < np.sum(kept_labels == Label.BACKGROUND) <= 100
    assert len(kept_points) == len(kept_labels)
    # few background points: all kept, order preserved
    kept_points, kept_labels = view_points(points, labels, max_background=5000)
    np.testing.assert_array_equal(kept_points, points)


def test_pose_to_viser_is_wxyz():
    T = make_pose((0.1, -0.2, 0.3), rotation_from_quat([np.cos(0.4), 0.0, 0.0, np.sin(0.4)]))
    wxyz, position = pose_to_viser(T)
    np.testing.assert_allclose(position, [0.1, -0.2, 0.3])
    np.testing.assert_allclose(wxyz, [np.cos(0.4), 0.0, 0.0, np.sin(0.4)], atol=1e-12)


def test_trial_keys_cycle_objects_and_settings_then_repeat():
    keys = trial_keys(["mug", "pen"], ["left", "right"], seed=7)
    got = [next(keys) for _ in range(6)]
    assert [(k.object, k.setting, k.repeat) for k in got] == [
        ("mug", "left", 0), ("mug", "right", 0), ("pen", "left", 0), ("pen", "right", 0),
        ("mug", "left", 1), ("mug", "right", 1)]
    assert all(k.seed == 7 for k in got)


def test_tally_counts_and_formats():
    tally = Tally()
    assert tally.total == 0 and tally.success_rate() == 0.0
    for outcome in ["success", "drop", "success", "timeout", "success"]:
        tally.add(outcome)
    assert tally.total == 5 and tally.counts["success"] == 3 and tally.counts["hand_contact"] == 0
    assert tally.success_rate() == pytest.approx(0.6)
    head, _, row = tally.markdown().splitlines()
    assert head == "| success | hand_contact | drop | timeout |"
    assert row == "| 3 | 0 | 1 | 1 |"
    tally.add("error")
    head, _, row = tally.markdown().splitlines()
    assert head.endswith("| error |") and row.endswith("| 1 |")


def test_status_markdown_shows_the_trial():
    key = TrialKey("mug", "left_to_right", 2, 5)
    tally = Tally()
    tally.add("success")
    last = error_result(TrialKey("pen", "left", 0, 5), "RuntimeError: boom")
    text = status_markdown("expert", 12, key, 1.234, "closing", tally, last, realtime_factor=1.0)
    for part in ("expert", "12", "mug", "left_to_right", "1.23 s", "closing", "repeat 2", "pen / left / r0", "error"):
        assert part in text
    assert status_markdown("expert", 1, None, 0.0, "setting up", Tally(), None).endswith("none yet")


# --- a real trial, served -------------------------------------------------------------------


def _listen_addresses(port: int) -> set[str]:
    return {c.laddr.ip for c in psutil.Process().net_connections(kind="inet")
            if c.status == psutil.CONN_LISTEN and c.laddr.port == port}


def _viser_messages(port: int, sink: list[dict], stop: threading.Event) -> None:
    """Read the viser websocket as a browser would: each message is [decompressed size,
    compressed size] (little-endian uint64) + zstd msgpack (+ raw array buffers)."""
    import msgspec.msgpack
    import viser
    import zstandard
    from websockets.sync.client import connect

    with connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None) as ws:
        while not stop.is_set():
            try:
                raw = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:  # the server closed: the run is over
                return
            n, compressed = struct.unpack("<QQ", raw[:16])
            decoded = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(raw[16:16 + compressed], max_output_size=n))
            stack = [decoded]
            while stack:
                item = stack.pop()
                if isinstance(item, dict):
                    if "type" in item:
                        sink.append(item)
                    stack.extend(v for v in item.values() if isinstance(v, (dict, list)))
                elif isinstance(item, list):
                    stack.extend(item)


def test_serves_one_real_trial_on_loopback(tmp_path):
    port = free_port()
    seen: dict = {}
    messages: list[dict] = []
    stop = threading.Event()

    def on_start(url: str) -> None:
        # The server listens and no trial has started: check the page and the bound sockets.
        seen["url"] = url
        with urllib.request.urlopen(url + "/", timeout=10) as response:
            seen["status"] = response.status
            seen["html"] = response.read().decode(errors="replace")
        seen["listen"] = _listen_addresses(port)
        reader = threading.Thread(target=_viser_messages, args=(port, messages, stop), daemon=True)
        reader.start()
        seen["reader"] = reader
        time.sleep(0.3)  # let the websocket connect before the trial's meshes go out

    out: dict = {}
    runner = threading.Thread(target=lambda: out.setdefault("results", serve_live_trials(
        host="127.0.0.1", port=port, policy="expert", seed=0, gui=False, config=TrialConfig(), max_trials=1,
        realtime=False, objects=["medicine_box"], settings=["middle"], on_start=on_start,
        db=tmp_path / "live.db")), daemon=True)
    runner.start()
    # While it runs, the page is also served from outside the trial loop.
    page = None
    deadline = time.time() + 20
    while page is None and runner.is_alive() and time.time() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5) as response:
                page = (response.status, response.read())
        except OSError:
            time.sleep(0.05)
    runner.join(timeout=45)
    stop.set()
    assert not runner.is_alive(), "serve_live_trials did not return"

    assert seen["url"] == f"http://127.0.0.1:{port}"
    assert seen["status"] == 200 and "<html" in seen["html"].lower()
    if page is not None:
        assert page[0] == 200 and b"<html" in page[1].lower()
    assert seen["listen"] == {"127.0.0.1"}  # loopback only: no socket on any other interface

    results = out["results"]
    assert len(results) == 1
    result = results[0]
    assert result.key == TrialKey("medicine_box", "middle", 0, 0)
    assert result.outcome in OUTCOMES and result.outcome != "error", result.failures
    assert result.sim_time_s > 0
    with StudyStore(tmp_path / "live.db") as store:  # the live session was recorded
        (session,) = store.sessions()
        assert session["mode"] == "live" and session["ended_at"] is not None
        (stored,) = store.trials()
        assert stored["outcome"] == result.outcome and stored["seed"] == result.trial_seed
        assert [e["kind"] for e in store.events(stored["id"])][0] == "trial_start"

    seen["reader"].join(timeout=5)
    names = {m.get("name") for m in messages}
    types = [m["type"] for m in messages]
    assert "/trial/object" in names and "/trial/hand" in names and "/trial/table" in names
    assert any(str(n).startswith("/trial/robot/link") for n in names)
    assert "/trial/camera_points" in names  # the camera's point cloud
    assert types.count("MeshMessage") >= 14  # every body once (+ the goal marker)
    assert types.count("SetPositionMessage") > 14  # poses updated after the first step
    assert "GuiMarkdownMessage" in types

    assert _listen_addresses(port) == set()  # the server is stopped


def test_ctrl_c_before_the_first_trial_stops_cleanly():
    port = free_port()

    def interrupt(url: str) -> None:
        raise KeyboardInterrupt

    results = serve_live_trials(host="127.0.0.1", port=port, policy="expert", seed=0, gui=False,
                                config=TrialConfig(), max_trials=None, on_start=interrupt)
    assert results == []
    assert _listen_addresses(port) == set()


def test_handover_run_serves_and_stops_on_sigint(tmp_path):
    port = free_port()
    exe = Path(sys.executable).with_name("handover")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "app.cli"]
    proc = subprocess.Popen([*cmd, "run", "--port", str(port), "--db", str(tmp_path / "run.db")], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        lines = []
        deadline = time.time() + 30
        for line in proc.stdout:
            lines.append(line)
            if "live view:" in line or time.time() > deadline:
                break
        assert any(f"live view: http://127.0.0.1:{port}" in line for line in lines), "".join(lines)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as response:
            assert response.status == 200 and b"<html" in response.read().lower()
        time.sleep(1.0)  # into the first trial
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0, "".join(lines) + rest
        assert "stopping the live view" in rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
