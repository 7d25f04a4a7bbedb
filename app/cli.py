"""The ``handover`` command (DESIGN.md, Commands)."""

from __future__ import annotations

import contextlib
import functools
import json
import sys
from pathlib import Path
from typing import Literal

import tyro

from app.config import as_dict, load_config
from app.policies import POLICY_NAMES, make_policy
from app.version import software_version
from sim_handover.motions import SETTINGS, load_trial_spec
from sim_handover.objects import HOUSEHOLD_OBJECTS, load_object_spec, pool_split
from sim_handover.specs import SpecError
from sim_handover.trial import TrialConfig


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
    from sim_handover.batch import trial_record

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
        policy: expert, or (once they land) servo, gaddpg or a checkpoint path.
        objects: 'all', or comma-separated library names / pool_NNN (random_urdfs pool).
        settings: 'all', or comma-separated: left, middle, right, left_to_right, right_to_left.
        repeats: trials per object and setting.
        seed: batch seed; each trial's seed derives from it, the object, setting and repeat.
        object_spec: TOML file of a user object (mesh or URDF); replaces --objects.
        trial_spec: TOML file of a user motion (timed waypoints); replaces --settings.
        mode: lockstep (in-process, simulated time). realtime needs the Zenoh pipeline (issue 3).
        workers: parallel trial processes.
        db: study database (SQLite) to record every trial into as it finishes, with its events.
        participant: pseudonymous participant code the trials belong to (created if new).
        video: folder for one GIF clip per trial.
        out: write the Trials JSON here.
        config: TOML overriding the trial configuration ([world], [camera], [judge], ...).
        progress: show the progress bar.
    """
    from sim_handover.batch import BatchJob, expand_trials, format_table, run_batch, trials_document

    if seed < 0 or repeats < 1 or workers < 1:
        raise SystemExit(f"--seed must be >= 0, --repeats and --workers >= 1 (got {seed}, {repeats}, {workers})")
    if policy not in POLICY_NAMES:
        raise SystemExit(f"unknown policy {policy!r}; available now: {', '.join(POLICY_NAMES)}")
    if mode == "realtime":
        raise SystemExit("--mode realtime runs trials through the Zenoh pipeline, which is not built yet; use lockstep")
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
    jobs = [BatchJob(k, functools.partial(make_policy, policy), trial_config, spec, video) for k in keys]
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
        results = run_batch(jobs, workers=workers, progress=progress, on_result=record)
    doc = trials_document(results, policy=policy, checkpoint=None, version=software_version(), seed=seed,
                          mode=mode, config=as_dict(trial_config))
    print(format_table(doc))
    errors = [t for t in doc["trials"] if t["outcome"] == "error"]
    for t in errors[:3]:
        print(f"\nerror in {t['object']}/{t['setting']}/r{t['repeat']}:\n{t['error']}", file=sys.stderr)
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=1))
        print(f"wrote {out}")


def bench(which: tyro.conf.Positional[Literal["sim", "perception", "pipeline", "all"]] = "all",
          out: Path | None = None, trials: int = 6, frames: int = 200, objects: int = 10,
          pipeline_frames: int = 1000, soak_s: float = 0.0, seed: int = 0) -> None:
    """Benchmarks; prints a table and writes the Bench JSON.

    Args:
        which: sim (trial throughput, camera frame cost), perception (tracking error against
            ground truth on the five settings, perception step time), pipeline (camera capture
            to perception track over Zenoh on loopback, the perception node in its own
            process; policy, safety and robot stages arrive with their issues).
        out: write the Bench JSON here.
        trials: headless expert trials timed for throughput.
        frames: camera frames timed for frame cost.
        objects: library objects (first N) tracked through all five settings.
        pipeline_frames: clouds sent at 30 fps through the pipeline bench.
        soak_s: stretch the pipeline bench to at least this long (300 for the 5-minute soak).
        seed: seed of the benchmark trials.
    """
    from app.bench import run_benchmarks

    doc = run_benchmarks(which, trials=trials, frames=frames, seed=seed, objects=objects,
                         pipeline_frames=pipeline_frames, soak_s=soak_s)
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=1))
        print(f"wrote {out}")


def run(host: str = "127.0.0.1", port: int = 8080, policy: str = "expert", seed: int = 0,
        headless: bool = True, config: Path | None = None, db: Path | None = Path("runs/study.db")) -> None:
    """Live session: trials run continuously in real time, shown in the browser on host:port.

    Args:
        host: address the dashboard binds (loopback by default).
        port: dashboard port.
        policy: policy controlling the robot.
        seed: seed of the first trial; each next trial takes the next repeat.
        headless: no PyBullet window (pass --no-headless for the PyBullet GUI as well).
        config: TOML overriding the trial configuration.
        db: study store that records every trial (pass --db None to record nothing).
    """
    from app.live_view import serve_live_trials

    serve_live_trials(host=host, port=port, policy=policy, seed=seed, gui=not headless,
                      config=load_config(TrialConfig, config), db=db)


def node(name: tyro.conf.Positional[Literal["perception"]], listen: tuple[str, ...] = ("tcp/127.0.0.1:0",),
         connect: tuple[str, ...] = (), router: bool = False, namespace: str = "default",
         duration_s: float | None = None) -> None:
    """Run one node alone (e.g. on another machine), until Ctrl-C.

    Args:
        name: the node: perception (the other nodes arrive with the pipeline issue).
        listen: Zenoh endpoints to listen on (loopback by default; name another address to serve a network).
        connect: Zenoh endpoints of peers or a router to connect to.
        router: run as a client of the router given in --connect instead of as a peer.
        namespace: key space handover/<namespace>/...
        duration_s: stop after this long (default: run until Ctrl-C).
    """
    from app.nodes.perception_node import run_perception_node
    from app.transport import TransportConfig

    try:
        transport = TransportConfig(mode="client" if router else "peer", listen=() if router else listen,
                                    connect=connect, namespace=namespace)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    print(f"node {name}: namespace {namespace!r}, listen {list(transport.listen)}, connect {list(transport.connect)}",
          flush=True)
    stats = run_perception_node(transport, duration_s=duration_s)
    print(f"node {name}: published {stats.get('published', 0)} tracks, dropped {stats.get('decoder', {})}", flush=True)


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


def main() -> None:
    tyro.extras.subcommand_cli_from_dict(
        {"trials": trials, "bench": bench, "run": run, "node": node, "export": export},
        description="Human-to-robot handover: simulation, evaluation and live sessions.",
    )


if __name__ == "__main__":
    main()
