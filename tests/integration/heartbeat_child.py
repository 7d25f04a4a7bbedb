"""A stand-in node for supervisor tests: joins Zenoh, holds a liveliness token, heartbeats,
and exits on SIGINT/SIGTERM or when its supervisor dies (stdin EOF).

``--hang-after-s S`` stops the heartbeat after S seconds while the process and its token stay
(a hung node); ``--ignore-sigterm`` makes it ignore SIGTERM (only SIGKILL stops it);
``--report-threads FILE`` writes the threads torch and OpenMP got there (JSON) once it beats.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import threading

from app.runtime.heartbeat import HeartbeatPublisher
from app.runtime.supervisor import exit_with_supervisor
from app.runtime.transport import TransportConfig, declare_liveliness, open_session


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--name", required=True)
    parser.add_argument("--connect", required=True)
    parser.add_argument("--namespace", required=True)
    parser.add_argument("--period-s", type=float, default=0.1)
    parser.add_argument("--hang-after-s", type=float, default=None)
    parser.add_argument("--ignore-sigterm", action="store_true")
    parser.add_argument("--report-threads", default=None)
    args = parser.parse_args()

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, signal.SIG_IGN if args.ignore_sigterm else lambda *_: stop.set())
    exit_with_supervisor(grace_s=1.0)
    # listening (on a loopback port of the OS's choice) lets gossip join it to the other peers
    session = open_session(TransportConfig(connect=(args.connect,), namespace=args.namespace))
    try:
        token = declare_liveliness(session, args.namespace, args.name)
        heartbeat = HeartbeatPublisher(session, args.namespace, args.name, period_s=args.period_s)
        if args.report_threads is not None:
            import torch

            with open(args.report_threads + ".part", "w") as f:
                json.dump({"torch": torch.get_num_threads(), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")}, f)
            os.replace(args.report_threads + ".part", args.report_threads)  # whole when it appears
        if args.hang_after_s is not None and not stop.wait(args.hang_after_s):
            heartbeat.close()  # the process and its token stay: it looks hung
        while not stop.wait(0.1):  # a timed wait, so the signal handlers get to run
            pass
        heartbeat.close()
        token.undeclare()
    finally:
        session.close()


if __name__ == "__main__":
    main()
