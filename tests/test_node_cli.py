"""``handover node perception`` runs alone in its own process and answers over Zenoh on loopback."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from app.bench.pipeline import free_loopback_port, synthetic_cloud
from app.runtime.messages import Codec, Decoder, PerceptionTrack, topics
from app.runtime.transport import TransportConfig, open_session

ROOT = Path(__file__).resolve().parent.parent


def test_node_cli_answers_clouds_and_stops_on_sigint():
    port = free_loopback_port()
    proc = subprocess.Popen([sys.executable, "-m", "app.cli.main", "node", "perception", "--listen",
                             f"tcp/127.0.0.1:{port}", "--namespace", "clitest"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    session = None
    try:
        assert "node perception" in proc.stdout.readline()
        session = open_session(TransportConfig(listen=(), connect=(f"tcp/127.0.0.1:{port}",), namespace="clitest"))
        received, decoder = [], Decoder(PerceptionTrack)
        sub = session.declare_subscriber(topics.key("clitest", topics.PERCEPTION_TRACK),
                                         lambda sample: received.append(decoder.decode(sample.payload)))
        pub = session.declare_publisher(topics.key("clitest", topics.CAMERA_CLOUD))
        codec, rng = Codec(), np.random.default_rng(0)
        deadline = time.monotonic() + 20
        seq = 0
        while len(received) < 5 and time.monotonic() < deadline:  # the node needs a moment to come up
            pub.put(codec.encode(synthetic_cloud(seq / 30, rng, seq=seq)))
            seq += 1
            time.sleep(1 / 30)
        assert len(received) >= 5 and all(r is not None for r in received)
        assert received[-1].header.capture_time_s > 0
        sub.undeclare()
        pub.undeclare()
    finally:
        if session is not None:
            session.close()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "published" in out
