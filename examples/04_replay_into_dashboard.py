"""A recorded session replayed over Zenoh into the dashboard node.

First a short recording: one lock-step trial (the expert, camera on) whose camera clouds,
robot states and trial events are written to an MCAP file with the project's own writer, as
the live session's recorder writes them (`handover run --mcap FILE` records a live one;
pass it with `--mcap`). Then the dashboard node starts on Zenoh (peer mode on loopback, as
every node of a live session) and serves http://127.0.0.1:PORT; the replay, a second Zenoh
session, waits for its heartbeat and republishes the file in its recorded timing, sped up to
fit in `--seconds`. The example stops the dashboard after `--seconds` and prints what it got.

    .venv/bin/python examples/04_replay_into_dashboard.py --seconds 30   # open the page meanwhile
    .venv/bin/python examples/04_replay_into_dashboard.py --mcap runs/session.mcap --port 8081
"""

from __future__ import annotations

import collections
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import tyro

from app.nodes.dashboard_node import NODE_NAME, DashboardNodeConfig, run_dashboard_node
from app.policies import make_policy
from app.recording.mcap_io import RecordingReader, SessionMcapWriter
from app.recording.replay import run_replay
from app.recording.trial_events import trial_start_detail, trial_stream
from app.runtime.messages import Array, CameraCloud, Codec, Header, RobotState, TrialEvent, topics
from app.runtime.transport import TransportConfig, free_loopback_port
from core.camera import frame_to_points
from sim_handover.trial.lockstep import LockstepSafety
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner

NAMESPACE = "replay_example"


def record_trial(path: Path, key: TrialKey) -> str:
    """One expert trial to ``path`` as the live topics carry it; returns its outcome."""
    config, uid, t0 = TrialConfig(), "example-0", time.time()
    runner = TrialRunner(key, make_policy("expert", expert=config.expert), config, to_joints=LockstepSafety(),
                         camera_on=True)
    stamped, seq = [], collections.Counter()  # (trial time, topic, message)

    def header(topic: str, t: float) -> Header:
        seq[topic] += 1
        return Header(source="sim", seq=seq[topic] - 1, capture_time_s=t0 + t)

    try:
        going = True
        while going:
            going = runner.step()
            w = runner.world
            stamped.append((w.time, topics.ROBOT_STATE, RobotState(
                header=header(topics.ROBOT_STATE, w.time), joint_positions_rad=tuple(map(float, w.joint_positions())),
                finger_width_m=w.finger_width(), T_world_ee=Array.from_numpy(w.T_world_ee()),
                gripper_closed=runner.gripper_closed, trial_uid=uid, trial_time_s=w.time)))
            for frame in runner.frames:  # this step's frames, before the next observation takes them
                points, labels = frame_to_points(frame)
                stamped.append((frame.capture_time, topics.CAMERA_CLOUD, CameraCloud(
                    header=header(topics.CAMERA_CLOUD, frame.capture_time),
                    points_m=Array.from_numpy(points.astype(np.float32)), labels=Array.from_numpy(labels),
                    T_world_camera=Array.from_numpy(frame.T_world_camera), trial_uid=uid)))
        result = runner.result()
    finally:
        runner.world.close()
    start = trial_start_detail(trial_uid=uid, session_uid="example", object=key.object, setting=key.setting,
                               repeat=key.repeat, seed=key.seed, trial_seed=key.trial_seed, policy="expert")
    for kind, detail in trial_stream(start, result.to_json(), result.events):
        stamped.append((detail["t_s"], topics.TRIAL_EVENT,
                        TrialEvent(header=header(topics.TRIAL_EVENT, detail["t_s"]), kind=kind, detail=detail)))
    codec, writer = Codec(), SessionMcapWriter(path, namespace=NAMESPACE)
    try:
        for t, topic, msg in sorted(stamped, key=lambda s: s[0]):  # in receive order, as a recorder sees them
            writer.write(topic, codec.encode(msg), round((t0 + t) * 1e9))
    finally:
        writer.close()
    return result.outcome


def main(port: int = 8080, seconds: float = 10.0, mcap: Path | None = None, object: str = "mug",
         setting: str = "middle", seed: int = 0) -> None:
    """Record (unless given a file), serve the dashboard, replay into it, stop after ``seconds``.

    Args:
        port: the dashboard's HTTP port (0: any free one; a taken one: the next free).
        seconds: how long the dashboard runs; the replay is sped up to end within it.
        mcap: replay this session file instead of recording a trial.
        object: the recorded trial's object.
        setting: the recorded trial's setting.
        seed: the recorded trial's batch seed.
    """
    with tempfile.TemporaryDirectory() as folder:
        if mcap is None:
            mcap = Path(folder) / "trial.mcap"
            outcome = record_trial(mcap, TrialKey(object, setting, 0, seed))
            print(f"recorded {object}/{setting} ({outcome}) to {mcap.name}")
        times = [m.log_time_ns for m in RecordingReader(mcap).messages()]
        recorded_s = (times[-1] - times[0]) / 1e9 if times else 0.0
        speed = max(1.0, recorded_s / (0.8 * seconds))

        endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"  # the dashboard listens, the replay connects
        stop, ready, urls, stats = threading.Event(), threading.Event(), [], {}
        dashboard = threading.Thread(target=lambda: stats.update(run_dashboard_node(
            TransportConfig(listen=(endpoint,), namespace=NAMESPACE),
            DashboardNodeConfig(port=port, nice=0),  # a thread of this process: leave its priority alone
            on_start=urls.append, stop_event=stop, ready_event=ready)))
        dashboard.start()
        try:
            if not ready.wait(30):
                raise SystemExit("the dashboard node did not start within 30 s")
            deadline = time.monotonic() + seconds
            with urllib.request.urlopen(urls[0], timeout=10) as page:
                print(f"dashboard at {urls[0]}: HTTP {page.status}")
            sent = run_replay(mcap, TransportConfig(listen=(), connect=(endpoint,), namespace=NAMESPACE), speed=speed,
                              wait_for=(NODE_NAME,), stop=lambda: time.monotonic() > deadline)
            print(f"replayed {sent['messages']} messages of {recorded_s:.1f} s at {speed:.1f}x: {sent['sent']}")
            time.sleep(max(deadline - time.monotonic(), 0.0))
        finally:
            stop.set()
            dashboard.join()
    print(f"dashboard received: {stats.get('received', {})}, renders {stats.get('renders', 0)}, "
          f"bad trial events {stats.get('bad_events', 0)}")


if __name__ == "__main__":
    tyro.cli(main)
