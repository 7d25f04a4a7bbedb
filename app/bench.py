"""``handover bench``: measured figures as Bench JSON (DESIGN.md), one entry per figure."""

from __future__ import annotations

import dataclasses
import itertools
import os
import time

import numpy as np

from app.version import software_version
from sim_handover.camera import RaycastCamera, frame_to_points
from sim_handover.expert import ExpertPlanner
from sim_handover.motions import SETTINGS
from sim_handover.objects import HOUSEHOLD_OBJECTS
from sim_handover.trial import TrialConfig, TrialKey, TrialRunner, build_world

BENCH_SCHEMA = "handover.bench/1"


def stats(values, unit: str, **extra) -> dict:
    v = np.asarray(values, dtype=float)
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "p99": float(np.percentile(v, 99)),
            "min": float(v.min()), "max": float(v.max()), "n": int(len(v)), "unit": unit, **extra}


def _one_core() -> None:
    """Pin to one core, as the throughput target is stated per core."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})


def bench_camera(config: TrialConfig, frames: int, seed: int) -> dict:
    world, _ = build_world(TrialKey("medicine_box", "middle", 0, seed), config)
    camera = RaycastCamera(config.camera)
    rng = np.random.default_rng(seed)
    per_frame = int(round(config.world.physics_hz / config.camera.fps))
    render_ms, points_ms, object_points = [], [], []
    try:
        for _ in range(frames):
            for _ in range(per_frame):
                world.step()
            t0 = time.perf_counter()
            frame = camera.render(world.scene_meshes(), rng, capture_time=world.time)
            t1 = time.perf_counter()
            points, labels = frame_to_points(frame)
            t2 = time.perf_counter()
            render_ms.append((t1 - t0) * 1e3)
            points_ms.append((t2 - t1) * 1e3)
            object_points.append(int((labels == 1).sum()))
    finally:
        world.close()
    c = config.camera
    return {
        "camera_frame_ms": stats(render_ms, "ms", resolution=f"{c.width}x{c.height}",
                                 roi=c.roi_min is not None, note="scene mesh gather + ray cast + noise"),
        "camera_points_ms": stats(points_ms, "ms", note="frame to labelled world point cloud"),
        "camera_object_points": stats(object_points, "points", note="object points per frame, middle setting"),
    }


def bench_throughput(config: TrialConfig, trials: int, seed: int) -> dict:
    config = dataclasses.replace(config, camera_on=True)
    factors = []
    keys = itertools.islice(itertools.cycle(itertools.product(HOUSEHOLD_OBJECTS, SETTINGS)), trials)
    for i, (obj, setting) in enumerate(keys):
        runner = TrialRunner(TrialKey(obj, setting, i, seed), ExpertPlanner(), config)
        t0 = time.perf_counter()
        result = runner.run()
        wall = time.perf_counter() - t0
        factors.append(result.sim_time_s / wall)
    return {
        "sim_realtime_factor": stats(factors, "x", camera_fps=config.camera.fps,
                                     note="simulated seconds per wall second, one core, camera on, expert policy"),
    }


def run_benchmarks(which: str, trials: int, frames: int, seed: int) -> dict:
    _one_core()
    config = TrialConfig()
    results = {}
    if which in ("sim", "all"):
        results.update(bench_camera(config, frames, seed))
        results.update(bench_throughput(config, trials, seed))
    for name, r in results.items():
        print(f"{name:24s} median {r['median']:9.3f} {r['unit']:7s} p95 {r['p95']:9.3f}  p99 {r['p99']:9.3f}  (n={r['n']})")
    return {"schema": BENCH_SCHEMA, "version": software_version(), "results": results}
