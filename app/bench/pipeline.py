"""Live-pipeline bench: camera clouds over Zenoh to a perception node in another process.

:func:`bench_transport_perception` starts :func:`app.nodes.perception_node.run_perception_node`
in a separate (spawned) process whose session listens on an explicit free ``127.0.0.1`` port;
this process connects to it, publishes synthetic labelled clouds at a fixed rate and times
every ``perception/track`` that comes back.

Clock: ``capture_time_s`` is ``time.time()`` at publish and the latency is ``time.time()`` at
receipt minus it. Both processes run on one host, so they share that wall clock; across
machines this would need synchronised clocks.

Figures (Bench JSON entries, :func:`app.bench.benches.stats` style):
``transport_perception_latency_ms`` (capture -> track received, end to end),
``perception_node_step_ms`` (``perception_step`` inside the node process, sent back at the end
over a multiprocessing queue), ``transport_perception_overhead_ms`` (latency minus step time,
per frame: serialisation, Zenoh both ways, queueing) and ``frames_lost`` (published but not
answered within ``lost_after_s``). Warm-up frames are excluded from all of them.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import threading
import time

import numpy as np

from app.nodes.perception_node import run_perception_node
from app.runtime.messages import Array, CameraCloud, Codec, Decoder, Header, PerceptionTrack, topics
from app.runtime.transport import TransportConfig, free_loopback_port, open_session
from perception.cloud import HAND_LABEL, OBJECT_LABEL
from perception.pipeline import PerceptionConfig

BACKGROUND_LABEL = 0
REMOTE_SIZE_M = (0.18, 0.05, 0.02)  # a TV remote


def _box_surface(rng: np.random.Generator, size, n: int) -> np.ndarray:
    """n points uniformly on the surface of an axis-aligned box centred at the origin."""
    sx, sy, sz = size
    areas = np.array([sy * sz, sy * sz, sx * sz, sx * sz, sx * sy, sx * sy])
    face = rng.choice(6, n, p=areas / areas.sum())
    p = (rng.random((n, 3)) - 0.5) * np.asarray(size)
    axis = face // 2
    sign = np.where(face % 2 == 0, -0.5, 0.5)
    p[np.arange(n), axis] = sign * np.asarray(size)[axis]
    return p


def synthetic_cloud(t: float, rng: np.random.Generator, *, seq: int = 0, capture_time_s: float | None = None,
                    n_object: int = 1024, n_hand: int = 300, n_background: int = 500,
                    noise_m: float = 0.001, trial_uid: str = "") -> CameraCloud:
    """A labelled cloud like one focus-rectangle frame: a remote-sized box held in the
    workspace and moving slowly (~5 cm sway, ~0.05 m/s), a hand blob gripping one end, and
    table / far background points (label 0, outside the workspace crop). World frame."""
    centre = np.array([0.6 + 0.05 * math.sin(0.5 * t), 0.05 * math.sin(0.3 * t), 0.30 + 0.02 * math.sin(0.7 * t)])
    obj = centre + _box_surface(rng, REMOTE_SIZE_M, n_object) + rng.normal(0, noise_m, (n_object, 3))
    hand_centre = centre + np.array([REMOTE_SIZE_M[0] / 2 + 0.03, 0.0, 0.01])
    hand = hand_centre + rng.normal(0, 1, (n_hand, 3)) * np.array([0.025, 0.02, 0.03])
    n_table = n_background // 2
    table = np.column_stack([rng.uniform(0.3, 1.0, n_table), rng.uniform(-0.4, 0.4, n_table),
                             rng.normal(0.0, noise_m, n_table)])
    n_far = n_background - n_table
    far = np.column_stack([rng.uniform(1.5, 2.5, n_far), rng.uniform(-1.0, 1.0, n_far), rng.uniform(0.0, 1.5, n_far)])
    points = np.concatenate([obj, hand, table, far]).astype(np.float32)
    labels = np.concatenate([np.full(n_object, OBJECT_LABEL), np.full(n_hand, HAND_LABEL),
                             np.full(n_background, BACKGROUND_LABEL)]).astype(np.uint8)
    T = np.eye(4)
    T[:3, 3] = (1.6, 0.0, 0.6)
    return CameraCloud(
        header=Header(source="camera", seq=seq, capture_time_s=time.time() if capture_time_s is None else capture_time_s),
        points_m=Array.from_numpy(points), labels=Array.from_numpy(labels), T_world_camera=Array.from_numpy(T),
        trial_uid=trial_uid,
    )


def _stats(values, unit: str, **extra) -> dict:
    v = np.asarray(values, dtype=float)
    if len(v) == 0:
        return {"median": float("nan"), "p95": float("nan"), "p99": float("nan"), "min": float("nan"),
                "max": float("nan"), "n": 0, "unit": unit, **extra}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "p99": float(np.percentile(v, 99)),
            "min": float(v.min()), "max": float(v.max()), "n": int(len(v)), "unit": unit, **extra}


def bench_transport_perception(frames: int = 1000, fps: float = 30.0, points: int = 1024, soak_s: float = 0.0, *,
                               warmup: int = 30, namespace: str = "bench", lost_after_s: float = 1.0,
                               start_timeout_s: float = 60.0, config: PerceptionConfig = PerceptionConfig()) -> dict:
    """Bench JSON entries for camera/cloud -> perception node (other process) -> perception/track.

    ``points`` object points per cloud (plus 300 hand and 500 background points);
    ``soak_s`` > 0 stretches the measured phase to at least that many seconds at ``fps``.
    """
    if frames < 1 or fps <= 0:
        raise ValueError("frames must be >= 1 and fps > 0")
    measured = max(frames, math.ceil(soak_s * fps)) if soak_s > 0 else frames
    period = 1.0 / fps
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    ctx = mp.get_context("spawn")
    stop_event, ready_event, results = ctx.Event(), ctx.Event(), ctx.Queue()
    node_transport = TransportConfig(listen=(endpoint,), namespace=namespace)
    proc = ctx.Process(target=run_perception_node, name="perception-node", daemon=True,
                       args=(node_transport, config),
                       kwargs={"duration_s": start_timeout_s + 3 * measured * period + 120.0,
                               "stop_event": stop_event, "ready_event": ready_event, "result_queue": results})
    proc.start()
    session = None
    sub = None
    try:
        if not ready_event.wait(start_timeout_s):
            raise RuntimeError(f"perception node did not start within {start_timeout_s} s")
        session = open_session(TransportConfig(listen=(), connect=(endpoint,), namespace=namespace))
        codec, decoder = Codec(), Decoder(PerceptionTrack)
        lock = threading.Lock()
        sent: dict[float, tuple[int, float]] = {}  # capture_time_s -> (cloud seq, publish perf time)
        answered: dict[int, tuple[float, float]] = {}  # cloud seq -> (latency s, answer perf time - publish)
        first_answer = threading.Event()

        def on_track(sample):
            t_rx, perf_rx = time.time(), time.perf_counter()
            msg = decoder.decode(sample.payload)
            if msg is None:
                return
            with lock:
                entry = sent.get(msg.header.capture_time_s)
                if entry is not None and entry[0] not in answered:
                    answered[entry[0]] = (t_rx - msg.header.capture_time_s, perf_rx - entry[1])
            first_answer.set()

        sub = session.declare_subscriber(topics.key(namespace, topics.PERCEPTION_TRACK), on_track)
        pub = session.declare_publisher(topics.key(namespace, topics.CAMERA_CLOUD))
        rng = np.random.default_rng(0)
        t_start = time.perf_counter()

        def publish(seq: int) -> None:
            t_sim = time.perf_counter() - t_start
            capture = time.time()
            msg = synthetic_cloud(t_sim, rng, seq=seq, capture_time_s=capture, n_object=points)
            payload = codec.encode(msg)
            with lock:
                sent[capture] = (seq, time.perf_counter())
            pub.put(payload)

        # Handshake: clouds until one is answered (Zenoh routes the subscription in the background).
        seq = 0
        deadline = time.monotonic() + 15.0
        next_t = time.perf_counter()
        while not first_answer.is_set():
            if time.monotonic() > deadline:
                raise RuntimeError("perception node never answered a cloud within 15 s")
            publish(seq)
            seq += 1
            next_t += period
            first_answer.wait(max(0.0, next_t - time.perf_counter()))
        handshake = seq
        first_measured = handshake + warmup
        total = first_measured + measured
        next_t = t_loop = time.perf_counter()
        rss = []
        try:
            import psutil
            node_ps = psutil.Process(proc.pid)
        except Exception:
            node_ps = None
        while seq < total:
            if seq == first_measured and node_ps is not None:
                rss.append(node_ps.memory_info().rss)
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            publish(seq)
            seq += 1
            next_t += period
        if node_ps is not None:
            rss.append(node_ps.memory_info().rss)
        publish_elapsed = time.perf_counter() - t_loop
        # wait for the stragglers, at most lost_after_s
        end = time.perf_counter() + lost_after_s
        while time.perf_counter() < end:
            with lock:
                if all(s in answered for s in range(first_measured, total)):
                    break
            time.sleep(0.01)
        stop_event.set()
        node_stats = results.get(timeout=15.0)
        proc.join(timeout=10.0)
        with lock:
            got = {s: answered[s] for s in range(first_measured, total) if s in answered}
        on_time = {s: v for s, v in got.items() if v[1] <= lost_after_s}
        lat_ms = [v[0] * 1e3 for v in on_time.values()]
        steps = node_stats["step_times_s"]
        step_ms = [steps[s] * 1e3 for s in range(first_measured, total) if s in steps]
        overhead_ms = [(on_time[s][0] - steps[s]) * 1e3 for s in on_time if s in steps]
        lost = measured - len(on_time)
        common = {"frames": measured, "fps": fps, "warmup": warmup, "object_points": points,
                  "node": "separate process (spawn), Zenoh peer on 127.0.0.1"}
        out = {
            "transport_perception_latency_ms": _stats(lat_ms, "ms", clock="time.time (one host)", **common),
            "perception_node_step_ms": _stats(step_ms, "ms", **common),
            "transport_perception_overhead_ms": _stats(overhead_ms, "ms", what="latency minus node step time",
                                                       **common),
            "frames_lost": {"median": lost, "p95": lost, "p99": lost, "unit": "frames", "n": measured,
                            "lost_after_s": lost_after_s, "late": len(got) - len(on_time),
                            "node_overflow": node_stats["overflow"], "node_errors": node_stats["errors"],
                            "node_decoder_drops": sum(node_stats["decoder"].values()),
                            "achieved_fps": (total - handshake) / max(publish_elapsed, 1e-9)},
        }
        if len(rss) == 2:
            growth = (rss[1] - rss[0]) / 2**20
            out["perception_node_rss_growth_mb"] = {"median": growth, "p95": growth, "p99": growth, "unit": "MiB",
                                                    "n": 1, "rss_end_mb": rss[1] / 2**20, **common}
        return out
    finally:
        stop_event.set()
        if sub is not None:
            try:
                sub.undeclare()
            except Exception:
                pass
        if session is not None:
            session.close()
        proc.join(timeout=10.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=5.0)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5.0)
        results.close()
        results.join_thread()


if __name__ == "__main__":  # pragma: no cover - manual run
    import json
    import sys

    n = int(sys.argv[1]) if len(sys.argv) > 1 else 1000
    print(json.dumps(bench_transport_perception(frames=n), indent=2))
