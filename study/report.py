"""One self-contained HTML report of a study export: session metadata, overall numbers,
summary tables and the figures embedded as base64 PNG data URIs (no external files)."""

from __future__ import annotations

import base64
import html
from collections.abc import Mapping, Sequence
from pathlib import Path

_CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:0.85em}
th,td{border:1px solid #ccc;padding:3px 7px;text-align:right}th{background:#f0f0f0}
td.l,th.l{text-align:left}img{max-width:100%;border:1px solid #eee;margin:0.5em 0}
h2{border-bottom:1px solid #ddd;padding-bottom:3px}"""


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def html_table(rows: Sequence[Mapping], columns: Sequence[str] | None = None) -> str:
    if not rows:
        return "<p><em>none</em></p>"
    cols = list(columns or rows[0].keys())
    head = "".join(f"<th class='l'>{html.escape(c)}</th>" for c in cols)
    body = []
    for r in rows:
        cells = "".join(f"<td class='{'l' if isinstance(r.get(c), str) else ''}'>{html.escape(_fmt(r.get(c)))}</td>"
                        for c in cols)
        body.append(f"<tr>{cells}</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def data_uri(png: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(Path(png).read_bytes()).decode("ascii")


_GROUP_COLUMNS = ["n", "successes", "success_rate", "time_n", "time_mean_s", "time_std_s", "attempts_mean",
                  "hand_contact_rate", "drop_rate", "timeout_rate", "error_rate", "robot_idle_mean",
                  "human_idle_mean", "concurrent_activity_mean", "functional_delay_mean"]
_TITLES = {"success_by_object_setting": "Success by object and setting",
           "time_to_handover": "Time to handover", "grasp_attempts": "Grasp attempts",
           "likert": "Questionnaire agreement"}


def write_report(path: Path, summary: Mapping, groups: Mapping[str, Sequence[Mapping]],
                 figures: Mapping[str, Path], *, db_path: Path | None = None) -> Path:
    path = Path(path)
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>Handover study report</title>"
             f"<style>{_CSS}</style></head><body><h1>Handover study report</h1>"]
    if db_path is not None:
        parts.append(f"<p>Database: <code>{html.escape(str(db_path))}</code></p>")
    parts.append("<h2>Sessions</h2>")
    parts.append(html_table(summary.get("sessions", []), ["session_id", "participant_id", "policy", "checkpoint",
                                                          "software_version", "seed", "mode", "started_at",
                                                          "ended_at", "n_trials", "n_incomplete"]))
    fr = summary["failure_rates"]
    t = summary["mean_time_to_handover_s"]
    flu = summary.get("fluency", {})
    unfinished = summary["incomplete"]
    overall = [{"metric": "trials", "value": summary["n"]},
               {"metric": "incomplete trials (no result; in no count below)", "value": unfinished["n"]},
               {"metric": "successes", "value": summary.get("successes")},
               {"metric": "success rate", "value": summary["success_rate"]},
               {"metric": "mean time to handover [s]", "value": t},
               {"metric": "mean grasp attempts", "value": summary["mean_grasp_attempts"]},
               *({"metric": f"{k} rate", "value": v} for k, v in fr.items()),
               {"metric": "error rate", "value": summary["error_rate"]},
               *({"metric": f"{k} (mean over trials)", "value": flu[k]["mean"]}
                 for k in ("robot_idle", "human_idle", "concurrent_activity", "functional_delay") if k in flu)]
    parts.append("<h2>Overall</h2>" + html_table(overall, ["metric", "value"]))
    if unfinished["trials"]:
        parts.append("<h2>Incomplete trials</h2><p>Begun but never finished (the recorder or the simulator "
                     "stopped mid-trial); they count in none of the numbers of this report.</p>"
                     + html_table(unfinished["trials"], ["trial_id", "session_id", "participant", "policy", "object",
                                                         "setting", "repeat", "seed", "status", "n_events"]))
    for name, fig in figures.items():
        parts.append(f"<h2>{html.escape(_TITLES.get(name, name))}</h2>"
                     f"<img alt='{html.escape(name)}' src='{data_uri(fig)}'>")
    for name, key in (("object", ["object"]), ("setting", ["setting"]), ("participant", ["participant"]),
                      ("policy", ["policy"]), ("object_setting", ["object", "setting"])):
        if name in groups:
            parts.append(f"<h2>By {html.escape(name.replace('_', ' x '))}</h2>"
                         + html_table(groups[name], key + _GROUP_COLUMNS))
    lik = summary.get("questionnaire", {}).get("by_statement") or []
    if lik:
        parts.append("<h2>Questionnaire</h2>" + html_table(
            lik, ["statement_id", "construct", "text", "reverse", "n", "mean", "median", "std", "mean_coded",
                  "agree_share", "neutral_share", "disagree_share"]))
    parts.append("</body></html>")
    path.write_text("\n".join(parts), encoding="utf-8")
    return path
