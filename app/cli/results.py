"""`handover results`: the documents whose figures come from the result JSON under results/."""

from __future__ import annotations


def results(check: bool = False) -> None:
    """Write docs/results.md, docs/ablation.md and README.md's headline block from the result JSON under results/.

    Args:
        check: write nothing; list the documents that differ from the JSON and exit 1 if any do.
    """
    from app.eval.results import repository_root, write_results

    report = write_results(repository_root(), check)
    print("\n".join(report) or "docs/results.md, docs/ablation.md and README.md agree with results/")
    if check and report:
        raise SystemExit(1)
