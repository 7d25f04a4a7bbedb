"""Grasp-score training data from the simulator: gripper poses around a held object, closed,
judged by the outcome judge.

One sample is one fresh trial world (object, setting and grip from a ``TrialKey``, as in
``handover trials``). After a random delay (the person's motion goes on, so moving settings
are caught anywhere along their sweep) the arm is placed at a pre-grasp pose 8 cm behind a
sampled gripper pose (a perturbed feasible grasp of the grasp set, or a random pose near the
object), moves onto it along the approach line while tracking the object, and closes. At the
moment it closes the camera renders one frame and perception splits it (1024 object points,
the hand's points) exactly as a policy would see them; the features are those points in the
hand frame (``policy.features.policy_input``). The shared grasp executive then closes,
carries or reopens, and the label is 1 when the judge calls the trial a success (released by
the person, held by both fingers at the goal, no hand contact), else 0.

Training code: it drives ``sim_handover`` (import rules: docs/architecture.md); inference (``policy.grasp_score``)
does not.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import multiprocessing as mp
import time
import traceback
from pathlib import Path

import numpy as np
from tqdm import tqdm

from core.camera import frame_to_points
from core.interface import Action, Observation
from core.suite import HOUSEHOLD_OBJECTS, SETTINGS
from core.transforms import delta_from_pose, invert, limit_delta, make_pose, rotation_about_axis, rotation_angle
from perception.cloud import CloudConfig, split_cloud
from policy.features import FeatureConfig, policy_input
from sim_handover.camera import RaycastCamera
from sim_handover.grasps import with_finger_swaps
from sim_handover.objects import pool_split, resolve_object
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner

DATASET_SCHEMA = "handover.grasp_score_data/1"
KINDS = ("near", "random")  # perturbed feasible grasp / random pose near the object
SPLITS = ("train", "val", "test")
# library objects held out of training: validation picks the threshold, test reports
HELD_OUT_LIBRARY = {"val": ("remote", "spoon"), "test": ("mug", "scissors")}


def split_objects(split: str, pool_objects: int, seed: int) -> tuple[list[str], list[str]]:
    """(library objects, random_urdfs objects) of a split. Validation and test draw from the
    pool's held-out test split (alternately), training from its train split; ``pool_objects``
    of them, a seeded pick (every new pool object costs a grasp-set sampling)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    held_out = {o for objs in HELD_OUT_LIBRARY.values() for o in objs}
    if split == "train":
        library, pool = [o for o in HOUSEHOLD_OBJECTS if o not in held_out], pool_split("train")
    else:
        library, pool = list(HELD_OUT_LIBRARY[split]), pool_split("test")[SPLITS.index(split) - 1::2]
    rng = np.random.default_rng(seed)
    return library, sorted(rng.choice(pool, min(pool_objects, len(pool)), replace=False).tolist())


@dataclasses.dataclass(frozen=True)
class GraspDataConfig:
    features: FeatureConfig = FeatureConfig(hand_points=128)
    cloud: CloudConfig = CloudConfig()
    near_fraction: float = 0.6  # of poses: a perturbed feasible grasp; the rest random near the object
    perturb_m: float = 0.012  # std of the translation perturbation per axis (grasp frame)
    perturb_rad: float = 0.18  # std of the rotation perturbation angle
    # random poses: hand origin to a surface point, out to where a policy waits at its standoff
    random_depth_m: tuple[float, float] = (0.05, 0.22)
    random_lateral_m: float = 0.02
    # moving settings: the arm waits at home this long (uniform) first, so the attempt catches
    # the object anywhere along its sweep (a static object only sways: no wait)
    max_delay_s: float = 1.5
    standoff_m: float = 0.06  # pre-grasp: this far back along the approach
    approach_step_m: float = 0.02  # per policy step on the approach line
    approach_steps: int = 8  # close after this many steps even if the pose is not reached
    close_tolerance_m: float = 0.004
    close_tolerance_rad: float = np.deg2rad(6.0)
    carry_timeout_s: float = 4.0  # after closing: no success by then is a failure
    pose_tries: int = 12  # poses tried per world before giving up (unreachable, pre-grasp in collision)
    min_approach_dot_x: float = -0.1  # as the expert: never approach pointing back at the robot
    max_approach_dot_z: float = 0.5  # ... nor steeply from below

    def __post_init__(self):
        if not 0.0 <= self.near_fraction <= 1.0:
            raise ValueError(f"near_fraction must be in [0, 1], got {self.near_fraction}")
        if self.approach_steps < 1 or self.pose_tries < 1:
            raise ValueError("approach_steps and pose_tries must be >= 1")


@dataclasses.dataclass(frozen=True)
class SampleSpec:
    key: TrialKey
    kind: str  # one of KINDS
    split: str = "train"


def _plausible(T_world_ee: np.ndarray, config: GraspDataConfig) -> bool:
    z = T_world_ee[:3, 2]
    return z[0] > config.min_approach_dot_x and z[2] < config.max_approach_dot_z


def _random_rotation(rng: np.random.Generator, std_rad: float) -> np.ndarray:
    axis = rng.normal(size=3)
    return rotation_about_axis(axis / np.linalg.norm(axis), abs(rng.normal(0.0, std_rad)))


def sample_pose(kind: str, T_world_obj: np.ndarray, grasps_obj: np.ndarray, surface_obj: np.ndarray,
                rng: np.random.Generator, config: GraspDataConfig) -> np.ndarray | None:
    """A gripper pose in the object frame: a perturbed feasible grasp (``near``) or a random
    approach onto a random surface point (``random``); None when none faces the robot."""
    if kind == "near":
        candidates = with_finger_swaps(grasps_obj)
        candidates = [g for g in candidates if _plausible(T_world_obj @ g, config)]
        if not candidates:
            return None
        grasp = candidates[int(rng.integers(len(candidates)))]
        return grasp @ make_pose(rng.normal(0.0, config.perturb_m, 3), _random_rotation(rng, config.perturb_rad))
    R_obj_world = T_world_obj[:3, :3].T
    for _ in range(20):
        z_world = rng.normal(size=3)
        z_world /= np.linalg.norm(z_world)
        y_world = np.cross(z_world, rng.normal(size=3))
        y_world /= np.linalg.norm(y_world)
        R_world = np.stack([np.cross(y_world, z_world), y_world, z_world], axis=1)
        if _plausible(make_pose(rotation=R_world), config):
            break
    else:
        return None
    R = R_obj_world @ R_world
    point = surface_obj[int(rng.integers(len(surface_obj)))]
    depth = rng.uniform(*config.random_depth_m)
    lateral = R[:, :2] @ rng.normal(0.0, config.random_lateral_m, 2)
    return make_pose(point - R[:, 2] * depth + lateral, R)


class ScriptedClose:
    """The data generator's policy: approach a fixed pose in the object frame (privileged
    object pose, aimed one step ahead) and close on it, capturing the features just then."""

    name = "scripted_close"
    needs_camera = False

    def __init__(self, T_obj_ee: np.ndarray, capture, config: GraspDataConfig, policy_dt_s: float):
        self.T_obj_ee, self.capture, self.config, self.dt = T_obj_ee, capture, config, policy_dt_s
        self.steps = 0
        self.closed_at: float | None = None

    def reset(self, seed: int) -> None:
        self.steps = 0
        self.closed_at = None

    def act(self, obs: Observation) -> Action:
        c, s = self.config, obs.privileged
        T_obj = s.T_world_obj.copy()
        T_obj[:3, 3] += s.object_velocity * self.dt
        goal = invert(obs.T_world_ee) @ T_obj @ self.T_obj_ee
        arrived = np.linalg.norm(goal[:3, 3]) < c.close_tolerance_m and rotation_angle(goal[:3, :3]) < c.close_tolerance_rad
        if self.closed_at is None and (arrived or self.steps >= c.approach_steps):
            self.capture(obs)
            self.closed_at = obs.time_s
        self.steps += 1
        delta = limit_delta(goal, c.approach_step_m, np.deg2rad(30.0))
        return Action(delta_from_pose(delta), close=self.closed_at is not None, T_ee_goal=goal)


def _pregrasp_clear(runner: TrialRunner) -> bool:
    w = runner.world
    return not (w.p.getClosestPoints(w.robot, w.object, 0.003) or w.p.getClosestPoints(w.robot, w.hand, 0.005))


def generate_sample(spec: SampleSpec, trial_config: TrialConfig, config: GraspDataConfig,
                    T_obj_ee: np.ndarray | None = None) -> dict:
    """Run one sample; a dict with ``status`` 'ok' (features and label) or why it was skipped.
    ``T_obj_ee``: this gripper pose (object frame) instead of a sampled one."""
    trial_config = dataclasses.replace(trial_config, camera_on=False)
    captured: dict = {}
    try:
        runner = TrialRunner(spec.key, None, trial_config, model=resolve_object(spec.key.object), camera_on=False)
    except ValueError as e:  # e.g. a pool object every grip covers: no handover scene
        return {"status": "no_scene", "error": str(e)}
    try:
        w, rng = runner.world, np.random.default_rng(spec.key.trial_seed + 1)
        camera = _camera(trial_config.camera)
        delay = rng.uniform(0.0, config.max_delay_s) if w.motion.moving else 0.0
        while w.time < delay and runner.physics_step():
            pass
        surface, _ = w.obj.mesh.sample_surface(400, rng)
        home = w.joint_positions()
        given = T_obj_ee
        for _ in range(1 if given is not None else config.pose_tries):
            T_obj_ee = given if given is not None else sample_pose(spec.kind, w.T_world_obj(), runner.grasps_obj,
                                                                   surface, rng, config)
            if T_obj_ee is None:
                continue
            pre = w.T_world_obj() @ T_obj_ee @ make_pose((0, 0, -config.standoff_m))
            w.reset_arm(home)
            q, position_error, rotation_error = w.solve_ik(pre)
            if position_error > 0.003 or rotation_error > 0.05:
                continue
            w.reset_arm(q)
            if _pregrasp_clear(runner):
                break
        else:
            return {"status": "no_pose"}
        w.reference_q = w.joint_positions()

        def capture(obs: Observation) -> None:
            frame = camera.render(w.scene_meshes(), rng, capture_time=w.time)
            points, labels = frame_to_points(frame)
            split = split_cloud(points, labels, config.cloud, rng)
            if len(split.object_points):
                captured["input"] = policy_input(split.object_points, obs.T_world_ee, obs.remaining_steps,
                                                 config.features, rng, split.hand_points)
            captured["T_obj_ee"] = invert(w.T_world_obj()) @ obs.T_world_ee

        policy = ScriptedClose(T_obj_ee, capture, config, trial_config.policy_dt_s)
        runner.policy = policy
        while runner.step():
            if policy.closed_at is not None and (runner.phase == "reopening"
                                                 or w.time - policy.closed_at > config.carry_timeout_s):
                break
        if "input" not in captured:
            return {"status": "no_view" if policy.closed_at is not None else "no_close"}
        j = runner.judge
        outcome = j.outcome if j.done else ("empty" if runner.phase == "reopening" else "not_at_goal")
        return {"status": "ok", "points": captured["input"].points, "labels": captured["input"].labels,
                "label": int(j.done and j.outcome == "success"), "outcome": outcome,
                "T_obj_ee": captured["T_obj_ee"]}
    finally:
        runner.world.close()


@functools.lru_cache(maxsize=2)
def _camera(config) -> RaycastCamera:
    return RaycastCamera(config)  # static rays: built once per process


def _work(args) -> tuple[SampleSpec, dict]:
    spec, trial_config, config = args
    try:
        return spec, generate_sample(spec, trial_config, config)
    except Exception:
        return spec, {"status": "error", "error": traceback.format_exc()}


def sample_specs(library: list[str], pool: list[str], n: int, seed: int, config: GraspDataConfig,
                 split: str = "train") -> list[SampleSpec]:
    """n samples, half on library objects (evenly) and half on pool objects (evenly), all
    five settings in turn; each a distinct trial key."""
    rng = np.random.default_rng(seed)
    groups = [g for g in (library, pool) if g]
    specs = []
    for i in range(n):
        group = groups[i % len(groups)]
        j = i // len(groups)
        obj, setting = group[j % len(group)], SETTINGS[(j // len(group)) % len(SETTINGS)]
        kind = "near" if rng.random() < config.near_fraction else "random"
        specs.append(SampleSpec(TrialKey(obj, setting, i, seed), kind, split))
    return specs


def generate(specs: list[SampleSpec], trial_config: TrialConfig, config: GraspDataConfig, workers: int = 1,
             progress: bool = True, max_wall_s: float | None = None) -> tuple[list[tuple[SampleSpec, dict]], dict]:
    """Run the samples (in worker processes): the usable ones and the counts. With
    ``max_wall_s`` it stops when that time is up and keeps what is done (a time-boxed run)."""
    jobs = [(s, trial_config, config) for s in specs]
    rows, counts, errors = [], {}, []
    start = time.perf_counter()
    bar = tqdm(total=len(jobs), desc="grasp samples", unit="sample", disable=not progress, dynamic_ncols=True)
    stopped_early = False
    with mp.get_context("fork").Pool(workers, maxtasksperchild=50) if workers > 1 else _Serial() as pool:
        for spec, result in pool.imap_unordered(_work, jobs):
            status = f"{spec.split}/{result['status']}"
            counts[status] = counts.get(status, 0) + 1
            if result["status"] == "ok":
                rows.append((spec, result))
            elif result["status"] == "error":
                errors.append(result["error"])
            bar.update()
            bar.set_postfix(ok=len(rows), positive=sum(r["label"] for _, r in rows))
            if max_wall_s is not None and time.perf_counter() - start > max_wall_s:
                stopped_early = True
                break  # leaving the block terminates the workers
    bar.close()
    wall = time.perf_counter() - start
    done = sum(counts.values())
    stats = {"requested": len(specs), "done": done, "stopped_early": stopped_early, "counts": counts,
             "wall_s": wall, "samples_per_s": done / wall if wall > 0 else None, "workers": workers,
             "errors": errors[:3]}
    return rows, stats


def dataset_arrays(rows: list[tuple[SampleSpec, dict]], config: GraspDataConfig) -> dict[str, np.ndarray]:
    rows = sorted(rows, key=lambda r: (r[0].key.object, r[0].key.setting, r[0].key.repeat))
    n = config.features.n_points
    return {
        "points": np.stack([r["points"] for _, r in rows]).astype(np.float32) if rows else np.zeros((0, n, 3), np.float32),
        "point_labels": np.stack([r["labels"] for _, r in rows]) if rows else np.zeros((0, n), np.uint8),
        "label": np.array([r["label"] for _, r in rows], np.uint8),
        "object": np.array([s.key.object for s, _ in rows], dtype=str),
        "setting": np.array([s.key.setting for s, _ in rows], dtype=str),
        "kind": np.array([s.kind for s, _ in rows], dtype=str),
        "outcome": np.array([r["outcome"] for _, r in rows], dtype=str),
        "trial_seed": np.array([s.key.trial_seed for s, _ in rows], np.uint64),
        "T_obj_ee": np.stack([r["T_obj_ee"] for _, r in rows]) if rows else np.zeros((0, 4, 4)),
    }


class _Serial:
    """The Pool interface in this process (workers=1: debuggable, no fork)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def imap_unordered(self, fn, jobs):
        return map(fn, jobs)


def save_dataset(path: Path, data: dict[str, np.ndarray], sidecar: dict) -> None:
    """``path`` (.npz) and ``path`` with .json beside it: seed, config, counts, version."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **data)
    path.with_suffix(".json").write_text(json.dumps({"schema": DATASET_SCHEMA, **sidecar}, indent=1, default=str))


def load_dataset(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such grasp-score dataset")
    with np.load(path) as f:
        missing = {"points", "point_labels", "label", "object"} - set(f.files)
        if missing:
            raise ValueError(f"{path}: not a grasp-score dataset (missing {', '.join(sorted(missing))})")
        return {k: f[k] for k in f.files}


SPLIT_SHARE = {"train": 0.7, "val": 0.15, "test": 0.15}
POOL_OBJECTS = {"train": 40, "val": 10, "test": 10}


def build_datasets(out_dir: Path, samples: int, seed: int, trial_config: TrialConfig = TrialConfig(),
                   config: GraspDataConfig = GraspDataConfig(), workers: int = 1, progress: bool = True,
                   version: str = "", max_wall_s: float | None = None) -> dict[str, Path]:
    """``out_dir/data_<split>.npz`` (+ .json) for train, val and test: ``samples`` in all, the
    splits interleaved in one run so that a time-boxed run (``max_wall_s``) cuts them alike."""
    specs, objects = [], {}
    for k, split in enumerate(SPLITS):
        objects[split] = split_objects(split, POOL_OBJECTS[split], seed)
        n = max(1, int(round(samples * SPLIT_SHARE[split])))
        specs += [(i / n, s) for i, s in enumerate(sample_specs(*objects[split], n, seed * 10 + k, config, split))]
    specs = [s for _, s in sorted(specs, key=lambda fs: fs[0])]
    rows, stats = generate(specs, trial_config, config, workers=workers, progress=progress, max_wall_s=max_wall_s)
    paths = {}
    for split in SPLITS:
        data = dataset_arrays([r for r in rows if r[0].split == split], config)
        paths[split] = out_dir / f"data_{split}.npz"
        library, pool = objects[split]
        save_dataset(paths[split], data, {
            "split": split, "seed": seed, "version": version, "library_objects": library, "pool_objects": pool,
            "n": int(len(data["label"])), "positives": int(data["label"].sum()),
            "config": dataclasses.asdict(config), "trial_config": dataclasses.asdict(trial_config), **stats})
    return paths
