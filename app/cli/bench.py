"""``handover bench``: the benchmarks and their Bench JSON."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import tyro

from app.cli.common import write_json


def bench(which: tyro.conf.Positional[Literal["sim", "perception", "pipeline", "policy", "faults", "all"]] = "all",
          out: Path | None = None, trials: int = 6, frames: int = 200, objects: int = 10,
          pipeline_frames: int = 1000, soak_s: float = 0.0, browsers: int = 0,
          browser_priority: Literal["idle", "normal"] = "idle", browser_rounds: int = 2,
          policy_threads: int = 2, policy_trunk: Literal["cpu", "paper"] = "cpu", policy_updates: int = 10,
          seed: int = 0) -> None:
    """Benchmarks; prints a table and writes the Bench JSON.

    Args:
        which: sim (trial throughput, camera frame cost), perception (tracking error against
            ground truth on the five settings, perception step time), pipeline (camera capture
            to perception track over Zenoh on loopback, the perception node in its own
            process; then capture to a command at the robot per stage, through perception,
            policy and safety node processes), policy (GA-DDPG actor batch-1 inference at
            1024 points and at the shipped checkpoint's input size, the BC and TD3 updates, on
            policy_threads threads), faults (the safety layer's fault cases: safe state, time to reach it,
            record complete; not part of all).
        out: write the Bench JSON here.
        trials: headless expert trials timed for throughput.
        frames: camera frames timed for frame cost.
        objects: library objects (first N) tracked through all five settings.
        pipeline_frames: clouds sent at 30 fps through the pipeline bench.
        soak_s: stretch the pipeline bench to at least this long (300 for the 5-minute soak).
        browsers: with pipeline, time the stages alone, with a dashboard node and this many
            websocket viewers that render nothing (as remote browsers are), with the dashboard
            and this many headless Chromium pages, and with no dashboard beside this many
            busy loops at the lowest priority (the load alone), in turn, and report the p99
            ratios.
        browser_priority: scheduling priority of those browsers: idle (Linux's SCHED_IDLE class:
            they run only when nothing else wants to) or normal (as they start).
        browser_rounds: rounds of those conditions (the figures are medians over rounds).
        policy_threads: torch threads of the policy bench (live nodes run with one,
            SupervisorConfig.node_math_threads).
        policy_trunk: the policy bench's trunk sizes: cpu (the shipped policy's; the shipped
            checkpoint is timed too) or paper (TrunkConfig.paper(), the paper's network).
        policy_updates: training updates of each kind the policy bench times.
        seed: seed of the benchmark trials.
    """
    from app.bench.benches import run_benchmarks

    doc = run_benchmarks(which, trials=trials, frames=frames, seed=seed, objects=objects,
                         pipeline_frames=pipeline_frames, soak_s=soak_s, browsers=browsers,
                         browser_priority=browser_priority, browser_rounds=browser_rounds,
                         policy_threads=policy_threads, policy_trunk=policy_trunk, policy_updates=policy_updates)
    if out:
        write_json(out, doc)
