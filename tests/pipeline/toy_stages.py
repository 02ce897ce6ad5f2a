"""Test-only stages for the engine's tests: a tiny DAG with once and per-video stages.

make-items (once) -> numbers/<item>/value.txt ; square (per video) -> squares/<item>/value.txt ;
total (once) -> total/total.txt. A value file that holds no number (`make-items.word`) makes
its video fail;
`sleep_s` makes square slow (`marker` names a file it writes "<item> <pid>" to as it starts);
`total.wait` makes total wait for a person;
`total.show_previous` makes it say what it saw of its own earlier output (ctx.previous).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import InputError, Waiting
from pipeline.stage import Context, Stage


@dataclass(frozen=True)
class MakeParams:
    count: int = 3
    start: int = 1
    word: str = ""  # the item whose value is written as a word: its square fails

    def __post_init__(self):
        if self.count < 1:
            raise ValueError(f"count must be >= 1, got {self.count}")


@dataclass(frozen=True)
class SquareParams:
    sleep_s: float = 0.0  # per item, after writing part of the output
    marker: str = ""  # a file to write "<item> <pid>" to when an item starts


@dataclass(frozen=True)
class TotalParams:
    scale: float = 1.0
    wait: bool = False  # raise Waiting, as a stage does that needs a person's annotations
    show_previous: bool = False  # write previous.txt: the total of the earlier output, or none


def make_items(ctx: Context) -> None:
    items = [f"v{i}" for i in range(ctx.params.count)]
    for offset, item in enumerate(items):
        (ctx.out / item).mkdir()
        value = ctx.params.start + offset
        (ctx.out / item / "value.txt").write_text("two" if item == ctx.params.word else str(value))
    ctx.set_items(items)


def square(ctx: Context) -> None:
    source = ctx.inputs["numbers"] / "value.txt"
    text = source.read_text()
    if not text.isdigit():
        raise InputError(source, f"expected a number, got {text!r}")
    value = int(text)
    for _ in ctx.progress(range(4), desc="steps"):
        pass
    (ctx.out / "partial.txt").write_text("started")
    if ctx.params.marker:  # which video started, in which process
        Path(ctx.params.marker).write_text(f"{ctx.item} {os.getpid()}")
    if ctx.params.sleep_s:
        time.sleep(ctx.params.sleep_s)
    (ctx.out / "value.txt").write_text(str(value * value))
    ctx.metric(f"square.{ctx.item}", value * value)


def total(ctx: Context) -> None:
    if ctx.params.wait:
        raise Waiting("annotate round_00 first")
    if ctx.params.show_previous:  # what the stage saw of its own earlier output
        previous = ctx.previous["total"]
        seen = (previous / "total.txt").read_text() if previous is not None else "none"
        (ctx.out / "previous.txt").write_text(seen)
    root = ctx.inputs["squares"]
    values = [
        int((root / item / "value.txt").read_text())
        for item in sorted(
            p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")
        )
    ]
    result = sum(values) * ctx.params.scale
    (ctx.out / "total.txt").write_text(f"{result:g}")
    ctx.metric("total.sum", result)


STAGES = [
    Stage("make-items", make_items, outputs=("numbers",), params=MakeParams, doc="items"),
    Stage(
        "square",
        square,
        inputs=("numbers",),
        outputs=("squares",),
        params=SquareParams,
        scope="per_video",
    ),
    Stage("total", total, inputs=("squares",), outputs=("total",), params=TotalParams),
]
