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


def test_the_demo_says_its_time_from_this_machines_speed(monkeypatch, capsys):
    from types import SimpleNamespace

    from stages.scoring import demo

    reference = demo.REFERENCE
    monkeypatch.setattr(demo.training, "cpu_bf16_native", lambda: False)
    monkeypatch.setattr(demo, "calibration_seconds", lambda: 2 * reference["calibration_s"])
    args = SimpleNamespace()
    demo.estimate(args)
    out = capsys.readouterr().out
    assert out.startswith(
        f"demo: a full run takes about {demo.duration(2 * reference['wall_s'])} on this machine "
    )
    assert "in 2.00x its time" in out
    # round 0's keypoint training, then each later round's: a time per run of the stage
    runs = reference["stages"]["train-keypoints"]
    assert len(runs) == 3 and runs[0] > 2 * runs[1]
    assert args.expected_s["train-keypoints"] == [2 * s for s in runs]
    assert set(args.expected_s) == set(reference["stages"])


def test_with_native_bfloat16_the_vision_stages_scale_by_its_own_speed(monkeypatch, capsys):
    """The demo runs its vision models in bfloat16 where the CPU has it, the rest in float32:
    each stage's expected time scales by the calibration of its precision, the total by both
    in the reference run's proportions."""
    from types import SimpleNamespace

    from stages.scoring import demo

    reference = demo.REFERENCE
    speed = {"fp32": 2.0, "bf16": 0.5}  # this machine's time over the reference's
    monkeypatch.setattr(demo.training, "cpu_bf16_native", lambda: True)
    monkeypatch.setattr(
        demo,
        "calibration_seconds",
        lambda precision="fp32": speed[precision] * reference["calibration_s"],
    )
    args = SimpleNamespace()
    demo.estimate(args)
    out = capsys.readouterr().out
    factor = reference["bf16_share"] * 0.5 + (1 - reference["bf16_share"]) * 2.0
    assert f"about {demo.duration(factor * reference['wall_s'])} on this machine" in out
    assert f"in {factor:.2f}x its time: the vision models' bfloat16 0.50x, float32 2.00x" in out
    stages = reference["stages"]
    assert args.expected_s["train-keypoints"] == [0.5 * s for s in stages["train-keypoints"]]
    assert args.expected_s["train-path2pose"] == [2.0 * s for s in stages["train-path2pose"]]
    assert set(reference["bf16_stages"]) <= set(stages)


def test_the_calibration_is_a_second_of_real_work():
    from stages.scoring.demo import calibration_seconds

    assert 0.001 < calibration_seconds(repeats=1) < 30
    assert 0.001 < calibration_seconds(repeats=1, precision="bf16") < 30


def test_a_stages_running_line_says_its_expected_time(tmp_path, toy_registry, capsys):
    from pipeline import cli, registry

    reg = registry.load()
    args = cli.build_parser(reg).parse_args(["run", "--workdir", str(tmp_path)])
    args.expected_s = {"total": [150.0, 20.0]}  # as `dlpose demo` sets it: a time per run
    waits = cli.build_parser(reg).parse_args(
        ["run", "--workdir", str(tmp_path), "--set", "total.wait=true"]
    )
    waits.expected_s = args.expected_s
    assert cli.run_pipeline(waits, reg, [])[0]  # a run that waits for a person uses no time up
    ok, _ = cli.run_pipeline(args, reg, [])
    assert ok
    out = capsys.readouterr().out
    assert out.count("> total: running (never run; expected about 2 min)") == 2
    assert "> make-items: running (never run)\n" in out  # no estimate, nothing said
    # the stage's next run (the next pass of a command of several) takes the next time, and
    # the last time stays for any run after it
    for _ in range(2):
        assert cli.run_pipeline(args, reg, ["total"], force=True)[0]
        assert "> total: running (forced; expected about 20 s)" in capsys.readouterr().out


def test_durations_read_as_people_say_them():
    from pipeline.runner import duration

    assert [duration(s) for s in (0.2, 40, 89, 210, 3000, 3600, 4235)] == [
        "1 s", "40 s", "89 s", "4 min", "50 min", "1 h 0 min", "1 h 11 min"
    ]  # fmt: skip


def test_the_runs_of_one_command_share_one_pool_of_workers(tmp_path, toy_registry, monkeypatch):
    """`dlpose refine` and `dlpose demo` run several passes: their workers start once (a spawned
    worker imports torch and the stages, seconds each), and end with the command."""
    from pipeline import cli, registry, runner

    pools = []

    class CountedPool(runner.ProcessPoolExecutor):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            pools.append(self)

    monkeypatch.setattr(runner, "ProcessPoolExecutor", CountedPool)
    reg = registry.load()
    args = cli.build_parser(reg).parse_args(["run", "--workdir", str(tmp_path), "-q"])
    with cli.shared_workers(args, reg, jobs=2) as workers:
        for _ in range(2):
            assert cli.run_pipeline(args, reg, [], force=True, jobs=2, workers=workers)[0]
        assert len(pools) == 1 and workers._pool is pools[0]
    assert workers._pool is None  # closed with the command
    assert cli.run_pipeline(args, reg, [], force=True, jobs=2)[0]  # a lone run: its own pool
    assert len(pools) == 2
    assert (tmp_path / "total" / "total.txt").read_text() == "14"
