"""Training commands: ``handover train``, ``train-plot``, ``train-grasp-score`` and ``grasp-score-eval``."""

from __future__ import annotations

import json
from pathlib import Path

import tyro

from app.cli.common import write_json
from app.policies import POLICY_NAMES, gate_config
from app.version import machine_description, software_version, source_commit
from core.config import as_dict, load_config, toml_text
from core.errors import ConfigError, InputError, UsageError
from core.provenance import command_line


def train(config: Path, resume: bool = False, out: Path | None = None, progress: bool = True) -> None:
    """Train the GA-DDPG policy (BC on DART demonstrations, DAgger, TD3 with goal auxiliary losses).

    Args:
        config: TrainConfig TOML (configs/train/); every default lives in policy/training/config.py.
        resume: continue the run in --out from its last checkpoint.
        out: run directory (default runs/train/<config name>): policy.pt, metrics.jsonl, training.png, state,
            recipe.toml (the config spelled out) and provenance.json (recipe file, commit, command, seed).
        progress: show the progress bar.
    """
    from policy.training.config import TrainConfig
    from policy.training.loop import train as train_policy
    from policy.training.plot import read_metrics
    from policy.training.validation import best_row

    train_config = load_config(TrainConfig, config)
    out = out or Path("runs/train") / config.stem
    try:
        rows = train_policy(train_config, out, resume=resume, progress=progress, version=software_version(),
                            machine=machine_description(),
                            provenance={"recipe": str(config), "commit": source_commit(),
                                        "version": software_version(), "command": command_line()})
    except (FileExistsError, FileNotFoundError) as e:
        raise UsageError(str(e)) from None
    except ValueError as e:
        raise ConfigError(str(e)) from None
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


def _print_best_snapshots(run: Path) -> None:
    """Each phase's best validated snapshot, the file and its validation success."""
    from policy.training.loop import RunFiles
    from policy.training.plot import read_metrics
    from policy.training.validation import best_of_each_phase

    for phase, row in best_of_each_phase(read_metrics(run / "metrics.jsonl")).items():
        print(f"best {phase} snapshot: {RunFiles(run).snapshot(row['iteration'])} (iteration {row['iteration']}, "
              f"validation success {row['validation_success']:.1%} of {row['validation_trials']} trials)")


def train_plot(run: tyro.conf.Positional[Path], out: Path | None = None) -> None:
    """Plot a training run's curves (losses, rollout success, goal error, the critic's figures)
    from its metrics.jsonl, and print each phase's best validated snapshot and the minutes the
    run recorded (per phase: rollouts, updates, validations; the holdable-object search; the
    total).

    Args:
        run: run directory of `handover train`.
        out: PNG to write (default: RUN/training.png).
    """
    from policy.training.plot import plot_training

    if not (run / "metrics.jsonl").is_file():
        raise InputError(f"{run / 'metrics.jsonl'}: no such file (is {run} a `handover train` run?)")
    print(f"wrote {plot_training(run / 'metrics.jsonl', out or run / 'training.png')}")
    _print_best_snapshots(run)
    _print_run_time(run)


def train_grasp_score(out: Path, samples: int = 1000, seed: int = 0, workers: int = 1, data: Path | None = None,
                      config: Path | None = None, max_data_minutes: float | None = None, progress: bool = True) -> None:
    """Train the grasp-score evaluator of the close gate: simulator data (gripper poses around
    held objects, closed and judged), BCE, threshold picked on held-out validation objects.

    Args:
        out: run directory: data_{train,val,test}.npz (+ .json), grasp_score.pt, metrics.json, roc.png,
            recipe.toml (the config spelled out) and provenance.json (recipe file, commit, command, seed).
        samples: simulated grasp samples in all (70% train, 15% validation, 15% test).
        seed: seed of the data and the training.
        workers: parallel sample processes.
        data: reuse the datasets of this earlier run directory instead of generating them.
        config: TOML with [data] and [train] tables (configs/grasp_score.toml).
        max_data_minutes: stop generating data after this long and train on what is done.
        progress: show progress.
    """
    from policy.training.grasp_score_train import GraspScoreRunConfig
    from policy.training.grasp_score_train import train_grasp_score as train_score

    if samples < 3 or workers < 1 or seed < 0:
        raise UsageError(f"--samples must be >= 3, --workers >= 1, --seed >= 0 (got {samples}, {workers}, {seed})")
    run_config = load_config(GraspScoreRunConfig, config)
    out.mkdir(parents=True, exist_ok=True)
    (out / "recipe.toml").write_text(toml_text(as_dict(run_config), "The recipe this evaluator was trained with, "
                                               "every field spelled out (provenance.json: where it came from)."))
    provenance = {"recipe": None if config is None else str(config), "commit": source_commit(),
                  "version": software_version(), "seed": seed, "command": command_line()}
    (out / "provenance.json").write_text(json.dumps(provenance, indent=1) + "\n")
    try:
        doc = train_score(out, samples, seed, run_config, workers=workers, data_dir=data, progress=progress,
                          version=software_version(),
                          max_data_s=None if max_data_minutes is None else 60 * max_data_minutes)
    except (FileNotFoundError, ValueError) as e:
        raise InputError(str(e)) from None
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
    from policy.grasp_score import DEFAULT_CHECKPOINT, GraspScorer, evaluate
    from policy.training.grasp_data import SPLITS, load_dataset

    path = checkpoint or DEFAULT_CHECKPOINT
    names = [s.strip() for s in splits.split(",") if s.strip()]
    unknown = sorted(set(names) - set(SPLITS))
    if not names or unknown:
        raise UsageError(f"--splits: expected some of {', '.join(SPLITS)}, got {splits!r}")
    try:
        points = sorted({float(t) for t in thresholds.split(",") if t.strip()})
    except ValueError:
        raise UsageError(f"--thresholds: expected comma-separated numbers, got {thresholds!r}") from None
    if any(not 0.0 <= t <= 1.0 for t in points):
        raise UsageError(f"--thresholds: each must be in [0, 1], got {thresholds!r}")
    try:
        scorer = GraspScorer.from_checkpoint(path)
        datasets = {s: load_dataset(data / f"data_{s}.npz") for s in names}
    except (FileNotFoundError, ValueError) as e:
        raise InputError(f"grasp-score-eval: {e}") from None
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
        write_json(out, {"version": software_version(), "checkpoint": str(path), "data": str(data),
                         "own_threshold": scorer.threshold, "splits": report})
