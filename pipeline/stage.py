"""A stage declared as data, and the context its run function receives.

A stage module declares one `Stage`: its name, the artifacts it reads and writes (named folders
under the work folder), its params (a frozen dataclass filled from the config section of the
same name), and its scope: "once", or "per_video" (run once per item of its first input
artifact, each item in its own subfolder, in parallel with --jobs). The engine builds the DAG
from these declarations and nothing else.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np

T = TypeVar("T")

Scope = Literal["once", "per_video"]

#: Name of the file in which a once-scoped artifact lists the items (videos) that per-video
#: stages downstream of it iterate over.
ITEMS_FILE = "items.json"

#: When stderr is not a terminal (CI, a log file, a cluster job), a long loop logs one line this
#: often, and one at its end, instead of a progress bar's thousands of carriage-return updates.
PROGRESS_EVERY_S = 10.0


@dataclass(frozen=True)
class Stage:
    """Declaration of one pipeline stage.

    name: unique, also the config section of its params (unless `section` says otherwise).
    run: called with a Context; fills ctx.outputs[...] folders; raises InputError on bad input.
    inputs / outputs: artifact names. An artifact is produced by exactly one stage, or bound to
        an external folder in the config's `inputs:` section (a lab's videos, say).
    params: a frozen dataclass type; None when the stage has no params.
    scope: "once" or "per_video".
    code: extra modules (dotted names) whose source counts as this stage's code; the module of
        `run` always counts. A change in any of them reruns the stage.
    key_files: input artifact -> function (folder -> the files in it that count); for those
        inputs only the named files make the stage stale when they change. For a folder people
        work in and a program also writes to (annotation rounds: only what a person saved
        counts), or one whose place a stage needs but not its content (an empty list).
    gpu: the stage computes on ctx.device (it trains or runs a network): on a Dask cluster with
        a CUDA device its task asks for a worker offering the resource GPU.
    optional: inputs the stage runs without when they cannot be made in this config (no stage
        makes them, or theirs cannot run: the real frames a lab has not bound, the truth only
        the demo has); present, they count as any input, absent, ctx.inputs lacks them.
    reads_settings: config sections of other stages whose settings this one also runs with
        (ctx.settings[section]): a stage that puts other frames through the segmenter as
        `segment` does uses `segment`'s settings, not copies of them. They count in its key.
    """

    name: str
    run: Callable[[Context], None]
    inputs: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()
    params: type | None = None
    section: str | None = None
    scope: Scope = "once"
    code: tuple[str, ...] = ()
    key_files: dict[str, Callable[[Path], Iterable[Path]]] = field(default_factory=dict)
    doc: str = ""
    gpu: bool = False
    optional: tuple[str, ...] = ()
    reads_settings: tuple[str, ...] = ()

    @property
    def config_section(self) -> str:
        return self.section or self.name


@dataclass
class Context:
    """Everything a stage's run function gets. It never needs to know where the work folder is.

    inputs: artifact -> read-only folder (for a per-video stage, the item's subfolder of each
        per-video input artifact; the whole folder of once-scoped ones).
    outputs: artifact -> an empty temporary folder to fill; promoted atomically on success.
    item: the video id for a per-video stage, else None.
    settings: section -> params of the other stages' sections the stage declares it reads.
    previous: artifact -> the output folder this stage made last time (complete, read-only), or
        None. The new output replaces it only after run() returns. A stage may reuse costly
        parts of it that its inputs say are still valid (a training stage's earlier refinement
        rounds, say); what it writes must never depend on whether that folder exists.
    """

    stage: str
    params: Any
    inputs: dict[str, Path]
    outputs: dict[str, Path]
    device: str
    seed: int
    item: str | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    previous: dict[str, Path | None] = field(default_factory=dict)
    jobs: int = 1  # worker processes a once-scoped stage may use for a fan-out of its own
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("dlpose"))
    show_progress: bool = True
    #: progress as log lines even on a terminal (a Dask worker's: its lines go to the driver)
    progress_lines: bool = False
    progress_every_s: float = PROGRESS_EVERY_S
    metrics: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def rng(self) -> np.random.Generator:
        """A generator seeded by (global seed, stage, item): reproducible and independent."""
        if not hasattr(self, "_rng"):
            key = [self.seed, *map(ord, self.stage), *map(ord, self.item or "")]
            self._rng = np.random.default_rng(key)
        return self._rng

    @property
    def out(self) -> Path:
        """The output folder, for a stage with exactly one output artifact."""
        if len(self.outputs) != 1:
            raise AttributeError(
                f"stage {self.stage} has {len(self.outputs)} outputs; use ctx.outputs"
            )
        return next(iter(self.outputs.values()))

    def progress(
        self, iterable: Iterable[T], total: int | None = None, desc: str = ""
    ) -> Iterator[T]:
        """Progress over a long loop, labelled with the stage and item: a tqdm bar on a
        terminal, else one log line every `progress_every_s` seconds and one at the end."""
        label = f"{self.stage}[{self.item}]" if self.item else self.stage
        label = f"{label} {desc}".strip()
        if not self.show_progress:
            return iter(iterable)
        if total is None and hasattr(iterable, "__len__"):
            total = len(iterable)
        if self.progress_lines or not sys.stderr.isatty():
            return _progress_lines(iterable, total, label, self.log, self.progress_every_s)
        from tqdm import tqdm

        return iter(tqdm(iterable, total=total, desc=label, leave=False, dynamic_ncols=True))

    def metric(self, name: str, value: float) -> None:
        """Record a named figure ("clips.boundary_error_frames", say) for metrics.json."""
        value = float(value)
        self.metrics[name] = value
        self.log.info("%s = %.6g", name, value)

    def warn(self, message: str) -> None:
        """A problem that does not stop the stage (a truncated video, say); kept in the manifest."""
        self.warnings.append(message)
        self.log.warning("%s%s: %s", self.stage, f"[{self.item}]" if self.item else "", message)

    def set_items(self, items: Iterable[str], artifact: str | None = None) -> None:
        """Declare the items (video ids) that per-video stages downstream iterate over."""
        items = list(items)
        if len(set(items)) != len(items):
            raise ValueError(f"duplicate item ids: {items}")
        folder = self.outputs[artifact] if artifact else self.out
        (folder / ITEMS_FILE).write_text(json.dumps(items, indent=1))


def _progress_lines(
    iterable: Iterable[T], total: int | None, label: str, log: logging.Logger, every_s: float
) -> Iterator[T]:
    """The progress of a loop as a log line every `every_s` seconds and at its end. tqdm has no
    such mode (on any stream it redraws one line with carriage returns), so the pacing is ours;
    the line is tqdm's own formatting."""
    from tqdm import tqdm

    form = "{desc}: {n_fmt}/{total_fmt} ({percentage:.0f}%) [{elapsed}<{remaining}, {rate_fmt}]"
    if total is None:
        form = "{desc}: {n_fmt} [{elapsed}, {rate_fmt}]"

    def line(n: int) -> str:
        return tqdm.format_meter(n, total, time.monotonic() - start, prefix=label, bar_format=form)

    start = last = time.monotonic()
    n, shown = 0, None
    for value in iterable:
        yield value
        n += 1
        if time.monotonic() - last >= every_s:
            log.info(line(n))
            last, shown = time.monotonic(), n
    if shown != n:
        log.info(line(n))
