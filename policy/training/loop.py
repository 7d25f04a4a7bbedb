"""``handover train``: the training loop, its checkpoints and its metrics (docs/training.md).

Each iteration: rollouts in worker processes (demonstrations in the bc phase, learner rollouts
later), then ``updates_per_iteration`` (``td3_updates_per_iteration`` in the td3 phase) updates
on batches from the replay buffers, then one
line of metrics appended to ``metrics.jsonl``. Every ``checkpoint_every`` iterations (and at
the end) the run directory gets, each written atomically: the replay buffers, ``state.pt``
(networks, targets, optimisers; the last file written, so a crash leaves the previous
checkpoint whole), ``policy.pt`` (what ``gaddpg`` loads) and ``training.png``; at the end of
each phase ``policy_<phase>.pt``, the actor as that phase left it. With ``[validation]`` on
(policy/training/validation.py) each validated actor is kept as ``snapshots/policy_NNNNN.pt``
and ``policy.pt`` is the one that did best on the validation trials, not the last. ``--resume``
continues after the last checkpoint. Every random choice of an iteration is seeded by the
config's seed and the iteration, so a resumed run makes the choices the uninterrupted run would.
At its start a run writes ``recipe.toml`` (its config spelled out, which ``handover train
--config`` takes back) and ``provenance.json`` (the recipe file, commit, command and seed).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import multiprocessing as mp
import os
import shutil
import signal
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from core.config import toml_text
from core.errors import Terminated
from core.suite import HOUSEHOLD_OBJECTS
from policy.gaddpg import save_policy
from policy.training.agent import Agent
from policy.training.config import SceneConfig, TrainConfig
from policy.training.plot import plot_training, read_metrics
from policy.training.replay import ReplayBuffer
from policy.training.rollout import RolloutJob, RolloutResult, holdable, run_rollout, worker_init
from policy.training.validation import best_row, due, validate
from sim_handover.objects import pool_split
from sim_handover.procedural import PREFIX as PROCEDURAL_PREFIX
from sim_handover.procedural import procedural_names, seed_split
from sim_handover.suites import suite
from sim_handover.trial.runner import TrialKey

STATE_SCHEMA = "handover.train-state/1"
SEARCHED_SCENES = ("objects", "pool_objects", "procedural_objects")  # the scene fields that decide the training objects
MAX_ROLLOUTS_PER_ITERATION = 1000  # trial repeats are numbered scenes.first_repeat + iteration * this + index


def scene_objects(scenes: SceneConfig, seed: int) -> tuple[list[str], list[str]]:
    """(library objects, other objects) of the training scenes: the pool's and the generated
    ones beside the library; held-out validation and test objects refused."""
    train_pool = pool_split("train")
    library, pool, generated = [], [], []
    for name in scenes.objects:
        if name == "library":
            library += HOUSEHOLD_OBJECTS
        elif name == "pool_train":
            pool += train_pool
        elif name == "procedural":
            generated += procedural_names(scenes.procedural_objects, "train")
        elif name in HOUSEHOLD_OBJECTS:
            library.append(name)
        elif name in train_pool:
            pool.append(name)
        elif name in pool_split("test"):
            raise ValueError(f"scenes.objects: {name} is a held-out test object; train on pool_train objects only")
        elif name.startswith(PROCEDURAL_PREFIX):
            split = seed_split(name)
            if split != "train":
                raise ValueError(f"scenes.objects: {name} is of the {split} seeds; train on training seeds only")
            generated.append(name)
        else:
            raise ValueError(f"scenes.objects: unknown {name!r}; library names, pool_NNN, proc-<family>-<seed>, "
                             "'library', 'pool_train' or 'procedural'")
    library, pool, generated = (list(dict.fromkeys(names)) for names in (library, pool, generated))
    if scenes.pool_objects and len(pool) > scenes.pool_objects:
        pick = np.random.default_rng([seed, 7]).choice(len(pool), scenes.pool_objects, replace=False)
        pool = [pool[i] for i in sorted(pick)]
    others = pool + [name for name in generated if name not in pool]
    unknown = [name for name, _ in scenes.object_weights if name not in library + others]
    if unknown:
        raise ValueError(f"scenes.object_weights: {', '.join(unknown)} not among the training objects "
                         "of scenes.objects (object_weights = [] draws them uniformly)")
    return library, others


def iteration_jobs(config: TrainConfig, iteration: int, actor_path: Path | None,
                   objects: tuple[list[str], list[str]]) -> list[RolloutJob]:
    """The rollouts of one iteration (seeded by the config's seed and the iteration) on the
    (library, other) training objects."""
    s, e = config.schedule, config.exploration
    phase = s.phase(iteration)
    rng = np.random.default_rng([config.seed, iteration, 0])
    library, pool = objects
    paper_settings, generated_motions = config.scenes.motions()
    faulty_trial = suite("faults").under_camera(config.trial)
    count = s.demos_per_iteration if phase == "bc" else s.rollouts_per_iteration
    if count > MAX_ROLLOUTS_PER_ITERATION:
        raise ValueError(f"schedule: at most {MAX_ROLLOUTS_PER_ITERATION} rollouts per iteration, got {count}")
    weights = dict(config.scenes.object_weights)
    jobs = []
    for j in range(count):
        from_library = bool(library) and (not pool or rng.random() < config.scenes.library_fraction)
        names = library if from_library else pool
        if phase == "hindsight":
            names = list(config.scenes.hindsight_objects)
        name = _draw_object(names, weights, rng)
        settings = paper_settings
        if generated_motions and (not paper_settings or rng.random() < config.scenes.generated_motion_fraction):
            settings = generated_motions
        key = TrialKey(name, str(settings[rng.integers(len(settings))]),
                       config.scenes.first_repeat + iteration * MAX_ROLLOUTS_PER_ITERATION + j, config.seed)
        trial = config.trial
        if config.scenes.faulty_camera_fraction and rng.random() < config.scenes.faulty_camera_fraction:
            trial = faulty_trial
        if phase == "bc":
            jobs.append(RolloutJob(key, "expert", config.policy, trial,
                                   dart=(e.dart_probability, e.dart_translation_m, e.dart_rotation_rad),
                                   safety_layer=config.safety_layer))
        elif phase == "hindsight":  # the td3 phase's final exploration noise, and no expert
            jobs.append(RolloutJob(key, "hindsight", config.policy, trial, actor_path=str(actor_path),
                                   noise=e.noise(1.0), safety_layer=config.safety_layer))
        else:
            noise = (0.0, 0.0)
            if phase == "td3":
                noise = e.noise(s.td3_index(iteration) / max(s.td3_iterations - 1, 1))
            jobs.append(RolloutJob(key, "learner", config.policy, trial, actor_path=str(actor_path),
                                   noise=noise, expert_steps=int(rng.integers(0, e.expert_init_max_steps + 1)),
                                   safety_layer=config.safety_layer,
                                   hindsight_goals=phase == "td3" and e.hindsight_goals))
    return jobs


def _draw_object(names: list[str], weights: dict[str, float], rng: np.random.Generator) -> str:
    w = np.array([weights.get(name, 1.0) for name in names])
    if np.all(w == 1.0):  # uniform: the draw of a recipe without weights, so its rollouts reproduce
        return str(names[rng.integers(len(names))])
    return str(names[rng.choice(len(names), p=w / w.sum())])


def mixed_batch(expert: ReplayBuffer, onpolicy: ReplayBuffer, config: TrainConfig,
                rng: np.random.Generator) -> dict[str, np.ndarray]:
    """``batch_size`` steps: ``onpolicy_fraction`` of them on-policy (once there are any), the
    rest expert, ``demonstration`` marking the expert's."""
    size = config.optim.batch_size
    n_on = int(round(size * config.optim.onpolicy_fraction)) if len(onpolicy) else 0
    if not len(expert):
        n_on = size
    parts = [dict(b.sample(n, rng), demonstration=np.full(n, b is expert))
             for b, n in ((expert, size - n_on), (onpolicy, n_on)) if n > 0]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device = 'cuda' but no CUDA device is available")
    return torch.device(name)


def _atomic(path: Path, write) -> None:
    """``write(tmp)`` beside ``path``, then the temporary file replaces it: never half a file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    write(tmp)
    tmp.replace(path)


def _atomic_torch_save(obj, path: Path) -> None:
    _atomic(path, functools.partial(torch.save, obj))


def _atomic_write_text(path: Path, text: str) -> None:
    _atomic(path, lambda tmp: tmp.write_text(text))


class RolloutPool:
    """Worker processes for the rollouts (forked before any network is built), or this process."""

    def __init__(self, workers: int):
        # the workers live the whole run: a replacement forked later would inherit the
        # trainer's torch thread pools with their locks held
        self.pool = mp.get_context("fork").Pool(workers, initializer=worker_init) if workers > 1 else None

    def imap(self, fn, items: list):
        """``fn`` of each item, in order, as each is done."""
        return self.pool.imap(fn, items) if self.pool else map(fn, items)

    def map(self, fn, items: list) -> list:
        return list(self.imap(fn, items))

    def __enter__(self) -> "RolloutPool":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.pool is None:
            return
        # nothing is in flight after a map (and when interrupted nothing is worth waiting for):
        # terminate. A close() then join() hung once at the end of a 52-iteration run, its
        # workers exited but never reaped (not reproduced on short runs)
        self.pool.terminate()
        self.pool.join()


def training_objects(config: TrainConfig, pool: RolloutPool, progress: bool = False) -> tuple[list[str], list[str]]:
    """The (library, pool) objects of the scenes that a person can hold out at all."""
    library, pooled = scene_objects(config.scenes, config.seed)
    names = library + pooled
    checks = pool.imap(functools.partial(holdable, trial=config.trial), names)
    ok = dict(zip(names, list(tqdm(checks, total=len(names), desc="holdable objects", unit="object",
                                   disable=not progress, dynamic_ncols=True))))
    library, pooled = [n for n in library if ok[n]], [n for n in pooled if ok[n]]
    if not library and not pooled:
        raise ValueError(f"scenes.objects: none of {', '.join(names[:5])}... can be held out with a grasp left free")
    return library, pooled


def _stored_objects(path: Path, config: TrainConfig) -> tuple[tuple[list[str], list[str]], float | None] | None:
    """The training objects a run found holdable, if ``path`` has them for this config's scenes,
    and the seconds their search took (None from a file written before that was recorded)."""
    if not path.exists():
        return None
    stored = json.loads(path.read_text())
    scenes = _plain(config)["scenes"]
    if stored.get("seed") != config.seed or any(stored.get("scenes", {}).get(k) != scenes[k] for k in SEARCHED_SCENES):
        return None
    return (stored["library"], stored["pool"]), stored.get("search_s")


def _raise_on_sigterm(signum, frame):
    raise Terminated(signum)  # unwinds: the pool is terminated, the last checkpoint stays whole


@dataclasses.dataclass
class RunFiles:
    out: Path

    @property
    def state(self) -> Path:
        return self.out / "state.pt"

    @property
    def policy(self) -> Path:
        return self.out / "policy.pt"

    @property
    def objects(self) -> Path:
        return self.out / "objects.json"

    @property
    def recipe(self) -> Path:
        return self.out / "recipe.toml"

    @property
    def provenance(self) -> Path:
        return self.out / "provenance.json"

    def phase_policy(self, phase: str) -> Path:
        return self.out / f"policy_{phase}.pt"

    def snapshot(self, iteration: int) -> Path:
        return self.out / "snapshots" / f"policy_{iteration:05d}.pt"

    @property
    def rollout_actor(self) -> Path:
        return self.out / "rollout_actor.pt"

    @property
    def metrics(self) -> Path:
        return self.out / "metrics.jsonl"

    @property
    def figure(self) -> Path:
        return self.out / "training.png"

    def replay(self, name: str, iteration: int) -> Path:
        return self.out / f"replay_{name}_{iteration:05d}.npz"


def _check_resumable(stored: dict, config: TrainConfig, path: Path) -> None:
    """The checkpoint's networks and buffers must fit the config; schedules may change."""
    current = _plain(config)
    for section, field in (("policy", None), ("optim", "expert_capacity"), ("optim", "onpolicy_capacity")):
        old = stored[section] if field is None else stored[section][field]
        new = current[section] if field is None else current[section][field]
        if old != new:
            name = f"[{section}]{'.' + field if field else ''}"
            raise ValueError(f"{path}: the checkpoint's {name} differs from the config's; resume with the config "
                             "it was trained with (only schedules may change)")


RECIPE_HEADER = ("The recipe this run was trained with, every field spelled out (provenance.json: the recipe\n"
                 "file, commit and command it came from).\n"
                 "  handover train --config recipe.toml --out DIR repeats it.")


def write_run_record(files: RunFiles, config: TrainConfig, provenance: dict | None, start: int) -> None:
    """recipe.toml (the config, flat) and provenance.json (``provenance`` and the seed) of a run
    starting at iteration ``start``; a resumed run (start > 0) adds its own provenance under
    ``resumed``, since another commit or recipe may run the later iterations."""
    _atomic_write_text(files.recipe, toml_text(_plain(config), RECIPE_HEADER))
    entry = {**(provenance or {}), "seed": config.seed}
    if start and files.provenance.exists():
        record = json.loads(files.provenance.read_text())
        record["resumed"] = [r for r in record.get("resumed", []) if r.get("from_iteration", 0) < start]
        record["resumed"].append({"from_iteration": start, **entry})
    else:
        record = entry
    _atomic_write_text(files.provenance, json.dumps(record, indent=1) + "\n")


def _plain(config: TrainConfig) -> dict:
    """The config as plain JSON values (enums become their values), for files and checkpoints."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def _summarise_rollouts(results: list[RolloutResult]) -> dict:
    outcomes = Counter(r.outcome for r in results)
    goal_errors = [r.goal_error_m for r in results if r.goal_error_m is not None]
    return {"rollouts": len(results), "success": outcomes["success"] / len(results) if results else None,
            "outcomes": dict(outcomes), "steps": int(sum(len(r.episode.get("reward", ())) for r in results)),
            "goal_error_m": float(np.mean(goal_errors)) if goal_errors else None}


def train(config: TrainConfig, out: Path, resume: bool = False, progress: bool = True,
          version: str | None = None, machine: str | None = None, provenance: dict | None = None) -> list[dict]:
    """Train (or continue training) into ``out``; returns the metrics of the iterations run now.
    ``version`` (the software's) and ``machine`` (what ran it) go into every metrics row: a
    resumed run says which code ran which iterations, and where its seconds were spent.
    ``provenance`` (the recipe file, the commit, the command) goes into provenance.json beside
    recipe.toml, the config spelled out (``write_run_record``)."""
    files = RunFiles(Path(out))
    if files.state.exists() and not resume:
        raise FileExistsError(f"{files.state} exists: pass --resume to continue that run, or choose another --out")
    if resume and not files.state.exists():
        raise FileNotFoundError(f"--resume: no checkpoint {files.state} to continue from")
    files.out.mkdir(parents=True, exist_ok=True)
    total = config.schedule.iterations
    with contextlib.ExitStack() as stack:
        previous = signal.signal(signal.SIGTERM, _raise_on_sigterm)
        stack.callback(signal.signal, signal.SIGTERM, previous)
        # forked first, before torch spins up its threads
        pool = stack.enter_context(RolloutPool(config.workers))
        stored = _stored_objects(files.objects, config)
        if stored is None:  # which objects can be held out: minutes for the whole pool (delete
            # objects.json to search again); its time is part of what the recipe costs
            started = time.perf_counter()
            stored = training_objects(config, pool, progress), time.perf_counter() - started
        objects, search_s = stored
        if config.threads:
            torch.set_num_threads(config.threads)
        device = _device(config.device)
        torch.manual_seed(config.seed)  # the initial weights
        agent = Agent(config.policy, config.optim, device)
        n_points = config.policy.features.n_points
        trunk = config.policy.network.trunk
        expert = ReplayBuffer(config.optim.expert_capacity, n_points, trunk)
        onpolicy = ReplayBuffer(config.optim.onpolicy_capacity, n_points, trunk)
        start = 0
        if resume:
            state = torch.load(files.state, map_location=device, weights_only=True)
            if state.get("schema") != STATE_SCHEMA:
                raise ValueError(f"{files.state}: not a {STATE_SCHEMA} checkpoint")
            _check_resumable(state["config"], config, files.state)
            agent.load_state_dict(state["agent"])
            o = config.optim
            expert = ReplayBuffer.load(files.out / state["replay"]["expert"], o.expert_capacity, n_points, trunk)
            onpolicy = ReplayBuffer.load(files.out / state["replay"]["onpolicy"], o.onpolicy_capacity, n_points, trunk)
            start = int(state["iteration"]) + 1
            # iterations after the checkpoint are run again: drop their metrics
            kept = [line for line in (files.metrics.read_text().splitlines() if files.metrics.exists() else [])
                    if line.strip() and json.loads(line)["iteration"] < start]
            _atomic_write_text(files.metrics, "".join(line + "\n" for line in kept))
            best = best_row([json.loads(line) for line in kept])
            if best is not None:  # a validation after the checkpoint may have replaced it
                _select(files, best)
        elif files.metrics.exists():
            files.metrics.unlink()  # a fresh run in a directory without a checkpoint
        _atomic_write_text(files.out / "config.json", json.dumps(_plain(config), indent=1))
        write_run_record(files, config, provenance, start)
        _atomic_write_text(files.objects, json.dumps({"seed": config.seed, "scenes": _plain(config)["scenes"],
                                                      "library": objects[0], "pool": objects[1],
                                                      "search_s": search_s}))
        bar = stack.enter_context(tqdm(total=total, initial=start, desc="train", unit="it", disable=not progress,
                                       dynamic_ncols=True))
        rows = []
        for iteration in range(start, total):
            row = _iteration(config, iteration, agent, pool, objects, expert, onpolicy, files)
            if version is not None:
                row["version"] = version
            if machine is not None:
                row["machine"] = machine
            if due(config, iteration):
                _validate(config, iteration, agent, pool, files, row)
            rows.append(row)
            with files.metrics.open("a") as f:
                f.write(json.dumps(row) + "\n")
            if iteration == total - 1 or config.schedule.phase(iteration + 1) != row["phase"]:
                # the policy as each phase left it: the ablation's BC and BC + DAgger rows
                save_policy(files.phase_policy(row["phase"]), agent.acting_actor, config.policy,
                            meta={"iteration": iteration, "seed": config.seed, "updates": agent.updates})
            if (iteration + 1) % config.schedule.checkpoint_every == 0 or iteration == total - 1:
                _checkpoint(config, iteration, agent, expert, onpolicy, files)
            bar.set_postfix(phase=row["phase"], success=row["success"], bc=row.get("bc_loss"), refresh=False)
            bar.update()
    return rows


def _iteration(config: TrainConfig, iteration: int, agent: Agent, pool: RolloutPool,
               objects: tuple[list[str], list[str]], expert: ReplayBuffer, onpolicy: ReplayBuffer,
               files: RunFiles) -> dict:
    s = config.schedule
    phase = s.phase(iteration)
    torch.manual_seed(int(np.random.SeedSequence([config.seed, iteration, 2]).generate_state(1)[0]))
    rng = np.random.default_rng([config.seed, iteration, 1])
    t0 = time.perf_counter()
    if phase != "bc":
        save_policy(files.rollout_actor, agent.acting_actor.eval(), config.policy)
    results = pool.map(run_rollout, iteration_jobs(config, iteration, files.rollout_actor, objects))
    fresh = []
    for r in results:
        if r.outcome == "error" or not len(r.episode.get("reward", ())):
            continue
        if r.behaviour == "expert":
            episode = r.episode
            expert.add_episode(episode)
        else:
            episode = dict(r.episode, has_expert=r.episode["has_expert"] & config.exploration.dagger_labels)
            onpolicy.add_episode(episode)
        fresh.append(episode)
    t1, cpu1 = time.perf_counter(), time.process_time()  # the scoring below counts as update time
    # this iteration's steps, before the actor trains on them: its loss on states it has not seen
    heldout = agent.heldout_bc_loss({k: np.concatenate([e[k] for e in fresh]) for k in fresh[0]}) if fresh else None
    sums: dict[str, list[float]] = defaultdict(list)
    if phase == "td3" and s.td3_index(iteration) == 0:
        agent.sync_targets()
    if len(expert) or len(onpolicy):
        use_q = phase == "hindsight" or (phase == "td3" and s.td3_index(iteration) >= s.critic_warmup_iterations)
        rl = phase in ("td3", "hindsight")
        updates = s.td3_updates_per_iteration if rl else s.updates_per_iteration
        for u in range(updates):
            batch = mixed_batch(expert, onpolicy, config, rng)
            # the last policy-delay cycle holds one actor update: it reports the critic's Q gap
            metrics = agent.td3_update(batch, use_q, freeze_trunks=phase == "hindsight",
                                       report_q=u >= updates - config.optim.policy_delay) if rl \
                else agent.bc_update(batch)
            for k, v in metrics.items():
                sums[k].append(v)
        # the acting actor's BatchNorm statistics for what it does next (on draws of their own);
        # not in hindsight, whose trunks stay frozen, statistics and all
        if phase != "hindsight":
            stats_rng = np.random.default_rng([config.seed, iteration, 3])
            agent.refresh_statistics([mixed_batch(expert, onpolicy, config, stats_rng)
                                      for _ in range(config.optim.statistics_batches)])
    t2, cpu2 = time.perf_counter(), time.process_time()
    errors = [r.error for r in results if r.error]
    return {"iteration": iteration, "phase": phase, **_summarise_rollouts(results),
            **{k: float(np.mean(v)) for k, v in sums.items()}, "heldout_bc_loss": heldout, "updates": agent.updates,
            "expert_buffer": len(expert), "onpolicy_buffer": len(onpolicy), "rollout_s": t1 - t0,
            "update_s": t2 - t1, "rollout_cpu_s": float(sum(r.cpu_s for r in results)), "update_cpu_s": cpu2 - cpu1,
            "errors": errors[:2]}


def _validate(config: TrainConfig, iteration: int, agent: Agent, pool: RolloutPool, files: RunFiles,
              row: dict) -> None:
    """Snapshot the actor, run the validation trials, add their figures to ``row``; the
    snapshot becomes ``policy.pt`` if it did at least as well as every earlier one."""
    snapshot = files.snapshot(iteration)
    snapshot.parent.mkdir(exist_ok=True)
    save_policy(snapshot, agent.acting_actor.eval(), config.policy,
                meta={"iteration": iteration, "seed": config.seed, "updates": agent.updates})
    row.update(validate(config, snapshot, pool.map))
    if best_row(read_metrics(files.metrics) + [row]) is row:
        _select(files, row)


def _select(files: RunFiles, row: dict) -> None:
    """``policy.pt``: the snapshot of the validated ``row``."""
    _atomic(files.policy, functools.partial(shutil.copyfile, files.snapshot(row["iteration"])))


def _checkpoint(config: TrainConfig, iteration: int, agent: Agent, expert: ReplayBuffer, onpolicy: ReplayBuffer,
                files: RunFiles) -> None:
    replay = {"expert": files.replay("expert", iteration).name, "onpolicy": files.replay("onpolicy", iteration).name}
    expert.save(files.out / replay["expert"])
    onpolicy.save(files.out / replay["onpolicy"])
    _atomic_torch_save({"schema": STATE_SCHEMA, "iteration": iteration, "agent": agent.state_dict(),
                        "config": _plain(config), "replay": replay}, files.state)
    for old in files.out.glob("replay_*.npz"):  # only the checkpoint's own buffers are kept
        if old.name not in replay.values():
            old.unlink()
    if not config.validation.every:  # with validation, policy.pt is the best snapshot
        save_policy(files.policy, agent.acting_actor, config.policy,
                    meta={"iteration": iteration, "seed": config.seed, "updates": agent.updates})
    plot_training(files.metrics, files.figure)
