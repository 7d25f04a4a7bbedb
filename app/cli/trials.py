"""Trial commands: ``handover trials``, ``compare``, ``ablation``, ``trace`` and ``gate-trials``.

The simulator is imported inside each command, so that starting a robot-side node does not load it.
"""

from __future__ import annotations

import contextlib
import functools
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import tyro

from app.cli.common import check_policy, choose, write_json
from app.policies import checkpoint_of, make_policy
from app.version import machine_description, software_version
from core.config import as_dict, differing_fields, load_config
from core.errors import InputError, PipelineError, UsageError
from core.suite import HOUSEHOLD_OBJECTS, SETTINGS

if TYPE_CHECKING:
    from sim_handover.trial.runner import TrialConfig


def trials(
    policy: str,
    suite: str | None = None,
    objects: str = "all",
    settings: str = "all",
    repeats: int | None = None,
    seed: int = 0,
    object_spec: Path | None = None,
    trial_spec: Path | None = None,
    mode: Literal["lockstep", "realtime"] = "lockstep",
    workers: int = 1,
    db: Path | None = None,
    participant: str | None = None,
    video: Path | None = None,
    out: Path | None = None,
    config: Path | None = None,
    progress: bool = True,
) -> None:
    """Batch evaluation: every object x setting x repeat; prints the object x setting table.

    Args:
        policy: expert, servo, gaddpg (the shipped checkpoint) or a gaddpg checkpoint path (*.pt).
        suite: a named suite with its own objects, settings, repeats, seed and camera: paper,
            generalization, faults or validation (sim_handover/suites.py); replaces --objects,
            --settings and --seed, and --repeats unless given (more repeats of the suite's
            trials, for comparisons that need more paired trials than the suite holds).
        objects: 'all' (the paper's ten), comma-separated library names / pool_NNN (random_urdfs
            pool) / proc-<family>-<seed>, or procedural:N (N generated objects, training seeds).
        settings: 'all' (the paper's five: left, middle, right, left_to_right, right_to_left),
            comma-separated names / gen-<family>-<seed>, or random:N (N generated motions).
        repeats: trials per object and setting (default 1, or the suite's).
        seed: batch seed; each trial's seed derives from it, the object, setting and repeat.
        object_spec: TOML file of a user object (mesh or URDF); replaces --objects.
        trial_spec: a user motion: TOML (timed waypoints) or CSV (motion capture); replaces --settings.
        mode: lockstep (in-process, simulated time), or realtime: through the live pipeline
            (perception, policy and safety nodes over Zenoh), in wall-clock time.
        workers: parallel trial processes.
        db: study database (SQLite) to record every trial into as it finishes, with its events.
        participant: pseudonymous participant code the trials belong to (created if new).
        video: folder for one GIF clip per trial.
        out: write the Trials JSON here.
        config: TOML overriding the trial configuration ([world], [camera], [judge], ...).
        progress: show the progress bar.
    """
    from sim_handover.mocap import load_motion_spec
    from sim_handover.objects import load_object_spec
    from sim_handover.trial.batch import expand_trials, format_table, refused_objects, trials_document
    from sim_handover.trial.runner import TrialConfig

    if seed < 0 or (repeats is not None and repeats < 1) or workers < 1:
        raise UsageError(f"--seed must be >= 0, --repeats and --workers >= 1 (got {seed}, {repeats}, {workers})")
    check_policy(policy)
    make_policy(policy)  # fail early on a missing or unreadable checkpoint
    if mode == "realtime" and (workers > 1 or trial_spec or video):
        raise UsageError("--mode realtime runs one trial at a time through the live pipeline: "
                         "it takes no --workers, --trial-spec or --video")
    if participant is not None and db is None:
        raise UsageError("--participant needs --db")
    trial_config = load_config(TrialConfig, config)
    spec = load_motion_spec(trial_spec, trial_config.motion) if trial_spec else None
    if object_spec:
        load_object_spec(object_spec)  # fail early, with the file's own message
    if suite is not None:
        trial_config, object_names, setting_names, repeats, seed = _suite_trials(
            suite, trial_config, objects, settings, repeats, seed, object_spec, trial_spec)
    else:
        repeats = 1 if repeats is None else repeats
        object_names = [str(object_spec)] if object_spec else choose(objects, HOUSEHOLD_OBJECTS, "object")
        setting_names = [spec.name] if spec else choose(settings, SETTINGS, "setting")
    started = time.perf_counter()
    refused = refused_objects(object_names, trial_config, workers, progress)
    timing_s = {"objects": time.perf_counter() - started}
    for name, reason in refused.items():
        print(f"refused {name}: {reason}", file=sys.stderr)
    keys = expand_trials([o for o in object_names if o not in refused], setting_names, repeats, seed)
    if not keys:
        raise InputError("no object left to offer: " + "; ".join(refused.values()))
    with contextlib.ExitStack() as stack:
        record = None
        if db is not None:
            from study.store import StudyStore

            store = stack.enter_context(StudyStore(db))
            participant_id = _participant_id(store, participant) if participant else None
            session_id = store.start_session(policy, software_version(), seed=seed, mode=mode,
                                             config=as_dict(trial_config), participant_id=participant_id)
            stack.callback(store.end_session, session_id)
            record = functools.partial(_record_trial, store, session_id)
        started = time.perf_counter()
        if mode == "realtime":
            results = _realtime_trials(keys, policy, trial_config, config, progress, record)
        else:
            results = lockstep_trials(keys, policy, trial_config, spec, video, workers, progress, record)
        timing_s["trials"] = time.perf_counter() - started
    doc = trials_document(results, policy=policy, checkpoint=checkpoint_of(policy), version=software_version(), seed=seed,
                          mode=mode, config=as_dict(trial_config), machine=machine_description(), suite=suite,
                          refused=refused, timing_s=timing_s)
    print(format_table(doc))
    errors = [t for t in doc["trials"] if t["outcome"] == "error"]
    for t in errors[:3]:
        print(f"\nerror in {t['object']}/{t['setting']}/r{t['repeat']}:\n{t['error']}", file=sys.stderr)
    if out:
        write_json(out, doc)


def _suite_trials(name: str, trial_config: TrialConfig, objects: str, settings: str, repeats: int | None, seed: int,
                  object_spec: Path | None = None, trial_spec: Path | None = None):
    """A named suite's (trial config under its camera, objects, settings, repeats, seed); the
    other arguments are the command's, refused when they would override the suite's."""
    from sim_handover.suites import suite

    if (objects, settings, seed) != ("all", "all", 0) or object_spec or trial_spec:
        raise UsageError("--suite brings its own objects, settings and seed: "
                         "no --objects, --settings, --seed, --object-spec or --trial-spec")
    try:
        named = suite(name, repeats)
    except KeyError as e:
        raise UsageError(e.args[0]) from None
    return named.under_camera(trial_config), list(named.objects), list(named.settings), named.repeats, named.seed


def _record_trial(store, session_id: int, result) -> None:
    from sim_handover.trial.batch import trial_record

    store.record_trial(session_id, trial_record(result), getattr(result, "events", ()))


def _participant_id(store, code: str) -> int:
    existing = [p["id"] for p in store.participants() if p["code"] == code]
    return existing[0] if existing else store.add_participant(code)


def lockstep_trials(keys, policy: str, trial_config: TrialConfig, spec=None, video: Path | None = None,
                    workers: int = 1, progress: bool = True, record=None) -> list:
    """The trials in lock-step, through the same safety stage as the live safety node."""
    from sim_handover.trial.batch import BatchJob, run_batch
    from sim_handover.trial.lockstep import LockstepSafety

    make = functools.partial(make_policy, policy, expert=trial_config.expert)
    jobs = [BatchJob(k, make, trial_config, spec, video, LockstepSafety) for k in keys]
    return run_batch(jobs, workers=workers, progress=progress, on_result=record)


def _realtime_trials(keys, policy: str, trial_config: TrialConfig, config: Path | None, progress: bool, record):
    from tqdm import tqdm

    from app.runtime.realtime import run_realtime_trials

    bar = tqdm(total=len(keys), desc="trials (realtime)", unit="trial", disable=not progress, dynamic_ncols=True)

    def on_result(result) -> None:
        bar.update()
        if record is not None:
            record(result)

    try:
        results, stats = run_realtime_trials(keys, policy, functools.partial(make_policy, policy, expert=trial_config.expert),
                                             trial_config, config_file=config, on_result=on_result)
    except RuntimeError as e:
        raise PipelineError(str(e)) from None
    finally:
        bar.close()
    if stats["overruns"]:
        print(f"warning: the simulator fell behind wall-clock time {stats['overruns']} times", file=sys.stderr)
    return results


def compare(a: tyro.conf.Positional[Path], b: tyro.conf.Positional[Path], plot: Path | None = None) -> None:
    """Compare two Trials JSON files trial by trial (lockstep against realtime, or two policies on
    the same scenes: the successes each has alone and their exact McNemar p-value, and the trials
    whose measured joint figures go over a rated limit).

    Args:
        a: first Trials JSON (``handover trials --out``).
        b: second Trials JSON.
        plot: also write a PNG of each trial's measured joint peak in a against b.
    """
    from app.eval.compare import compare_trials, format_comparison, load_trials_document, machine_note, plot_joint_peaks

    doc_a, doc_b = load_trials_document(a), load_trials_document(b)
    comparison = compare_trials(doc_a, doc_b)
    print(format_comparison(comparison, a.name, b.name))
    if plot is not None:
        print(f"wrote {plot_joint_peaks(comparison, a.name, b.name, plot)}")
    note = machine_note(doc_a, doc_b, a.name, b.name)
    if note:
        print(note)


def ablation(rows: tuple[str, ...] = (), suite: str | None = None, objects: str = "all", settings: str = "all",
             repeats: int | None = None, seed: int = 0, workers: int = 2, out: Path = Path("results/ablation.json"),
             json_dir: Path | None = None, config: Path | None = None, progress: bool = True) -> None:
    """Several policies on the very same trials (lock-step, safety layer on): one table, printed and
    written as the Ablation JSON that `handover results` renders into docs/ablation.md.

    Args:
        rows: label=policy pairs (policy as for `handover trials`); default: the rows of
            app/eval/ablation.py's DEFAULT_ROWS (servo, expert and the committed checkpoints).
        suite: a named suite's trials, as `handover trials --suite` runs them (its camera too);
            replaces --objects, --settings and --seed, and --repeats unless given.
        objects: 'all', or comma-separated library names / pool_NNN.
        settings: 'all', or comma-separated settings.
        repeats: trials per object and setting (default 3, or the suite's).
        seed: batch seed (the same trials for every row).
        workers: parallel trial processes.
        out: the Ablation JSON (command, seed, software, machine and every row's figures).
        json_dir: also write each row's Trials JSON here.
        config: TOML overriding the trial configuration.
        progress: show the progress bars.
    """
    from app.eval.ablation import DEFAULT_ROWS, STATIC_NOTE, ablation_document, ablation_table, parse_rows, row_summary
    from core.provenance import command_line
    from sim_handover.trial.batch import expand_trials, refused_objects, trials_document
    from sim_handover.trial.runner import TrialConfig

    try:
        parsed = parse_rows(rows or DEFAULT_ROWS)
    except ValueError as e:
        raise UsageError(str(e)) from None
    trial_config = load_config(TrialConfig, config)
    for _, policy in parsed:
        check_policy(policy)
        make_policy(policy)  # fail before any trial on a missing checkpoint
    if suite is not None:
        trial_config, object_names, setting_names, repeats, seed = _suite_trials(
            suite, trial_config, objects, settings, repeats, seed)
    else:
        object_names, setting_names = choose(objects, HOUSEHOLD_OBJECTS, "object"), choose(settings, SETTINGS, "setting")
        repeats = 3 if repeats is None else repeats
    refused = refused_objects(object_names, trial_config, workers, progress)
    for name, reason in refused.items():
        print(f"refused {name}: {reason}", file=sys.stderr)
    object_names = [o for o in object_names if o not in refused]
    keys = expand_trials(object_names, setting_names, repeats, seed)
    table = []
    for label, policy in parsed:
        print(f"{label} ({policy}): {len(keys)} trials", flush=True)
        results = lockstep_trials(keys, policy, trial_config, workers=workers, progress=progress)
        doc = trials_document(results, policy=policy, checkpoint=checkpoint_of(policy), version=software_version(),
                              seed=seed, mode="lockstep", config=as_dict(trial_config), machine=machine_description(),
                              suite=suite, refused=refused)
        if json_dir is not None:
            json_dir.mkdir(parents=True, exist_ok=True)
            (json_dir / f"{len(table):02d}_{Path(policy).stem}.json").write_text(json.dumps(doc, indent=1))
        table.append((label, policy, checkpoint_of(policy), row_summary(doc)))
    document = ablation_document(table, command=command_line(), seed=seed, version=software_version(),
                                 machine=machine_description(), objects=object_names, settings=setting_names,
                                 repeats=repeats, mode="lockstep", config=as_dict(trial_config), suite=suite,
                                 refused=refused)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(document, indent=1))
    print("\n".join(ablation_table([(label, policy, summary) for label, policy, _, summary in table])))
    print(STATIC_NOTE)
    print(f"wrote {out}")


def gate_trials(policies: str = "servo,servo+gate", objects: str = "all", settings: str = "all", repeats: int = 1,
                seed: int = 0, workers: int = 1, near_m: float = 0.03, gate_threshold: float | None = None,
                gate_steps: int | None = None, out: Path | None = None, progress: bool = True) -> None:
    """The grasp-score gate in trials: the same trials under each policy; success, attempts per
    success and the time from arriving near the grasp (within --near-m of where it closed, in
    the object frame) to closing.

    Args:
        policies: comma-separated policy names, e.g. servo,servo+gate.
        objects: 'all', or comma-separated library names / pool_NNN.
        settings: 'all', or comma-separated settings.
        repeats: trials per object and setting (default 1, or the suite's).
        seed: batch seed (the same trials for every policy).
        workers: parallel trial processes.
        near_m: how near the closing place counts as arrived.
        gate_threshold: the +gate policies close at this grasp score (default: each policy's own gate).
        gate_steps: ... held for this many policy steps in a row (default: each policy's own gate).
        out: write the comparison JSON here.
        progress: show the progress bar.
    """
    from policy.training.grasp_score_train import compare_gate
    from sim_handover.trial.batch import expand_trials
    from sim_handover.trial.lockstep import LockstepSafety

    names = [p.strip() for p in policies.split(",") if p.strip()]
    overrides = {k: v for k, v in (("threshold", gate_threshold), ("consecutive_steps", gate_steps)) if v is not None}
    make = functools.partial(make_policy, gate_overrides=overrides)
    for name in names:
        check_policy(name)
        try:
            make(name)  # fail early on missing weights or a bad gate setting
        except ValueError as e:
            raise UsageError(f"gate-trials: {e}") from None
    keys = expand_trials(choose(objects, HOUSEHOLD_OBJECTS, "object"), choose(settings, SETTINGS, "setting"),
                         repeats, seed)
    doc = compare_gate(keys, tuple(names), make, LockstepSafety, workers=workers, near_m=near_m, progress=progress)
    doc["gate_overrides"] = overrides
    for name, r in doc["policies"].items():
        aps = f"{r['attempts_per_success']:.2f}" if r["attempts_per_success"] is not None else "n/a"
        wait = f"{r['arrival_to_close_s_median']:.2f} s" if r["arrival_to_close_s_median"] is not None else "n/a"
        print(f"{name:>14}: success {r['success_rate']:.1%} of {r['n']}, attempts/success {aps}, "
              f"arrival->close median {wait} ({r['closed_trials']} closed), failures {r['failure_rates']}, "
              f"first closes {r['first_close_reasons']}")
    if out:
        write_json(out, {"version": software_version(), "seed": seed, **doc})


def trace(policy: str, object: str | None = None, setting: str | None = None, repeat: int = 0, seed: int = 0,
          trials: Path | None = None, outcome: Literal["all", "success", "failure"] = "failure",
          out: Path = Path("traces"), config: Path | None = None, progress: bool = True) -> None:
    """Trials followed step by step beside the expert re-planning from the same states: the
    hand's and the goal head's distances to the grasps, step sizes and directions, closes.

    Args:
        policy: as for `handover trials`.
        object: one trial's object: a library name, pool_NNN, or the TOML file of a user object.
        setting: one trial's setting: left, middle, right, left_to_right, right_to_left or gen-<family>-<seed>.
        repeat: one trial's repeat index (with --seed: the same trial as `handover trials`).
        seed: batch seed of the one trial.
        trials: a Trials JSON (`handover trials --out`) whose trials to trace, in place of --object
            and --setting, under the file's seed (and --config as the file's trials ran).
        outcome: with --trials: the trials to trace by outcome.
        out: folder for one trace JSON (schema handover.trace/1) and figure per trial, and
            summary.json with the approach figures per outcome group.
        config: TOML overriding the trial configuration.
        progress: show the progress bar.
    """
    from tqdm import tqdm

    from app.eval.trace import TracingPolicy, format_group_summary, group_summary, plot_trace, trace_document
    from sim_handover.objects import resolve_object
    from sim_handover.trial.lockstep import LockstepSafety
    from sim_handover.trial.runner import TrialConfig, TrialRunner

    check_policy(policy)
    trial_config = load_config(TrialConfig, config)
    if trials is not None:
        if object is not None or setting is not None:
            raise UsageError("--trials takes its trials from the file: no --object or --setting")
        keys = _trials_to_trace(trials, outcome, trial_config)
    else:
        keys = [_one_trial_key(object, setting, repeat, seed)]
    make = functools.partial(make_policy, policy, expert=trial_config.expert)
    make()  # fail early on a missing or unreadable checkpoint
    out.mkdir(parents=True, exist_ok=True)
    docs = []
    for key in tqdm(keys, desc="traces", disable=not progress or len(keys) == 1):
        tracer = TracingPolicy(make(), trial_config.expert)
        result = TrialRunner(key, tracer, trial_config, model=resolve_object(key.object), to_joints=LockstepSafety()).run()
        doc = trace_document(result.to_json(), tracer.rows, policy, checkpoint_of(policy), software_version(),
                             as_dict(trial_config))
        name = f"{Path(key.object).stem}_{key.setting}_r{key.repeat}"
        (out / f"{name}.json").write_text(json.dumps(doc, indent=1))
        plot_trace(doc, out / f"{name}.png")
        docs.append(doc)
        if len(keys) == 1:
            print(f"{key.object} / {key.setting} / repeat {key.repeat}: {result.outcome}, closes {result.close_reasons}")
    groups = group_summary(docs)
    (out / "summary.json").write_text(json.dumps({"policy": policy, "version": software_version(), "groups": groups,
                                                  "trials": [d["trial"] | {"approach": d["approach"]} for d in docs]},
                                                 indent=1))
    print(format_group_summary(groups))
    print(f"wrote {len(docs)} traces and summary.json to {out}")


def _one_trial_key(object: str | None, setting: str | None, repeat: int, seed: int):
    from sim_handover.objects import load_object_spec
    from sim_handover.trial.runner import TrialKey

    if object is None or setting is None:
        raise UsageError("give --object and --setting (one trial), or --trials FILE")
    if seed < 0 or repeat < 0:
        raise UsageError(f"--seed and --repeat must be >= 0 (got {seed}, {repeat})")
    if setting == "all" or len(choose(setting, SETTINGS, "setting")) != 1:
        raise UsageError(f"trace: one setting per trial, not {setting!r} (or --trials FILE)")
    if object.endswith(".toml"):
        load_object_spec(Path(object))
    elif object == "all" or len(choose(object, HOUSEHOLD_OBJECTS, "object")) != 1:
        raise UsageError(f"trace: one object per trial, not {object!r} (or --trials FILE)")
    return TrialKey(object, setting, repeat, seed)


def _trials_to_trace(path: Path, outcome: str, trial_config: TrialConfig) -> list:
    """The keys of a Trials JSON's trials of the wanted outcome; the file's trials must have run
    under ``trial_config``, or the traces would be other trials."""
    from app.eval.trace import outcome_group
    from sim_handover.trial.runner import TrialKey

    try:
        doc = json.loads(path.read_text())
        seed, recorded = int(doc["seed"]), doc["config"]
        wanted = [t for t in doc["trials"] if t["outcome"] != "error" and outcome in ("all", outcome_group(t["outcome"]))]
        keys = [TrialKey(t["object"], t["setting"], t["repeat"], seed) for t in wanted]
    except FileNotFoundError:
        raise InputError(f"--trials {path}: no such file") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise InputError(f"--trials {path}: not a Trials JSON of `handover trials --out` ({type(e).__name__}: {e})") from None
    differ = differing_fields(recorded, trial_config) if isinstance(recorded, dict) else ["<the whole config>"]
    if differ:
        raise UsageError(f"--trials {path}: its trials ran under another trial configuration ({', '.join(differ)} "
                         "differ); pass the --config they ran with")
    if not keys:
        raise UsageError(f"--trials {path}: no {outcome} trials to trace")
    motions = sorted({k.setting for k in keys} - set(SETTINGS) - {k.setting for k in keys if k.setting.startswith("gen-")})
    if motions:
        raise UsageError(f"--trials {path}: trials of a user motion ({', '.join(motions)}) cannot be traced yet")
    return keys
