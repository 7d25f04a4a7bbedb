"""``handover bench``: measured figures as Bench JSON (docs/architecture.md), one entry per figure."""

from __future__ import annotations

import dataclasses
import itertools
import os
import time

import numpy as np

from app.version import machine_description, software_version
from core.camera import frame_to_points
from core.provenance import command_line
from core.suite import HOUSEHOLD_OBJECTS, MOVING_SETTINGS, SETTINGS
from sim_handover.camera import RaycastCamera
from sim_handover.expert import ExpertPlanner
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner, build_world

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
    # one untimed trial first: imports, mesh files and grasp sets load once per process
    TrialRunner(TrialKey(HOUSEHOLD_OBJECTS[0], SETTINGS[0], trials, seed), ExpertPlanner(), config).run()
    factors, sim_total, wall_total = [], 0.0, 0.0
    keys = itertools.islice(itertools.cycle(itertools.product(HOUSEHOLD_OBJECTS, SETTINGS)), trials)
    for i, (obj, setting) in enumerate(keys):
        t0 = time.perf_counter()
        result = TrialRunner(TrialKey(obj, setting, i, seed), ExpertPlanner(), config).run()
        wall = time.perf_counter() - t0  # scene set-up included: it is part of every trial
        factors.append(result.sim_time_s / wall)
        sim_total, wall_total = sim_total + result.sim_time_s, wall_total + wall
    return {
        "sim_realtime_factor": stats(factors, "x", camera_fps=config.camera.fps, overall=sim_total / wall_total,
                                     note="simulated seconds per wall second per trial, one core, camera on, "
                                          "expert policy; 'overall' = total simulated / total wall time"),
    }


class _GroundTruthCamera:
    """Stands in for a trial's camera: returns the noisy frame and records, for the same
    instant, the centroid of the object's visible surface in a noise-free render and the
    true object centre."""

    def __init__(self, camera: RaycastCamera, world):
        self.camera, self.world = camera, world
        self.ideal = RaycastCamera(dataclasses.replace(camera.config, noise_std_base_m=0.0,
                                                       noise_std_quadratic=0.0, dropout_prob=0.0))
        self.truth: dict[float, tuple[np.ndarray, np.ndarray, bool]] = {}

    def render(self, meshes, rng, capture_time=0.0, noise=True):
        ideal_points, ideal_labels = frame_to_points(self.ideal.render(meshes, rng, capture_time, noise=False))
        visible = ideal_points[ideal_labels == 1]
        if len(visible):
            self.truth[capture_time] = (visible.mean(axis=0), self.world.T_world_obj()[:3, 3], self.world.released)
        return self.camera.render(meshes, rng, capture_time, noise)


def bench_perception(config: TrialConfig, repeats: int, seed: int) -> dict:
    """Tracking error against ground truth while the person holds the object, per setting
    kind, for the Kalman track and for the raw centroid of each frame."""
    from perception.pipeline import Perception

    config = dataclasses.replace(config, camera_on=True)
    errors = {kind: {"track": [], "raw": [], "track_vs_centre": []} for kind in ("static", "moving")}
    step_ms = []
    objects = HOUSEHOLD_OBJECTS[:repeats] if repeats < len(HOUSEHOLD_OBJECTS) else HOUSEHOLD_OBJECTS
    for obj in objects:
        for setting in SETTINGS:
            kind = "moving" if setting in MOVING_SETTINGS else "static"
            runner = TrialRunner(TrialKey(obj, setting, 0, seed), ExpertPlanner(), config)
            truth_camera = _GroundTruthCamera(runner.camera, runner.world)
            runner.camera = truth_camera
            perception = Perception()
            try:
                while runner.step():
                    for frame in runner.frames:
                        points, labels = frame_to_points(frame)
                        t0 = time.perf_counter()
                        track = perception.step(points, labels, frame.capture_time)
                        step_ms.append((time.perf_counter() - t0) * 1e3)
                        truth = truth_camera.truth.get(frame.capture_time)
                        if truth is None or truth[2] or track.status != "tracking":
                            continue  # released, or no view: nothing to compare
                        visible, centre, _ = truth
                        errors[kind]["track"].append(np.linalg.norm(track.position - visible))
                        errors[kind]["raw"].append(np.linalg.norm(track.measured_centroid - visible))
                        errors[kind]["track_vs_centre"].append(np.linalg.norm(track.position - centre))
                    runner.frames.clear()
            finally:
                runner.world.close()

    def rmse(values, what):
        v = np.asarray(values)
        return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "p99": float(np.percentile(v, 99)),
                "rmse": float(np.sqrt(np.mean(v**2))), "n": int(len(v)), "unit": "m", "note": what}

    results = {"perception_step_ms": stats(step_ms, "ms", note="crop, clean, split, resample, Kalman update")}
    for kind, e in errors.items():
        results[f"tracking_error_{kind}_m"] = rmse(e["track"], "Kalman track vs centroid of the visible surface (noise-free render)")
        results[f"raw_centroid_error_{kind}_m"] = rmse(e["raw"], "raw centroid of the noisy frame vs the same ground truth")
        results[f"track_vs_object_centre_{kind}_m"] = rmse(e["track_vs_centre"], "Kalman track vs the object's true centre (one-view bias included)")
    return results


def run_benchmarks(which: str, trials: int, frames: int, seed: int, objects: int = 10,
                   pipeline_frames: int = 1000, soak_s: float = 0.0, browsers: int = 0,
                   browser_priority: str = "idle", browser_rounds: int = 2, policy_threads: int = 2,
                   policy_trunk: str = "cpu", policy_updates: int = 10) -> dict:
    config = TrialConfig()
    results = {}
    if which == "faults":  # node processes and wall-clock trials: on its own
        from app.bench.faults import bench_faults

        return _bench_document(bench_faults(), seed)
    if which in ("pipeline", "all"):  # two processes: before pinning this one to a core
        from app.bench.pipeline import bench_transport_perception
        from app.bench.stages import bench_pipeline_stages

        results.update(bench_transport_perception(frames=pipeline_frames, fps=30.0, soak_s=soak_s))
        if browsers:  # the stage bench, alone and watched, in alternating rounds
            from app.bench.browsers import bench_pipeline_browsers

            results.update(bench_pipeline_browsers(frames=pipeline_frames, fps=30.0, browsers=browsers,
                                                   browser_priority=browser_priority, rounds=browser_rounds))
        else:
            results.update(bench_pipeline_stages(frames=pipeline_frames, fps=30.0))
    if which in ("policy", "all"):  # its threads: before pinning this process to a core
        from app.bench.policy import bench_policy
        from app.policies import DEFAULT_CHECKPOINT
        from policy.pointnet import TrunkConfig

        # the shipped checkpoint's own figures come with its own (cpu) trunk only
        checkpoint = DEFAULT_CHECKPOINT if policy_trunk == "cpu" else None
        results.update(bench_policy(trunk=TrunkConfig.named(policy_trunk), updates=policy_updates,
                                    threads=policy_threads, seed=seed, checkpoint=checkpoint))
    _one_core()
    if which in ("sim", "all"):
        results.update(bench_camera(config, frames, seed))
        results.update(bench_throughput(config, trials, seed))
    if which in ("perception", "all"):
        results.update(bench_perception(config, repeats=objects, seed=seed))
    for name, r in results.items():
        if not isinstance(r, dict) or "median" not in r:
            continue
        rmse = f"  rmse {r['rmse']:.4f}" if "rmse" in r else ""
        print(f"{name:32s} median {r['median']:9.4f} {r['unit']:6s} p95 {r['p95']:9.4f}  p99 {r['p99']:9.4f}{rmse}  (n={r['n']})")
    return _bench_document(results, seed)


def _bench_document(results: dict, seed: int) -> dict:
    """The Bench JSON: the figures with the command line, seed, software and machine that
    measured them."""
    return {"schema": BENCH_SCHEMA, "command": command_line(), "seed": seed, "version": software_version(),
            "machine": machine_description(), "results": results}
