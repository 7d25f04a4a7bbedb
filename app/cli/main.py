"""The ``handover`` command: one subcommand per function of the command-group modules beside this one.

The project's own errors (core.errors.HandoverError, configuration files' SpecError among them)
end here: ``handover: <message>`` on stderr and exit status 2, the status of a bad option.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import tyro

from app.cli.bench import bench
from app.cli.live import node, replay, run
from app.cli.results import results
from app.cli.study import export
from app.cli.train import grasp_score_eval, train, train_grasp_score, train_plot
from app.cli.trials import ablation, compare, gate_trials, trace, trials
from core.errors import HandoverError, Terminated

COMMANDS = {
    "trials": trials, "compare": compare, "bench": bench, "run": run, "node": node, "replay": replay,
    "export": export, "train": train, "train-plot": train_plot, "train-grasp-score": train_grasp_score,
    "grasp-score-eval": grasp_score_eval, "gate-trials": gate_trials, "ablation": ablation, "trace": trace,
    "results": results,
}

#: the exit status of a command stopped by one of the project's errors (as of a bad option)
ERROR_STATUS = 2


def main(args: Sequence[str] | None = None) -> None:
    """Parse ``args`` (default: the command line) and run the command."""
    try:
        tyro.extras.subcommand_cli_from_dict(
            COMMANDS, prog="handover", description="Human-to-robot handover: simulation, evaluation and live sessions.",
            args=args)
    except HandoverError as e:
        print(f"handover: {e}", file=sys.stderr)
        raise SystemExit(ERROR_STATUS) from None
    except Terminated as e:
        raise SystemExit(128 + e.signum) from None


if __name__ == "__main__":
    main()
