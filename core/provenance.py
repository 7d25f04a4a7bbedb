"""What a result document records of how it was made."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path


def command_line(argv: list[str] | None = None) -> str:
    """The command that is running, as a shell would take it back (``sys.argv`` by default): the
    program's file name without its folder, then the arguments exactly as given."""
    argv = sys.argv if argv is None else argv
    return shlex.join([Path(argv[0]).name, *argv[1:]]) if argv else ""
