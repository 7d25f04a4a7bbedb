"""The errors the project raises for its user: a bad input, file or setting, said in one message.

Library code raises these; only the ``handover`` command turns them into an exit status
(``handover: <message>`` on stderr, status 2). Anything else that escapes is a bug and keeps
its traceback.
"""

from __future__ import annotations


class HandoverError(Exception):
    """Base of the project's own errors; ``str(error)`` is the whole message for the user."""


class ConfigError(HandoverError):
    """A configuration file or setting that cannot be used (core.config.SpecError is one)."""


class PolicyError(HandoverError):
    """A policy that cannot be made: an unknown name, a missing or unreadable checkpoint."""


class InputError(HandoverError):
    """A file a command reads is missing or is not what it must be (a Trials JSON, a dataset,
    a recording, a study database)."""


class PipelineError(HandoverError):
    """The live pipeline cannot run: its nodes do not come up, or one keeps failing."""


class UsageError(HandoverError):
    """Command options that name nothing known or do not go together."""


class Terminated(BaseException):
    """SIGTERM turned into an exception, so that a long run unwinds (its pools stop, its files
    close whole). A BaseException, as KeyboardInterrupt is: ``except Exception`` does not
    swallow it. The command exits with 128 + ``signum``."""

    def __init__(self, signum: int):
        super().__init__(f"terminated by signal {signum}")
        self.signum = signum
