"""The ``handover`` command (DESIGN.md, Commands)."""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import sys
from pathlib import Path
from typing import Literal

import tyro

from core.config import as_dict, differing_fields, load_config
from app.policies import POLICY_NAMES, checkpoint_of, gate_config, is_policy, make_policy, perception_of
from app.version import machine_description, software_version
from sim_handover.motions import SETTINGS, load_trial_spec
from sim_handover.objects import HOUSEHOLD_OBJECTS, load_object_spec, pool_split
from core.config import SpecError
from sim_handover.trial.runner import TrialConfig


def _choose(value: str, vocabulary: tuple[str, ...], what: str) -> list[str]:
    if value == "all":
        return list(vocabulary)
    chosen = [v.strip() for v in value.split(",") if v.strip()]
    pool = set(pool_split("train")) | set(pool_split("test")) if what == "object" else set()
    unknown = [v for v in chosen if v not in vocabulary and v not in pool]
    if unknown or not chosen:
        raise SystemExit(f"unknown {what} {', '.join(unknown) or value!r}; choose from: all, {', '.join(vocabulary)}"
                         + (", pool_000..pool_999" if what == "object" else ""))
    return chosen


def _record_trial(store, session_id: int, result) -> None:
    from sim_handover.trial.batch import trial_record

    store.record_trial(session_id, trial_record(result), getattr(result, "events", ()))


def _participant_id(store, code: str) -> int:
    existing = [p["id"] for p in store.participants() if p["code"] == code]
    return existing[0] if existing else store.add_participant(code)


def trials(
    policy: str,
    objects: str = "all",
    settings: str = "all",
    repeats: int = 1,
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
        objects: 'all', or comma-separated library names / pool_NNN (random_urdfs pool).
        settings: 'all', or comma-separated: left, middle, right, left_to_right, right_to_left.
        repeats: trials per object and setting.
        seed: batch seed; each trial's seed derives from it, the object, setting and repeat.
        object_spec: TOML file of a user object (mesh or URDF); replaces --objects.
        trial_spec: TOML file of a user motion (timed waypoints); replaces --settings.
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
    from sim_handover.trial.batch import expand_trials, format_table, trials_document

    if seed < 0 or repeats < 1 or workers < 1:
        raise SystemExit(f"--seed must be >= 0, --repeats and --workers >= 1 (got {seed}, {repeats}, {workers})")
    _check_policy(policy)
    make_policy(policy)  # fail early on a missing or unreadable checkpoint
    if mode == "realtime" and (workers > 1 or trial_spec or video):
        raise SystemExit("--mode realtime runs one trial at a time through the live pipeline: "
                         "it takes no --workers, --trial-spec or --video")
    if participant is not None and db is None:
        raise SystemExit("--participant needs --db")
    try:
        trial_config = load_config(TrialConfig, config)
        spec = load_trial_spec(trial_spec, trial_config.motion) if trial_spec else None
        if object_spec:
            load_object_spec(object_spec)  # fail early, with the file's own message
    except SpecError as e:
        raise SystemExit(f"error: {e}") from None
    object_names = [str(object_spec)] if object_spec else _choose(objects, HOUSEHOLD_OBJECTS, "object")
    setting_names = [spec.name] if spec else _choose(settings, SETTINGS, "setting")
    keys = expand_trials(object_names, setting_names, repeats, seed)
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
        if mode == "realtime":
            results = _realtime_trials(keys, policy, trial_config, config, progress, record)
        else:
            results = _lockstep_trials(keys, policy, trial_config, spec, video, workers, progress, record)
    doc = trials_document(results, policy=policy, checkpoint=checkpoint_of(policy), version=software_version(), seed=seed,
                          mode=mode, config=as_dict(trial_config), machine=machine_description())
    print(format_table(doc))
    errors = [t for t in doc["trials"] if t["outcome"] == "error"]
    for t in errors[:3]:
        print(f"\nerror in {t['object']}/{t['setting']}/r{t['repeat']}:\n{t['error']}", file=sys.stderr)
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=1))
        print(f"wrote {out}")


def _lockstep_trials(keys, policy: str, trial_config: TrialConfig, spec=None, video: Path | None = None,
                     workers: int = 1, progress: bool = True, record=None) -> list:
    """The trials in lock-step, through the same safety stage as the live safety node."""
    from sim_handover.trial.lockstep import LockstepSafety
    from sim_handover.trial.batch import BatchJob, run_batch

    make = functools.partial(make_policy, policy, expert=trial_config.expert)
    jobs = [BatchJob(k, make, trial_config, spec, video, LockstepSafety) for k in keys]
    return run_batch(jobs, workers=workers, progress=progress, on_result=record)


def ablation(rows: tuple[str, ...] = (), objects: str = "all", settings: str = "all", repeats: int = 3,
             seed: int = 0, workers: int = 2, out: Path = Path("docs/ablation.md"), json_dir: Path | None = None,
             config: Path | None = None, progress: bool = True) -> None:
    """Several policies on the very same trials (lock-step, safety layer on); one Markdown table.

    Args:
        rows: label=policy pairs (policy as for `handover trials`); default: servo, expert and
            the snapshots of checkpoints/gaddpg, gaddpg_session22, gaddpg_session21, gaddpg_session17, gaddpg_session15, gaddpg_session13, gaddpg_session14,
            gaddpg_lead_td3, gaddpg_session11, gaddpg_session6, gaddpg_no_goal_aux and
            gaddpg_no_hand.
        objects: 'all', or comma-separated library names / pool_NNN.
        settings: 'all', or comma-separated settings.
        repeats: trials per object and setting.
        seed: batch seed (the same trials for every row).
        workers: parallel trial processes.
        out: the Markdown table.
        json_dir: also write each row's Trials JSON here.
        config: TOML overriding the trial configuration.
        progress: show the progress bars.
    """
    import shlex

    from app.eval.ablation import DEFAULT_ROWS, ablation_markdown, parse_rows, row_summary
    from sim_handover.trial.batch import expand_trials, trials_document

    try:
        parsed = parse_rows(rows or DEFAULT_ROWS)
        trial_config = load_config(TrialConfig, config)
    except (ValueError, SpecError) as e:
        raise SystemExit(f"error: {e}") from None
    for _, policy in parsed:
        _check_policy(policy)
        make_policy(policy)  # fail before any trial on a missing checkpoint
    keys = expand_trials(_choose(objects, HOUSEHOLD_OBJECTS, "object"), _choose(settings, SETTINGS, "setting"),
                         repeats, seed)
    table = []
    for label, policy in parsed:
        print(f"{label} ({policy}): {len(keys)} trials", flush=True)
        results = _lockstep_trials(keys, policy, trial_config, workers=workers, progress=progress)
        doc = trials_document(results, policy=policy, checkpoint=checkpoint_of(policy), version=software_version(),
                              seed=seed, mode="lockstep", config=as_dict(trial_config), machine=machine_description())
        if json_dir is not None:
            json_dir.mkdir(parents=True, exist_ok=True)
            (json_dir / f"{len(table):02d}_{Path(policy).stem}.json").write_text(json.dumps(doc, indent=1))
        table.append((label, policy, row_summary(doc)))
    command = "handover ablation " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    note = (f"{len(keys)} trials per row: objects {objects}, settings {settings}, {repeats} repeats, seed {seed}, "
            f"lock-step with the safety layer; software {software_version()}.")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(ablation_markdown(table, command, note))
    print(out.read_text())
    print(f"wrote {out}")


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
                                             trial_config,
                                             config_file=config, on_result=on_result)
    except RuntimeError as e:
        raise SystemExit(f"error: {e}") from None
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


def bench(which: tyro.conf.Positional[Literal["sim", "perception", "pipeline", "policy", "faults", "all"]] = "all",
          out: Path | None = None, trials: int = 6, frames: int = 200, objects: int = 10,
          pipeline_frames: int = 1000, soak_s: float = 0.0, browsers: int = 0,
          browser_priority: Literal["idle", "normal"] = "idle", browser_rounds: int = 2,
          policy_threads: int = 2, seed: int = 0) -> None:
    """Benchmarks; prints a table and writes the Bench JSON.

    Args:
        which: sim (trial throughput, camera frame cost), perception (tracking error against
            ground truth on the five settings, perception step time), pipeline (camera capture
            to perception track over Zenoh on loopback, the perception node in its own
            process; then capture to a command at the robot per stage, through perception,
            policy and safety node processes), policy (GA-DDPG actor batch-1 inference at
            1024 points and at the shipped checkpoint's input size, one training update, on
            policy_threads threads), faults (the safety layer's fault cases: safe state, time to reach it,
            record complete; not part of all).
        out: write the Bench JSON here.
        trials: headless expert trials timed for throughput.
        frames: camera frames timed for frame cost.
        objects: library objects (first N) tracked through all five settings.
        pipeline_frames: clouds sent at 30 fps through the pipeline bench.
        soak_s: stretch the pipeline bench to at least this long (300 for the 5-minute soak).
        browsers: with pipeline, time the stages alone, with a dashboard node and this many
            websocket viewers that render nothing (browsers elsewhere), with the dashboard
            and this many headless Chromium pages, and with no dashboard beside this many
            busy loops at the lowest priority (CPU load alone), in turn, and report the p99
            ratios.
        browser_priority: CPU priority of those browsers: idle (Linux's SCHED_IDLE class, as
            viewers on other machines would cost this one nothing) or normal (as they start).
        browser_rounds: rounds of those conditions (the figures are medians over rounds).
        policy_threads: torch threads of the policy bench (live nodes run with one,
            SupervisorConfig.node_math_threads).
        seed: seed of the benchmark trials.
    """
    from app.bench.benches import run_benchmarks

    doc = run_benchmarks(which, trials=trials, frames=frames, seed=seed, objects=objects,
                         pipeline_frames=pipeline_frames, soak_s=soak_s, browsers=browsers,
                         browser_priority=browser_priority, browser_rounds=browser_rounds,
                         policy_threads=policy_threads)
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=1))
        print(f"wrote {out}")


def run(host: str = "127.0.0.1", port: int = 8080, policy: str = "gaddpg", seed: int = 0,
        headless: bool = True, config: Path | None = None, db: Path | None = Path("runs/study.db"),
        mcap: Path | None = None) -> None:
    """Live session: every node a supervised process over Zenoh on loopback; trials run
    continuously in real time, shown and steered in the browser on host:port.

    Args:
        host: address the dashboard binds (loopback by default: its buttons can stop the robot).
        port: dashboard port.
        policy: policy controlling the robot (default: the shipped GA-DDPG checkpoint).
        seed: seed of the first trial; each next trial takes the next repeat.
        headless: no PyBullet window (pass --no-headless for the PyBullet GUI as well).
        config: TOML overriding the trial configuration.
        db: study store that records every trial (pass --db None to record nothing).
        mcap: also record the raw streams (clouds, tracks, states, actions, commands, events) to
            this MCAP file, for `handover replay` and Foxglove.
    """
    from app.runtime.graph import run_live_session

    _check_policy(policy)
    try:
        load_config(TrialConfig, config)  # fail here, not in every node
    except SpecError as e:
        raise SystemExit(f"error: {e}") from None
    if db is not None:
        db.parent.mkdir(parents=True, exist_ok=True)
    sys.exit(run_live_session(host=host, port=port, policy=policy, seed=seed, db=db, config_file=config,
                              gui=not headless, mcap=mcap))


def _display_scorer():
    """The shipped grasp evaluator for the dashboard's plot; without its weights, none (logged)."""
    from policy.checkpoint import CheckpointError
    from policy.grasp_score import DEFAULT_CHECKPOINT, GraspScorer

    try:
        return GraspScorer.from_checkpoint(DEFAULT_CHECKPOINT)
    except (FileNotFoundError, CheckpointError) as e:
        logging.getLogger(__name__).warning("no grasp score on the dashboard: %s", e)
        return None


def node(name: tyro.conf.Positional[Literal["perception", "policy", "safety", "sim", "recorder", "dashboard", "mcap"]],
         listen: tuple[str, ...] = ("tcp/127.0.0.1:0",), connect: tuple[str, ...] = (), router: bool = False,
         namespace: str = "default", duration_s: float | None = None, db: Path | None = None,
         policy: str = "servo", config: Path | None = None, seed: int = 0, objects: str = "all",
         settings: str = "all", host: str = "127.0.0.1", port: int = 8080, gui: bool = False,
         wait_for: tuple[str, ...] = (), out: Path | None = None, viewer_channels: bool = True,
         latch_file: Path | None = None, display_grasp_score: bool = True) -> None:
    """Run one node alone (e.g. on another machine), until Ctrl-C.

    Args:
        name: perception, policy, safety, sim (the simulated camera and robot, trials on end),
            or recorder (trial events and questionnaire answers into the study store; needs
            --db), or dashboard (the browser view and session controls, served on host:port), or
            mcap (every pipeline topic into an MCAP file; needs --out).
        listen: Zenoh endpoints to listen on (loopback by default; name another address to serve a network).
        connect: Zenoh endpoints of peers or a router to connect to.
        router: run as a client of the router given in --connect instead of as a peer.
        namespace: key space handover/<namespace>/...
        duration_s: stop after this long (default: run until Ctrl-C).
        db: study database the recorder writes (created if missing).
        policy: the policy node's (or, for a privileged policy, the sim node's) policy; the
            perception node perceives as this policy does (a checkpoint's perception config).
        config: TOML overriding the trial configuration (policy and sim nodes).
        seed: the sim node's batch seed.
        objects: the sim node's objects ('all' or comma-separated), cycled through.
        settings: the sim node's settings ('all' or comma-separated), cycled through.
        host: address the dashboard binds (loopback by default: its buttons can stop the robot).
        port: dashboard port.
        gui: the sim node opens the PyBullet window.
        wait_for: nodes the sim node waits for (alive) before each trial.
        out: MCAP file the mcap node writes (if it exists: the next free FILE.N.mcap beside it).
        viewer_channels: the mcap node also writes Foxglove channels (clouds, track, frames as
            JSON; --no-viewer-channels: the raw streams only, less than half the file).
        latch_file: the safety node keeps its e-stop latch in this file, so that a restarted
            node comes back engaged if the e-stop was engaged.
        display_grasp_score: the policy node scores each approach step with the shipped grasp
            evaluator for the dashboard's plot when its policy has no gate of its own (the
            policy does not see that score).
    """
    import dataclasses

    from app.runtime.transport import TransportConfig

    if (name == "recorder") != (db is not None):
        raise SystemExit("error: --db PATH goes with `node recorder`, and only with it")
    if (name == "mcap") != (out is not None):
        raise SystemExit("error: --out FILE.mcap goes with `node mcap`, and only with it")
    try:
        transport = TransportConfig(mode="client" if router else "peer", listen=() if router else listen,
                                    connect=connect, namespace=namespace)
        trial_config = load_config(TrialConfig, config)
        if gui:
            trial_config = dataclasses.replace(trial_config, world=dataclasses.replace(trial_config.world, gui=True))
    except (ValueError, SpecError) as e:
        raise SystemExit(f"error: {e}") from None
    print(f"node {name}: namespace {namespace!r}, listen {list(transport.listen)}, connect {list(transport.connect)}",
          flush=True)
    if name == "recorder":
        _run_recorder(db, transport, duration_s)
        return
    if name == "mcap":
        from app.recording.mcap_io import McapConfig
        from app.nodes.mcap_node import run_mcap_node

        stats = run_mcap_node(out, transport, McapConfig(viewer=viewer_channels), duration_s=duration_s)
    elif name == "perception":
        from app.nodes.perception_node import run_perception_node

        _check_policy(policy)
        stats = run_perception_node(transport, perception_of(policy), duration_s=duration_s)
    elif name == "policy":
        from app.nodes.policy_node import run_policy_node

        _check_policy(policy)
        stats = run_policy_node(functools.partial(make_policy, policy), transport, trial_config,
                                display_scorer=_display_scorer() if display_grasp_score else None,
                                duration_s=duration_s)
    elif name == "safety":
        from app.nodes.safety_node import run_safety_node

        stats = run_safety_node(transport, latch_file=latch_file, duration_s=duration_s)
    elif name == "dashboard":
        from app.nodes.dashboard_node import DashboardNodeConfig, run_dashboard_node

        try:
            dashboard_config = DashboardNodeConfig(host=host, port=port)
        except ValueError as e:
            raise SystemExit(f"error: {e}") from None
        stats = run_dashboard_node(transport, dashboard_config, duration_s=duration_s,
                                   on_start=lambda url: print(f"dashboard: {url}  (Ctrl-C to stop)", flush=True))
    else:
        from app.nodes.sim_node import run_sim_node
        from sim_handover.motions import SETTINGS
        from sim_handover.objects import HOUSEHOLD_OBJECTS

        _check_policy(policy)
        stats = run_sim_node(transport, trial_config, policy=policy,
                             make_policy=functools.partial(make_policy, policy, expert=trial_config.expert),
                             objects=_choose(objects, HOUSEHOLD_OBJECTS, "object"),
                             settings=_choose(settings, SETTINGS, "setting"), seed=seed, wait_for=wait_for,
                             duration_s=duration_s)
    print(f"node {name}: {_summary(stats)}", flush=True)


def replay(file: tyro.conf.Positional[Path], speed: float = 1.0, topics: tuple[str, ...] = (),
           namespace: str = "default", listen: tuple[str, ...] = ("tcp/127.0.0.1:0",),
           connect: tuple[str, ...] = (), wait_for: tuple[str, ...] = (), wait_timeout_s: float = 30.0) -> None:
    """Republish a recorded session (`handover node mcap`, `handover run --mcap`) over Zenoh in
    its recorded timing, e.g. to feed a perception or policy node or the dashboard.

    Args:
        file: MCAP file of a session (one a crash cut short plays up to its last complete chunk).
        speed: playback rate (2.0: twice as fast).
        topics: only these topics (e.g. camera/cloud robot/state); default: every recorded one.
        namespace: key space handover/<namespace>/... to publish on (not necessarily the recorded one).
        listen: Zenoh endpoints to listen on (loopback by default).
        connect: Zenoh endpoints of the nodes or router to feed.
        wait_for: nodes to wait for (alive) before the first message, e.g. perception.
        wait_timeout_s: how long to wait for them.
    """
    from app.recording.mcap_io import McapFileError
    from app.recording.replay import run_replay
    from app.runtime.transport import TransportConfig

    try:
        transport = TransportConfig(listen=listen, connect=connect, namespace=namespace)
        stats = run_replay(file, transport, speed=speed, only=topics, wait_for=wait_for, wait_timeout_s=wait_timeout_s)
    except (ValueError, McapFileError, TimeoutError) as e:
        raise SystemExit(f"error: {e}") from None
    except KeyboardInterrupt:
        raise SystemExit("replay: interrupted") from None
    print(f"replayed {stats['messages']} messages {stats['sent']}"
          + ("" if stats["complete"] else f" ({file} ends early: its recorder did not close it)"), flush=True)


def _check_policy(policy: str) -> None:
    if not is_policy(policy):
        raise SystemExit(f"unknown policy {policy!r}; available now: {', '.join(POLICY_NAMES)} or a checkpoint path (*.pt)")


def _summary(stats: dict) -> str:
    """The node's counters in one line (long lists such as latencies left out)."""
    return ", ".join(f"{k} {v}" for k, v in stats.items() if not isinstance(v, (list, dict)) or k == "decoder")


def _run_recorder(db: Path, transport, duration_s: float | None) -> None:
    from app.nodes.recorder_node import run_recorder_node
    from study.schema import MigrationError

    db.parent.mkdir(parents=True, exist_ok=True)
    try:
        stats = run_recorder_node(db, transport, duration_s=duration_s)
    except MigrationError as e:
        raise SystemExit(f"error: {e}") from None
    print(f"node recorder: recorded {stats['recorded']}, dropped {stats['dropped']} (payloads {stats['decoder']}), "
          f"store errors {stats['errors']}, marked incomplete at start {stats['recovered']}", flush=True)


def export(db: Path, out: Path, questionnaire: Path | None = None, drop_free_text: bool = False) -> None:
    """Export a study database: tidy CSV and Parquet tables, summary JSON, figures, HTML report.

    Args:
        db: study database (SQLite); an older schema version is migrated first.
        out: folder to write into (created if missing).
        questionnaire: TOML file of the questionnaire statements and scale (default: the shipped set).
        drop_free_text: leave text out of the exported event details (researcher notes, messages).
    """
    from study.export import export_study
    from study.questionnaire import QuestionnaireError
    from study.schema import MigrationError

    if not db.is_file():
        raise SystemExit(f"error: {db}: no such study database (record one with `handover trials --db {db}`)")
    try:
        result = export_study(db, out, questionnaire, drop_free_text=drop_free_text)
    except (QuestionnaireError, MigrationError) as e:
        raise SystemExit(f"error: {e}") from None
    s = result["summary"]
    for f in result["files"]:
        print(f"wrote {f}")
    mean_t = s["mean_time_to_handover_s"]
    print(f"{s['n']} trials, success {s['success_rate']:.1%}, mean time to handover "
          + (f"{mean_t:.2f} s" if mean_t is not None else "n/a")
          + f", {s['questionnaire']['n_answers']} questionnaire answers; report: {Path(out) / 'report.html'}")


def train(config: Path, resume: bool = False, out: Path | None = None, progress: bool = True) -> None:
    """Train the GA-DDPG policy (BC on DART demonstrations, DAgger, TD3 with goal auxiliary losses).

    Args:
        config: TrainConfig TOML (configs/train/); every default lives in policy/training/config.py.
        resume: continue the run in --out from its last checkpoint.
        out: run directory (default runs/train/<config name>): policy.pt, metrics.jsonl, training.png, state.
        progress: show the progress bar.
    """
    from policy.training.config import TrainConfig
    from policy.training.loop import train as train_policy
    from policy.training.plot import read_metrics
    from policy.training.validation import best_row

    try:
        train_config = load_config(TrainConfig, config)
    except SpecError as e:
        raise SystemExit(f"error: {e}") from None
    out = out or Path("runs/train") / config.stem
    try:
        rows = train_policy(train_config, out, resume=resume, progress=progress, version=software_version(),
                            machine=machine_description())
    except (FileExistsError, FileNotFoundError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    if not rows:
        print(f"{out}: all {train_config.schedule.iterations} iterations are done already; "
              "raise the schedule's iteration counts to train on")
        return
    print(f"trained to iteration {rows[-1]['iteration']}; policy {out / 'policy.pt'}, "
          f"curves {out / 'training.png'}, metrics {out / 'metrics.jsonl'}")
    best = best_row(read_metrics(out / "metrics.jsonl"))
    if best is not None:
        print(f"policy.pt is the snapshot of iteration {best['iteration']} ({best['phase']}): validation success "
              f"{best['validation_success']:.1%} of {best['validation_trials']} trials, the best of the run")
    _print_run_time(out)


def _print_run_time(run: Path) -> None:
    """What the run in ``run`` cost in time, in minutes (policy/training/timing.py)."""
    from policy.training.plot import read_metrics
    from policy.training.timing import time_report

    objects = run / "objects.json"
    search_s = json.loads(objects.read_text()).get("search_s") if objects.is_file() else None
    print("\n".join(time_report(read_metrics(run / "metrics.jsonl"), search_s)))


def train_plot(run: tyro.conf.Positional[Path], out: Path | None = None) -> None:
    """Plot a training run's curves (losses, rollout success, goal error) from its metrics.jsonl,
    and print the minutes it recorded (per machine and phase: rollouts, updates, validations; the
    holdable-object search; the total).

    Args:
        run: run directory of `handover train`.
        out: PNG to write (default: RUN/training.png).
    """
    from policy.training.plot import plot_training

    if not (run / "metrics.jsonl").is_file():
        raise SystemExit(f"error: {run / 'metrics.jsonl'}: no such file (is {run} a `handover train` run?)")
    print(f"wrote {plot_training(run / 'metrics.jsonl', out or run / 'training.png')}")
    _print_run_time(run)


def train_grasp_score(out: Path, samples: int = 1000, seed: int = 0, workers: int = 1, data: Path | None = None,
                      config: Path | None = None, max_data_minutes: float | None = None, progress: bool = True) -> None:
    """Train the grasp-score evaluator of the close gate: simulator data (gripper poses around
    held objects, closed and judged), BCE, threshold picked on held-out validation objects.

    Args:
        out: run directory: data_{train,val,test}.npz (+ .json), grasp_score.pt, metrics.json, roc.png.
        samples: simulated grasp samples in all (70% train, 15% validation, 15% test).
        seed: seed of the data and the training.
        workers: parallel sample processes.
        data: reuse the datasets of this earlier run directory instead of generating them.
        config: TOML with [data] and [train] tables (configs/grasp_score.toml).
        max_data_minutes: stop generating data after this long and train on what is done.
        progress: show progress.
    """
    from policy.training.grasp_score_train import GraspScoreRunConfig, train_grasp_score as train_score

    if samples < 3 or workers < 1 or seed < 0:
        raise SystemExit(f"--samples must be >= 3, --workers >= 1, --seed >= 0 (got {samples}, {workers}, {seed})")
    try:
        run_config = load_config(GraspScoreRunConfig, config)
        doc = train_score(out, samples, seed, run_config, workers=workers, data_dir=data, progress=progress,
                          version=software_version(),
                          max_data_s=None if max_data_minutes is None else 60 * max_data_minutes)
    except (SpecError, FileNotFoundError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    test = doc["metrics"]["test"]
    print(f"threshold {doc['threshold']:.3f} (validation); test: n {test['n']}, ROC AUC {test['roc_auc']}, "
          f"precision {test['precision']}, recall {test['recall']}; wrote {out / 'grasp_score.pt'}, "
          f"{out / 'metrics.json'}, {out / 'roc.png'}")


def grasp_score_eval(data: Path, checkpoint: Path | None = None, thresholds: str = "", splits: str = "val,test",
                     out: Path | None = None) -> None:
    """A grasp evaluator on the held-out datasets of a `handover train-grasp-score` run directory:
    ROC AUC, and precision and recall at its own threshold and at the operating point of each
    +gate policy (or at --thresholds).

    Args:
        data: run directory holding data_{split}.npz.
        checkpoint: the evaluator's weights (default: the shipped checkpoints/grasp_score/grasp_score.pt).
        thresholds: comma-separated thresholds in [0, 1] (default: the evaluator's own and each +gate policy's).
        splits: comma-separated splits to report (train, val, test).
        out: write the report JSON here.
    """
    from policy.checkpoint import CheckpointError
    from policy.training.grasp_data import SPLITS, load_dataset
    from policy.grasp_score import DEFAULT_CHECKPOINT, GraspScorer, evaluate

    path = checkpoint or DEFAULT_CHECKPOINT
    names = [s.strip() for s in splits.split(",") if s.strip()]
    unknown = sorted(set(names) - set(SPLITS))
    if not names or unknown:
        raise SystemExit(f"--splits: expected some of {', '.join(SPLITS)}, got {splits!r}")
    try:
        points = sorted({float(t) for t in thresholds.split(",") if t.strip()})
    except ValueError:
        raise SystemExit(f"--thresholds: expected comma-separated numbers, got {thresholds!r}") from None
    if any(not 0.0 <= t <= 1.0 for t in points):
        raise SystemExit(f"--thresholds: each must be in [0, 1], got {thresholds!r}")
    try:
        scorer = GraspScorer.from_checkpoint(path)
        datasets = {s: load_dataset(data / f"data_{s}.npz") for s in names}
    except (CheckpointError, FileNotFoundError, ValueError) as e:
        raise SystemExit(f"grasp-score-eval: {e}") from None
    if not points:
        gates = {gate_config(n).threshold for n in POLICY_NAMES if n.endswith("+gate")}
        points = sorted({scorer.threshold} | gates - {None})
    report = evaluate(scorer.net, datasets, points)
    for split, r in report.items():
        ci = r["roc_auc_ci95"]
        auc = "n/a" if r["roc_auc"] is None else f"{r['roc_auc']:.3f}" + (f" (95% CI {ci[0]:.2f}-{ci[1]:.2f})" if ci else "")
        print(f"{split}: {r['n']} closes, {r['positives']} held, ROC AUC {auc}")
        for p in r["operating_points"]:
            pr = "n/a" if p["precision"] is None else f"{p['precision']:.2f}"
            rc = "n/a" if p["recall"] is None else f"{p['recall']:.2f}"
            own = " (the evaluator's own)" if p["threshold"] == scorer.threshold else ""
            print(f"  at {p['threshold']:.3f}{own}: precision {pr}, recall {rc}, closes on {p['closes']}")
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"version": software_version(), "checkpoint": str(path), "data": str(data),
                                   "own_threshold": scorer.threshold, "splits": report}, indent=1))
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
        repeats: trials per object and setting.
        seed: batch seed (the same trials for every policy).
        workers: parallel trial processes.
        near_m: how near the closing place counts as arrived.
        gate_threshold: the +gate policies close at this grasp score (default: each policy's own gate).
        gate_steps: ... held for this many policy steps in a row (default: each policy's own gate).
        out: write the comparison JSON here.
        progress: show the progress bar.
    """
    from sim_handover.trial.lockstep import LockstepSafety
    from policy.training.grasp_score_train import compare_gate
    from sim_handover.trial.batch import expand_trials

    names = [p.strip() for p in policies.split(",") if p.strip()]
    overrides = {k: v for k, v in (("threshold", gate_threshold), ("consecutive_steps", gate_steps)) if v is not None}
    make = functools.partial(make_policy, gate_overrides=overrides)
    for name in names:
        _check_policy(name)
        try:
            make(name)  # fail early on missing weights or a bad gate setting
        except ValueError as e:
            raise SystemExit(f"gate-trials: {e}") from None
    keys = expand_trials(_choose(objects, HOUSEHOLD_OBJECTS, "object"), _choose(settings, SETTINGS, "setting"),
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
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"version": software_version(), "seed": seed, **doc}, indent=1))
        print(f"wrote {out}")


def trace(policy: str, object: str | None = None, setting: str | None = None, repeat: int = 0, seed: int = 0,
          trials: Path | None = None, outcome: Literal["all", "success", "failure"] = "failure",
          out: Path = Path("traces"), config: Path | None = None, progress: bool = True) -> None:
    """Trials followed step by step beside the expert re-planning from the same states: the
    hand's and the goal head's distances to the grasps, step sizes and directions, closes.

    Args:
        policy: as for `handover trials`.
        object: one trial's object: a library name, pool_NNN, or the TOML file of a user object.
        setting: one trial's setting: left, middle, right, left_to_right or right_to_left.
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

    from sim_handover.trial.lockstep import LockstepSafety
    from app.eval.trace import TracingPolicy, format_group_summary, group_summary, plot_trace, trace_document
    from sim_handover.objects import resolve_object
    from sim_handover.trial.runner import TrialRunner

    _check_policy(policy)
    trial_config = _trial_config(config)
    if trials is not None:
        if object is not None or setting is not None:
            raise SystemExit("--trials takes its trials from the file: no --object or --setting")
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


def _trial_config(config: Path | None) -> TrialConfig:
    try:
        return load_config(TrialConfig, config)
    except SpecError as e:
        raise SystemExit(f"error: {e}") from None


def _one_trial_key(object: str | None, setting: str | None, repeat: int, seed: int):
    from sim_handover.trial.runner import TrialKey

    if object is None or setting is None:
        raise SystemExit("give --object and --setting (one trial), or --trials FILE")
    if seed < 0 or repeat < 0:
        raise SystemExit(f"--seed and --repeat must be >= 0 (got {seed}, {repeat})")
    if setting not in SETTINGS:
        raise SystemExit(f"unknown setting {setting!r}; choose one of: {', '.join(SETTINGS)}")
    if object.endswith(".toml"):
        try:
            load_object_spec(Path(object))
        except SpecError as e:
            raise SystemExit(f"error: {e}") from None
    elif object == "all" or len(_choose(object, HOUSEHOLD_OBJECTS, "object")) != 1:
        raise SystemExit(f"trace: one object per trial, not {object!r} (or --trials FILE)")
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
        raise SystemExit(f"--trials {path}: no such file") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise SystemExit(f"--trials {path}: not a Trials JSON of `handover trials --out` ({type(e).__name__}: {e})") from None
    differ = differing_fields(recorded, trial_config) if isinstance(recorded, dict) else ["<the whole config>"]
    if differ:
        raise SystemExit(f"--trials {path}: its trials ran under another trial configuration ({', '.join(differ)} "
                         "differ); pass the --config they ran with")
    if not keys:
        raise SystemExit(f"--trials {path}: no {outcome} trials to trace")
    motions = sorted({k.setting for k in keys} - set(SETTINGS))
    if motions:
        raise SystemExit(f"--trials {path}: trials of a user motion ({', '.join(motions)}) cannot be traced yet")
    return keys


def main() -> None:
    tyro.extras.subcommand_cli_from_dict(
        {"trials": trials, "compare": compare, "bench": bench, "run": run, "node": node, "replay": replay,
         "export": export, "train": train, "train-plot": train_plot,
         "train-grasp-score": train_grasp_score, "grasp-score-eval": grasp_score_eval, "gate-trials": gate_trials, "ablation": ablation,
         "trace": trace},
        description="Human-to-robot handover: simulation, evaluation and live sessions.",
    )


if __name__ == "__main__":
    main()
