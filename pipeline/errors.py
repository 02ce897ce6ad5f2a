"""Errors the user can fix. The CLI prints them as one line, with no traceback, and exits 2.

Anything else that escapes a stage is a bug in dlpose and is shown with its traceback.
"""

from __future__ import annotations

from pathlib import Path


class DlposeError(Exception):
    """Base of the expected errors: bad input, bad config, a broken stage graph."""


class InputError(DlposeError):
    """A file the user handed us is unusable; the message names the file and what is wrong."""

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


class ConfigError(DlposeError):
    """A config value is unknown, of the wrong type or out of range; names key, value and source."""


class Waiting(DlposeError):
    """The stage cannot run until a person acts (annotates a round, say). Not a failure: the
    runner reports the message, skips what depends on the stage, and the run still succeeds."""


class GraphError(DlposeError):
    """The stage declarations do not form a valid DAG (cycle, missing producer, unknown stage)."""
