"""``handover export``: a study database as tables, figures and a report."""

from __future__ import annotations

from pathlib import Path

from core.errors import InputError


def export(db: Path, out: Path, questionnaire: Path | None = None, drop_free_text: bool = False) -> None:
    """Export a study database: tidy CSV and Parquet tables, summary JSON, figures, HTML report.

    Args:
        db: study database (SQLite); an older schema version is migrated first.
        out: folder to write into (created if missing).
        questionnaire: TOML file of the questionnaire statements and scale (default: the shipped set).
        drop_free_text: leave text out of the exported event details (researcher notes, messages).
    """
    from study.export import export_study

    if not db.is_file():
        raise InputError(f"{db}: no such study database (record one with `handover trials --db {db}`)")
    # a bad questionnaire file or an unknown schema version raises a HandoverError of its own
    result = export_study(db, out, questionnaire, drop_free_text=drop_free_text)
    s = result["summary"]
    for f in result["files"]:
        print(f"wrote {f}")
    mean_t = s["mean_time_to_handover_s"]
    print(f"{s['n']} trials, success {s['success_rate']:.1%}, mean time to handover "
          + (f"{mean_t:.2f} s" if mean_t is not None else "n/a")
          + f", {s['questionnaire']['n_answers']} questionnaire answers; report: {Path(out) / 'report.html'}")
