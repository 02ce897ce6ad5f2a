"""Extra `dlpose` subcommands that stage modules contribute (e.g. `dlpose simulate`)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Command:
    """A subcommand: `configure` adds its arguments; `run` does the work and returns an exit code.

    `run` raises pipeline.errors.DlposeError (InputError, ConfigError) for bad input; the CLI
    turns that into a one-line message and exit code 2.
    """

    name: str
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
