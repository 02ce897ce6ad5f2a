"""The thread cap every job and training stage honours, and the kept freed memory of the
training stages (pipeline/device.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.device import THREADS_ENV, capped_threads, set_torch_threads, torch_threads


@pytest.mark.parametrize(
    ("value", "wanted"), [(None, 2), ("1", 1), ("8", 2), ("0", 2), ("two", 2), ("", 2)]
)
def test_the_cap_lowers_the_engine_s_threads_and_ignores_what_is_not_a_count(
    monkeypatch, value, wanted
):
    if value is None:
        monkeypatch.delenv(THREADS_ENV, raising=False)
    else:
        monkeypatch.setenv(THREADS_ENV, value)
    assert capped_threads(2) == wanted


def test_a_job_gets_at_least_one_thread(monkeypatch):
    monkeypatch.delenv(THREADS_ENV, raising=False)
    assert capped_threads(0) == 1


def test_torch_s_thread_count_is_set_only_where_it_changes(monkeypatch):
    import torch

    calls = []
    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    monkeypatch.setattr(torch, "set_num_threads", calls.append)
    set_torch_threads(2)  # already 2: no call, MKL keeps its dynamic threading
    assert calls == []
    set_torch_threads(1)
    assert calls == [1]


def test_a_block_runs_on_its_threads_and_leaves_the_count_as_it_found_it(monkeypatch):
    import torch

    count = [2]
    calls = []
    monkeypatch.setattr(torch, "get_num_threads", lambda: count[0])
    monkeypatch.setattr(
        torch, "set_num_threads", lambda n: (calls.append(n), count.__setitem__(0, n))
    )
    with torch_threads(1):
        assert count == [1]
    assert count == [2] and calls == [1, 2]
    with torch_threads(2):  # already 2: no call either way
        pass
    assert calls == [1, 2]


_FAULTS = """
import resource, sys
from pipeline.device import keep_freed_memory
if sys.argv[1] == "keep":
    keep_freed_memory()
    keep_freed_memory()  # a second call changes nothing
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    b"x" * (64 << 20)  # 64 MiB, allocated, written and freed (plain malloc: numpy would
    # ask for huge pages, which the kernel gives or not as its memory allows)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_kept_memory_is_reused_instead_of_faulted_in_again_at_every_allocation():
    def faults(mode: str) -> int:
        run = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True,
                             text=True, check=True, cwd=Path(__file__).parents[2])  # fmt: skip
        return int(run.stdout)

    # By default every buffer is a fresh mmap, faulted in anew (20 times the first one's
    # faults); kept, the first buffer's pages are reused by the other 19.
    assert faults("keep") * 5 < faults("default")
