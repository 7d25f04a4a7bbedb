"""The dashboard's panel texts (markdown) from a :class:`app.dashboard.state.Snapshot`: pure."""

from __future__ import annotations

from app.dashboard.state import CAMERA_CHAIN, Snapshot, StageLatency
from app.runtime.messages import SafetyStatus


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.1f}"


def handover_markdown(snap: Snapshot) -> str:
    lines = [f"**State** {snap.handover_state}"]
    trial = snap.current_trial
    if trial is not None:
        lines[0] += "  "
        lines.append(f"**Trial** {trial.object} / {trial.setting} / r{trial.repeat} (`{trial.policy}`)")
    return "\n".join(lines)


def grasp_markdown(snap: Snapshot) -> str:
    """What the grasp-score plot means for this policy: a gate's line, or a score shown only."""
    if not len(snap.grasp_score):
        return "no grasp score yet"
    latest = f"latest **{snap.grasp_score[-1]:.2f}**"
    if snap.grasp_threshold is None:
        return f"{latest}; shown only: this policy closes by its cage test, not by the score"
    return f"{latest}; the gate closes at **{snap.grasp_threshold:.2f}** (dashed line)"


def safety_markdown(status: SafetyStatus | None) -> str:
    """Separation, speed scale and the active limits or watchdogs; ``speed_scale`` is read
    if the message carries it."""
    if status is None:
        return "no safety status yet"
    distance = "no hand seen" if status.hand_distance_m is None else f"{status.hand_distance_m * 100:.1f} cm"
    lines = [f"**E-stop** {'LATCHED' if status.estop_latched else 'released'}  ",
             f"**Protective stop** {'yes' if status.protective_stop else 'no'}  ",
             f"**Hand distance** {distance}  "]
    speed_scale = getattr(status, "speed_scale", None)
    if speed_scale is not None:
        lines.append(f"**Speed scale** {speed_scale:.0%}  ")
    lines.append(f"**Active** {', '.join(status.reasons) if status.reasons else 'none'}")
    return "\n".join(lines)


def latency_markdown(latency: tuple[StageLatency, ...]) -> str:
    """Age of each stage's message on arrival (capture to here), and what a stage of the
    camera chain adds over the one before it (median against median)."""
    if not latency:
        return "no timed messages yet"
    rows = ["| stage | median ms | p95 ms | adds ms |", "|---|---|---|---|"]
    previous = None
    for s in latency:
        chained = s.stage in CAMERA_CHAIN and previous is not None
        adds = _ms(s.median_s - previous.median_s) if chained else ""
        rows.append(f"| {s.stage} | {_ms(s.median_s)} | {_ms(s.p95_s)} | {adds} |")
        previous = s if s.stage in CAMERA_CHAIN else previous
    return "\n".join(rows)


def trials_markdown(snap: Snapshot, max_rows: int = 10) -> str:
    """Running success rate and time to handover, then the latest ``max_rows`` trials."""
    done = snap.finished
    rate = "n/a" if snap.success_rate is None else f"{snap.success_rate:.0%}"
    mean_t = snap.mean_time_to_handover_s
    lines = [f"**Success** {rate} of {len(done)} finished  ",
             f"**Mean time to handover** {'n/a' if mean_t is None else f'{mean_t:.2f} s'}"]
    if snap.trials:
        lines += ["", "| # | object | setting | outcome | time s |", "|---|---|---|---|---|"]
        first = max(len(snap.trials) - max_rows, 0)
        for number, t in enumerate(snap.trials[first:], start=first + 1):
            time_s = "" if t.time_to_handover_s is None else f"{t.time_to_handover_s:.2f}"
            lines.append(f"| {number} | {t.object} | {t.setting} | {t.outcome or 'running'} | {time_s} |")
    return "\n".join(lines)
