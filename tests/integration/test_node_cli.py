"""``handover node NAME``: a node runs alone in its own process and answers over Zenoh on loopback,
and the command lines the live graph starts its nodes with are the CLI's own options."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.bench.pipeline import synthetic_cloud
from app.runtime.messages import Codec, Decoder, PerceptionTrack, topics
from app.runtime.transport import TransportConfig, free_loopback_port, open_session

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_node_cli_answers_clouds_and_stops_on_sigint():
    port = free_loopback_port()
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "node", "perception", "--listen",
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


def test_the_graphs_command_lines_parse_into_each_nodes_options(tmp_path):
    import tyro

    from app.cli.live import NodeCommand, PolicyOptions
    from app.runtime.graph import session_specs

    paths = {"db": tmp_path / "study.db", "mcap": tmp_path / "s.mcap", "config": tmp_path / "trial.toml",
             "latch": tmp_path / "latch.json"}
    specs = session_specs("servo", "tcp/127.0.0.1:7447", "ns1", host="127.0.0.1", port=8123, seed=4, db=paths["db"],
                          config_file=paths["config"], gui=True, mcap=paths["mcap"], latch_file=paths["latch"],
                          objects="mug,proc-cup-3", settings="left,gen-wander-4")
    parsed = {}
    for spec in specs:
        assert spec.argv[1:4] == ("-m", "app.cli", "node")
        options = tyro.cli(NodeCommand, args=list(spec.argv[4:]))  # what `handover node` reads from it
        assert options.name == spec.name and options.namespace == "ns1"
        assert options.connect == ("tcp/127.0.0.1:7447",)
        parsed[spec.name] = options
    assert sorted(parsed) == ["dashboard", "mcap", "perception", "policy", "recorder", "safety", "sim"]
    sim = parsed["sim"]
    assert (sim.policy, sim.seed, sim.gui, sim.config) == ("servo", 4, True, paths["config"])
    assert sorted(sim.wait_for) == sorted(set(parsed) - {"sim"})
    assert isinstance(parsed["policy"], PolicyOptions) and parsed["policy"].config == paths["config"]
    assert parsed["perception"].policy == parsed["policy"].policy == "servo"
    assert parsed["safety"].latch_file == paths["latch"]
    assert (parsed["dashboard"].host, parsed["dashboard"].port) == ("127.0.0.1", 8123)
    for name in ("sim", "dashboard"):  # the trials cycle through what the session form offers
        assert (parsed[name].objects, parsed[name].settings) == ("mug,proc-cup-3", "left,gen-wander-4")
    assert parsed["recorder"].db == paths["db"] and parsed["mcap"].out == paths["mcap"]
