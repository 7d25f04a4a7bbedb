"""Software version recorded with every result (package version plus the git commit), the
machine that timed results ran on, and the command line that produced them."""

from __future__ import annotations

import functools
import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path


@functools.cache
def software_version() -> str:
    try:
        version = metadata.version("handover")
    except metadata.PackageNotFoundError:
        version = "0+unknown"
    try:
        root = Path(__file__).resolve().parent.parent
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                                text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit, dirty = "", ""
    if commit:
        version += f"+g{commit}" + (".dirty" if dirty else "")
    return version


@functools.cache
def source_commit() -> str | None:
    """The full hash of the checked-out commit (None outside a git checkout): what a training
    run's provenance.json names, so that the code that made a checkpoint can be checked out."""
    try:
        done = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent.parent,
                              capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() or None


def cpu_model(cpuinfo: str) -> str | None:
    """The first ``model name`` of a Linux /proc/cpuinfo text (None if it has none)."""
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and value.strip():
            return value.strip()
    return None


@functools.cache
def machine_description() -> str:
    """CPU model and logical core count, ``<model name from /proc/cpuinfo>, <n> cores``:
    timings (benchmarks, a training run's seconds) mean little without it, and a resumed run
    may span several machines."""
    try:
        model = cpu_model(Path("/proc/cpuinfo").read_text())
    except OSError:
        model = None
    return f"{model or platform.processor() or platform.machine()}, {os.cpu_count()} cores"
