"""Faults of a run on this machine: the driver killed, stopped or interrupted, a worker killed.
Each ends in at most one sentence, leaves nothing partial taken as done, and a rerun gives the
outputs of an uninterrupted run (the test-only stages of toy_stages.py, two worker processes)."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from tests.pipeline.test_runner import tree

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "DLPOSE_REGISTRY": "tests.pipeline.toy_stages", "PYTHONPATH": str(ROOT)}
#: The driver as a terminal starts it, SIGINT raising KeyboardInterrupt, even when the suite
#: runs in the background (`make test &` starts its children with SIGINT ignored).
FOREGROUND = (
    "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
    "from pipeline.cli import main; sys.exit(main(sys.argv[1:]))"
)
SLOW = ("--set", "square.sleep_s=1")


def command(work: Path, *args: str) -> list[str]:
    return [sys.executable, "-c", FOREGROUND, "run", "--workdir", str(work), "--jobs", "2", *args]


def start(work: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        command(work, *args),
        env=ENV,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def finish(work: Path, *args: str) -> None:
    done = subprocess.run(command(work, *args), env=ENV, cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> dict[str, bytes]:
    work = tmp_path_factory.mktemp("clean") / "work"
    finish(work, "-q")
    return tree(work)


def started(work: Path, sleep_s: float) -> tuple[subprocess.Popen, Path]:
    """A run whose videos each take `sleep_s`, once its first video has started; and the marker
    file that video wrote ("<item> <worker pid>")."""
    marker = work.parent / "marker"
    proc = start(work, "--set", f"square.sleep_s={sleep_s}", "--set", f"square.marker={marker}")
    deadline = time.time() + 60
    while not marker.exists():
        assert proc.poll() is None and time.time() < deadline, "the stage never started"
        time.sleep(0.02)
    return proc, marker


def results(work: Path) -> dict[str, bytes]:
    """What counts as done: every result file (temporary folders are engine files)."""
    return tree(work) if work.exists() else {}


def test_sigkill_of_the_driver_at_ten_points_leaves_nothing_partial_and_resumes(
    tmp_path, uninterrupted
):
    """kill -9 of the driver at random moments of a run: its workers end too (within a
    second), nothing is promoted after the kill, and the run resumes to the same outputs."""
    work, chance = tmp_path / "work", random.Random(33)
    for _ in range(10):
        proc = start(work, *SLOW)
        time.sleep(chance.uniform(0.2, 3.0))  # startup, make-items, square, total
        workers = psutil.Process(proc.pid).children(recursive=True)
        proc.kill()
        proc.wait()
        kept = results(work)
        _, alive = psutil.wait_procs(workers, timeout=10)
        assert not alive, f"workers still running after the driver's kill: {alive}"
        time.sleep(0.5)
        assert results(work) == kept, "a worker promoted its output after the driver died"
        # every result folder is whole: a value file never without its manifest
        for value in work.glob("squares/v*/value.txt"):
            assert (value.parent / ".manifest.json").is_file()
    finish(work, *SLOW)
    assert results(work) == uninterrupted
    assert not list(work.rglob(".tmp-*"))


@pytest.mark.parametrize(
    ("sig", "code", "line"),
    [
        (signal.SIGINT, 130, "dlpose: interrupted; what was finished is kept"),
        (signal.SIGTERM, 128 + signal.SIGTERM, "dlpose: stopped by SIGTERM; what was finished"),
    ],
)
def test_sigint_and_sigterm_of_a_local_run_end_its_workers_at_once(
    tmp_path, uninterrupted, sig, code, line
):
    work = tmp_path / "work"
    proc, _ = started(work, sleep_s=30)
    workers = psutil.Process(proc.pid).children(recursive=True)
    sent = time.time()
    proc.send_signal(sig)  # to the driver alone, as `kill` and a batch system send it
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == code, out
    assert out.rstrip().splitlines()[-1].startswith(line) and "Traceback" not in out
    _, alive = psutil.wait_procs(workers, timeout=10)
    assert not alive and time.time() - sent < 15  # not after their 30-s jobs
    assert not (work / "squares" / "v0").exists() and not (work / "squares" / "v1").exists()
    finish(work)
    assert results(work) == uninterrupted


def test_a_worker_killed_mid_task_is_named_and_the_rerun_finishes(tmp_path, uninterrupted):
    work = tmp_path / "work"
    proc, marker = started(work, sleep_s=5)
    item, pid = marker.read_text().split()
    os.kill(int(pid), signal.SIGKILL)  # as the kernel's out-of-memory killer does
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1, out
    assert f"x square[{item}]: failed: its worker process died" in out and "Traceback" not in out
    assert not (work / "squares" / item).exists()
    finish(work)
    assert results(work) == uninterrupted


def test_a_second_run_on_one_work_folder_stops_with_one_line(tmp_path, uninterrupted):
    work = tmp_path / "work"
    first, _ = started(work, sleep_s=2)
    second = subprocess.run(command(work), env=ENV, cwd=ROOT, capture_output=True, text=True)
    assert second.returncode == 2 and second.stdout == ""
    assert second.stderr == f"dlpose: error: another dlpose run is using the work folder {work}\n"
    out, _ = first.communicate(timeout=120)
    assert first.returncode == 0, out  # the first run was not disturbed
    assert results(work) == uninterrupted
