"""Context.progress: a bar on a terminal, a few plain log lines on anything else."""

from __future__ import annotations

import io
import logging

import pytest

import pipeline.stage
from pipeline.cli import main
from pipeline.stage import PROGRESS_EVERY_S, Context


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture
def clock(monkeypatch):
    """A fake clock for pipeline.stage: each loop step below advances it by `step` seconds."""
    now = [1000.0]
    monkeypatch.setattr(pipeline.stage.time, "monotonic", lambda: now[0])
    return now


def context(log_stream: io.StringIO) -> Context:
    log = logging.getLogger("test-progress")
    log.handlers[:] = [logging.StreamHandler(log_stream)]
    log.setLevel(logging.INFO)
    log.propagate = False
    return Context(stage="toy", params=None, inputs={}, outputs={}, device="cpu", seed=0,
                   item="v0", log=log)  # fmt: skip


def slow(n: int, clock: list[float], step: float):
    for i in range(n):
        clock[0] += step
        yield i


def test_a_log_that_is_not_a_terminal_gets_a_line_every_10_s_and_one_at_the_end(monkeypatch, clock):
    stderr, lines = io.StringIO(), io.StringIO()
    monkeypatch.setattr("sys.stderr", stderr)
    ctx = context(lines)
    # 6,400 steps of 1/64 s: 100 s, so ten lines instead of 6,400 updates
    assert list(ctx.progress(slow(6400, clock, 1 / 64), total=6400, desc="frames")) == list(
        range(6400)
    )
    text = lines.getvalue()
    assert "\r" not in text and stderr.getvalue() == ""
    out = text.splitlines()
    assert PROGRESS_EVERY_S == 10.0 and len(out) == 10
    assert all(line.startswith("toy[v0] frames: ") and "it/s]" in line for line in out)
    assert out[0] == "toy[v0] frames: 640/6400 (10%) [00:10<01:30, 64.00it/s]"
    assert out[-1] == "toy[v0] frames: 6400/6400 (100%) [01:40<00:00, 64.00it/s]"


def test_a_short_loop_without_a_total_gets_one_line(monkeypatch, clock):
    monkeypatch.setattr("sys.stderr", io.StringIO())
    lines = io.StringIO()
    list(context(lines).progress(slow(7, clock, 0.5)))
    assert lines.getvalue() == "toy[v0]: 7 [00:03,  2.00it/s]\n"


def test_a_terminal_gets_a_tqdm_bar_and_no_log_lines(monkeypatch, clock):
    terminal, lines = Terminal(), io.StringIO()
    monkeypatch.setattr("sys.stderr", terminal)
    assert list(context(lines).progress(range(50), desc="frames")) == list(range(50))
    assert lines.getvalue() == "" and "toy[v0] frames:" in terminal.getvalue()
    assert "\r" in terminal.getvalue()


def test_progress_lines_even_on_a_terminal_when_asked(monkeypatch, clock):
    terminal, lines = Terminal(), io.StringIO()
    monkeypatch.setattr("sys.stderr", terminal)
    ctx = context(lines)
    ctx.progress_lines = True
    list(ctx.progress(range(3)))
    assert terminal.getvalue() == "" and lines.getvalue().startswith("toy[v0]: 3/3 (100%)")


def test_a_run_logged_to_a_file_gets_one_line_per_video_from_the_worker_processes(
    tmp_path, toy_registry, capfd
):
    """Worker processes log too (they are spawned, so the engine sets up their logging)."""
    assert main(["run", "--workdir", str(tmp_path), "--jobs", "2"]) == 0
    err = capfd.readouterr().err
    assert "\r" not in err
    for item in ("v0", "v1", "v2"):
        assert f"INFO dlpose: square[{item}] steps: 4/4 (100%)" in err
