"""`dlpose demo`'s checks before any work."""

from __future__ import annotations

import os
import shutil
from collections import namedtuple

from pipeline.cli import main

Usage = namedtuple("Usage", "total used free")


def test_a_demo_without_the_disk_it_needs_stops_before_any_work(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(
        shutil, "disk_usage", lambda path: Usage(10**10, 10**10 - 3 * 10**8, 3 * 10**8)
    )
    work = tmp_path / "work"
    assert main(["demo", "--workdir", str(work)]) == 2
    assert capsys.readouterr().err == (
        f"dlpose: error: the demo needs about 1.5 GB free for {work} (a finished demo holds "
        "1.2 GB), and its disk has 0.30 GB: free some space or give another --workdir\n"
    )
    assert not work.exists()
    # a resumed demo needs only the rest
    (work / "videos").mkdir(parents=True)
    (work / "videos" / "v.avi").write_bytes(b"\0" * 10**6)
    assert main(["demo", "--workdir", str(work)]) == 2
    assert "needs about 1.5 GB free" in capsys.readouterr().err  # 1 MB held: still 1.5


def test_jobs_beyond_the_cores_are_clamped_with_a_warning(tmp_path, toy_registry, capsys):
    cores = os.cpu_count() or 1
    assert main(["run", "--workdir", str(tmp_path), "-q", "--jobs", str(cores + 6)]) == 0
    err = capsys.readouterr().err
    assert f"--jobs {cores + 6} is more than this machine's {cores} cores: {cores}" in err
    assert (tmp_path / "total" / "total.txt").read_text() == "14"
