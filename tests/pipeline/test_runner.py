"""The engine's guarantees, on the test-only stages of toy_stages.py."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from pipeline.cli import main
from pipeline.runner import Job, LocalExecutor
from tests.pipeline.toy_stages import STAGES, SquareParams

ROOT = Path(__file__).resolve().parents[2]


def run(workdir: Path, *args: str) -> int:
    return main(["run", "--workdir", str(workdir), "-q", *args])


def tree(folder: Path) -> dict[str, bytes]:
    """Every result file below `folder` (engine files, whose names start with '.', left out)."""
    out = {}
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder)
        if path.is_file() and not any(p.startswith(".") for p in rel.parts):
            out[rel.as_posix()] = path.read_bytes()
    return out


def ran(capsys) -> list[str]:
    """The jobs that ran during the last command, from its '> job: running' lines."""
    lines = capsys.readouterr().out.splitlines()
    return [line.split(":")[0][2:] for line in lines if line.startswith("> ")]


def test_first_run_builds_everything(tmp_path, toy_registry, capsys):
    assert run(tmp_path) == 0
    assert ran(capsys) == ["make-items", "square[v0]", "square[v1]", "square[v2]", "total"]
    assert (tmp_path / "total" / "total.txt").read_text() == "14"
    assert json.loads((tmp_path / "metrics.json").read_text())["total.sum"] == 14.0


def test_up_to_date_stages_are_skipped(tmp_path, toy_registry, capsys):
    run(tmp_path)
    capsys.readouterr()
    assert run(tmp_path) == 0
    assert ran(capsys) == []


def test_param_change_reruns_that_stage_and_downstream(tmp_path, toy_registry, capsys):
    run(tmp_path)
    capsys.readouterr()
    assert run(tmp_path, "--set", "total.scale=2") == 0
    assert ran(capsys) == ["total"]
    assert (tmp_path / "total" / "total.txt").read_text() == "28"


def test_input_byte_change_reruns_only_that_video(tmp_path, toy_registry, capsys):
    external = tmp_path / "lab_numbers"  # a source: its bytes are the user's to change
    for item, value in (("v0", "1"), ("v1", "2"), ("v2", "3")):
        (external / item).mkdir(parents=True)
        (external / item / "value.txt").write_text(value)
    work, bound = tmp_path / "work", f"inputs.numbers={external}"
    run(work, "--set", bound)
    capsys.readouterr()
    (external / "v1" / "value.txt").write_text("5")
    assert run(work, "--set", bound) == 0
    assert ran(capsys) == ["square[v1]", "total"]
    assert (work / "total" / "total.txt").read_text() == "35"


def test_an_output_changed_since_it_was_made_is_made_again(tmp_path, toy_registry, capsys):
    """A truncated, edited or deleted output file (a frame cut short, a checkpoint cut in
    half) makes its stage stale, saying which file, and the rerun restores it."""
    assert run(tmp_path) == 0
    clean = tree(tmp_path)
    value = tmp_path / "squares" / "v1" / "value.txt"
    for damage in ("cut", "delete", "add"):
        capsys.readouterr()
        if damage == "cut":
            value.write_text(value.read_text()[:0])
        elif damage == "delete":
            value.unlink()
        else:
            (value.parent / "stray.txt").write_text("x")
        main(["status", "--workdir", str(tmp_path)])
        how = {"cut": "changed", "delete": "is missing", "add": "was added"}[damage]
        name = "stray.txt" if damage == "add" else "value.txt"
        assert f"v1 (its output changed since it was made: {name} {how})" in capsys.readouterr().out
        assert run(tmp_path) == 0
        assert ran(capsys) == ["square[v1]"]  # the same bytes again: total is up to date
        assert tree(tmp_path) == clean


def test_code_change_reruns_the_stage(tmp_path, monkeypatch, capsys):
    module_dir = tmp_path / "mod"
    module_dir.mkdir()
    source = ROOT / "tests" / "pipeline" / "toy_stages.py"
    shutil.copy(source, module_dir / "toy_copy.py")
    monkeypatch.syspath_prepend(str(module_dir))
    monkeypatch.setenv("DLPOSE_REGISTRY", "toy_copy")
    work = tmp_path / "work"
    run(work)
    capsys.readouterr()
    with open(module_dir / "toy_copy.py", "a") as fh:
        fh.write("\n# a change to the stages' code\n")
    assert run(work) == 0
    assert ran(capsys) == ["make-items", "square[v0]", "square[v1]", "square[v2]", "total"]


def test_force_reruns_up_to_date_stage(tmp_path, toy_registry, capsys):
    run(tmp_path)
    capsys.readouterr()
    assert run(tmp_path, "total", "--force") == 0
    assert ran(capsys) == ["total"]


def test_until_stops_after_the_stage(tmp_path, toy_registry, capsys):
    assert run(tmp_path, "--until", "square") == 0
    assert ran(capsys)[-1] == "square[v2]"
    assert not (tmp_path / "total").exists()


def test_jobs_2_gives_the_same_outputs_as_jobs_1(tmp_path, toy_registry):
    assert run(tmp_path / "one", "--jobs", "1") == 0
    assert run(tmp_path / "two", "--jobs", "2") == 0
    assert tree(tmp_path / "one") == tree(tmp_path / "two")


def test_failing_video_keeps_the_others_and_names_the_failure(tmp_path, toy_registry, capsys):
    assert run(tmp_path, "make-items", "--set", "make-items.word=v1") == 0
    value = tmp_path / "numbers" / "v1" / "value.txt"
    assert run(tmp_path, "--jobs", "2", "--set", "make-items.word=v1") == 1
    out = capsys.readouterr().out
    assert f"x square[v1]: failed: {value}: expected a number, got 'two'" in out
    assert "Traceback" not in out
    assert "skipped, upstream square failed" in out
    assert (tmp_path / "squares" / "v0" / "value.txt").read_text() == "1"
    assert (tmp_path / "squares" / "v2" / "value.txt").read_text() == "9"
    assert not (tmp_path / "squares" / "v1").exists()
    # Fixed, only the failed video and the downstream stage run.
    assert run(tmp_path) == 0
    assert ran(capsys) == ["make-items", "square[v1]", "total"]


def test_a_full_disk_mid_stage_fails_it_names_the_folder_and_leaves_nothing_done(
    tmp_path, toy_registry, monkeypatch, capsys
):
    import errno

    write_text = Path.write_text

    def disk_full_for_v1(path, *args, **kwargs):
        if path.name == "value.txt" and path.parent.name.startswith(".tmp-v1-"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return write_text(path, *args, **kwargs)

    assert run(tmp_path, "make-items") == 0
    with monkeypatch.context() as patch:
        patch.setattr(Path, "write_text", disk_full_for_v1)
        assert run(tmp_path) == 1  # square wrote partial.txt into v1's folder, then the disk filled
    out = capsys.readouterr().out
    folder = tmp_path / "squares" / "v1"
    assert f"x square[v1]: failed: the disk is full (writing {folder.parent}/.tmp-v1-" in out
    assert f"{folder} was not written (its partial output is removed); free some space" in out
    assert "Traceback" not in out
    assert not folder.exists() and not list(folder.parent.glob(".tmp-*"))
    assert (tmp_path / "squares" / "v0" / "value.txt").read_text() == "1"
    assert run(tmp_path) == 0  # space again: only what failed runs
    assert ran(capsys) == ["square[v1]", "total"]


def test_kill_9_mid_stage_resumes_with_identical_outputs(tmp_path):
    env = {
        **os.environ,
        "DLPOSE_REGISTRY": "tests.pipeline.toy_stages",
        "PYTHONPATH": str(ROOT),
    }
    cmd = [sys.executable, "-m", "pipeline.cli", "run", "--workdir", str(tmp_path / "work"), "-q"]
    proc = subprocess.Popen(
        [*cmd, "--set", "square.sleep_s=60", "--set", f"square.marker={tmp_path / 'marker'}"],
        env=env,
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 60
    while not (tmp_path / "marker").exists():
        assert proc.poll() is None and time.time() < deadline, "the stage never started"
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    squares = tmp_path / "work" / "squares"
    # The interrupted video left only a temporary folder, never a result folder.
    assert not (squares / "v0").exists()
    assert list(squares.glob(".tmp-*"))
    subprocess.run(cmd, env=env, cwd=ROOT, check=True, capture_output=True)
    assert not list((tmp_path / "work").rglob(".tmp-*"))
    clean = tmp_path / "clean"
    subprocess.run(
        [*cmd[:-3], "--workdir", str(clean), "-q"],
        env=env,
        cwd=ROOT,
        check=True,
        capture_output=True,
    )
    assert tree(tmp_path / "work") == tree(clean)


def test_status_explains_each_stage(tmp_path, toy_registry, capsys):
    main(["status", "--workdir", str(tmp_path)])
    out = capsys.readouterr().out
    assert "make-items         never run" in out
    assert "square             waits: after make-items" in out
    run(tmp_path)
    capsys.readouterr()
    main(["status", "--workdir", str(tmp_path), "--set", "square.sleep_s=0.5"])
    out = capsys.readouterr().out
    assert "make-items         up to date" in out
    assert "square             stale" in out and "params changed: sleep_s" in out
    assert "total              waits: after square" in out


def test_dag_text_and_dot(tmp_path, toy_registry, capsys):
    dot = tmp_path / "dag.dot"
    assert main(["dag", "--dot", str(dot)]) == 0
    out = capsys.readouterr().out
    assert "square (per video): numbers -> squares" in out
    assert '"make-items" -> "square" [label="numbers"];' in dot.read_text()


def test_config_show_prints_resolved_values(toy_registry, capsys):
    assert main(["config", "show", "--set", "total.scale=3", "--seed", "7"]) == 0
    out = capsys.readouterr().out
    assert "scale: 3.0" in out and "seed: 7" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["run", "--set", "total.nope=1"], "unknown config key total.nope (from --set)"),
        (
            ["run", "--set", "make-items.count=abc"],
            "make-items.count = 'abc' (from --set): expected an integer",
        ),
        (["run", "--set", "make-items.count=0"], "count must be >= 1, got 0"),
        (["run", "nosuchstage"], "unknown stage 'nosuchstage'"),
        (["run", "--jobs", "0"], "argument --jobs: must be at least 1, got 0"),
        (["run", "--jobs", "abc"], "argument --jobs: expected a whole number, got 'abc'"),
        (["run", "--set", "total.scale"], "--set 'total.scale': expected section.key=value"),
        (["run", "--preset", "nope"], "unknown preset 'nope'"),
        (["run", "--device", "tpu"], "device must be auto, cpu, cuda or cuda:N"),
    ],
)
def test_bad_input_is_one_line_without_traceback(tmp_path, toy_registry, capsys, argv, message):
    # argparse reports its own usage errors by raising SystemExit(2)
    with pytest.raises(SystemExit) if "--jobs" in argv else contextlib.nullcontext():
        code = main([*argv, "--workdir", str(tmp_path)])
        assert code == 2
    err = capsys.readouterr().err
    assert message in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_unknown_key_in_config_file_names_the_file(tmp_path, toy_registry, capsys):
    config = tmp_path / "my.yaml"
    config.write_text("total:\n  scael: 2\n")
    assert main(["run", "--config", str(config), "--workdir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"unknown config key total.scael (from {config})" in err
    assert "known keys of total: scale" in err


def test_cycle_in_declarations_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DLPOSE_REGISTRY", "tests.pipeline.cyclic_stages")
    assert main(["run", "--workdir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "the stages form a cycle: a -> b -> a" in err
    assert len(err.strip().splitlines()) == 1


def test_unusable_work_folder_is_one_line(tmp_path, toy_registry, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert main(["run", "--workdir", str(blocker / "work")]) == 2
    err = capsys.readouterr().err
    assert f"cannot use work folder {blocker / 'work'}" in err
    assert len(err.strip().splitlines()) == 1


def test_read_only_work_folder_is_one_line(tmp_path, toy_registry, capsys):
    work = tmp_path / "ro"
    work.mkdir()
    work.chmod(0o500)
    try:
        if os.access(work, os.W_OK):
            pytest.skip("running as root: permission bits do not stop writes")
        assert main(["run", "--workdir", str(work)]) == 2
        assert "cannot use work folder" in capsys.readouterr().err
    finally:
        work.chmod(0o700)


def test_cuda_without_a_gpu_is_one_line(tmp_path, toy_registry, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    assert main(["run", "--device", "cuda:0", "--workdir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--device cuda:0: CUDA is not available" in err and "Traceback" not in err


def test_bound_input_replaces_its_producer(tmp_path, toy_registry, capsys):
    external = tmp_path / "lab_numbers"
    for item, value in (("a", "3"), ("b", "4")):
        (external / item).mkdir(parents=True)
        (external / item / "value.txt").write_text(value)
    work = tmp_path / "work"
    assert run(work, "--set", f"inputs.numbers={external}") == 0
    assert ran(capsys) == ["square[a]", "square[b]", "total"]
    assert (work / "total" / "total.txt").read_text() == "25"
    assert not (work / "numbers").exists()
    main(["dag", "--set", f"inputs.numbers={external}"])
    assert "make-items: - -> numbers\n    unavailable: off: its output numbers is bound" in (
        capsys.readouterr().out
    )
    # A new file in the lab's folder is a change of input: only the new video runs.
    (external / "c").mkdir()
    (external / "c" / "value.txt").write_text("5")
    assert run(work, "--set", f"inputs.numbers={external}") == 0
    assert ran(capsys) == ["square[c]", "total"]


def test_a_waiting_stage_holds_its_downstream_and_the_run_succeeds(tmp_path, toy_registry, capsys):
    assert run(tmp_path, "--set", "total.wait=true") == 0
    out = capsys.readouterr().out
    assert "… total: waiting: annotate round_00 first" in out
    assert "waiting for you: total: annotate round_00 first" in out
    assert not (tmp_path / "total").exists()
    assert (tmp_path / "squares" / "v2" / "value.txt").read_text() == "9"
    # Once the person has acted (here: the param), the run picks up where it stopped.
    assert run(tmp_path) == 0
    assert ran(capsys) == ["total"]


def test_a_stage_sees_its_previous_output_until_the_new_one_replaces_it(tmp_path, toy_registry):
    assert run(tmp_path, "--set", "total.show_previous=true") == 0
    assert (tmp_path / "total" / "previous.txt").read_text() == "none"
    assert run(tmp_path, "--set", "total.show_previous=true", "--set", "total.scale=2") == 0
    assert (tmp_path / "total" / "previous.txt").read_text() == "14"
    assert (tmp_path / "total" / "total.txt").read_text() == "28"


def test_metrics_prints_the_headline_figures_first_and_the_rest_with_all(
    tmp_path, toy_registry, monkeypatch, capsys
):
    import tests.pipeline.toy_stages as toy

    assert run(tmp_path) == 0
    capsys.readouterr()
    assert main(["metrics", "--workdir", str(tmp_path)]) == 0  # no HEADLINE: every figure
    assert [line.split()[0] for line in capsys.readouterr().out.splitlines()] == [
        "square.v0",
        "square.v1",
        "square.v2",
        "total.sum",
    ]
    monkeypatch.setattr(toy, "HEADLINE", ("total.sum", "square.v[12]", "absent.*"), raising=False)
    assert main(["metrics", "--workdir", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines[:-1]] == ["total.sum", "square.v1", "square.v2"]
    assert lines[-1] == "(1 more figure: dlpose metrics --all shows them)"
    assert main(["metrics", "--all", "--workdir", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == [
        "square.v0",
        "square.v1",
        "square.v2",
        "total.sum",
    ]


def test_metrics_check_prints_each_bar_and_fails_on_a_failure_or_a_missing_figure(
    tmp_path, toy_registry, monkeypatch, capsys
):
    import tests.pipeline.toy_stages as toy

    assert run(tmp_path) == 0  # square.v0..v2 = 1, 4, 9; total.sum = 14
    monkeypatch.setattr(toy, "HEADLINE", (), raising=False)
    monkeypatch.setattr(toy, "CHECKS", ("total.sum >= 14", "square.v2 > square.v1"), raising=False)
    monkeypatch.setattr(toy, "GOALS", ("total.sum < 10",), raising=False)
    capsys.readouterr()

    def check_lines() -> list[str]:  # the lines after the (empty) headline table
        lines = capsys.readouterr().out.splitlines()
        return [line for line in lines if line.split()[0] in ("pass", "FAIL", "goal", "figure")]

    assert main(["metrics", "--check", "--workdir", str(tmp_path)]) == 0
    lines = check_lines()
    assert [line.split()[:2] for line in lines[:3]] == [
        ["pass", "total.sum"],
        ["pass", "square.v2"],
        ["goal", "total.sum"],
    ]
    assert "square.v2 = 9, square.v1 = 4" in lines[1]
    assert lines[2].endswith("total.sum = 14: not met (a goal: not checked)")
    assert lines[3] == "figure check: 2 of 2 passed; goals: 0 of 1 met"
    checks = ("total.sum == 14", "square.v0 > square.v1", "square.v7 > 0")
    monkeypatch.setattr(toy, "CHECKS", checks, raising=False)
    assert main(["metrics", "--check", "--workdir", str(tmp_path)]) == 1
    lines = check_lines()
    assert [line.split()[0] for line in lines[:3]] == ["pass", "FAIL", "FAIL"]
    assert lines[2].endswith("missing: square.v7")
    assert lines[4] == "figure check: 1 of 3 passed; goals: 0 of 1 met; FAILED: 2"
    monkeypatch.setattr(toy, "CHECKS", ("total.sum => 14",), raising=False)
    assert main(["metrics", "--check", "--workdir", str(tmp_path)]) == 2
    assert "figure check 'total.sum => 14': expected 'FIGURE OP BOUND'" in capsys.readouterr().err


def test_a_headline_that_is_not_a_tuple_of_strings_is_one_line(
    tmp_path, toy_registry, monkeypatch, capsys
):
    import tests.pipeline.toy_stages as toy

    monkeypatch.setattr(toy, "HEADLINE", "total.sum", raising=False)
    assert main(["metrics", "--workdir", str(tmp_path)]) == 2
    assert "tests.pipeline.toy_stages.HEADLINE must be a tuple" in capsys.readouterr().err


def test_local_workers_start_once_and_serve_every_per_video_stage_until_closed(tmp_path):
    square = next(stage for stage in STAGES if stage.name == "square")

    def jobs(batch: str) -> list[Job]:
        made = []
        for item in ("v0", "v1", "v2"):
            numbers = tmp_path / "numbers" / item
            numbers.mkdir(parents=True, exist_ok=True)
            (numbers / "value.txt").write_text("3")
            made.append(Job(stage=square, item=item, params=SquareParams(), settings={},
                            inputs={"numbers": numbers},
                            finals={"squares": tmp_path / batch / item}, key={}, device="cpu",
                            seed=0, threads=1, jobs=1, show_progress=False))  # fmt: skip
        return made

    def workers() -> set[int]:  # spawned workers (not multiprocessing's resource tracker)
        return {
            child.pid
            for child in psutil.Process().children()
            if child.is_running() and "spawn_main" in " ".join(child.cmdline())
        }

    before = workers()
    executor = LocalExecutor(2)
    try:
        first = executor.run(jobs("first"), report=lambda result: None)
        started = workers() - before
        second = executor.run(jobs("second"), report=lambda result: None)
        assert workers() - before == started and len(started) == 2  # the same two processes
    finally:
        executor.close()
    assert all(result.ok for result in first + second)
    assert (tmp_path / "second" / "v2" / "value.txt").read_text() == "9"
    assert not started & workers()  # closed: its workers are gone


def test_a_work_folder_runs_with_the_settings_it_was_made_with(tmp_path, toy_registry, capsys):
    work, mine, other = tmp_path / "work", tmp_path / "mine.yaml", tmp_path / "other.yaml"
    mine.write_text("total:\n  scale: 2.0\n")
    other.write_text("total:\n  scale: 3.0\n")
    assert run(work, "--config", str(mine)) == 0
    made = json.loads((work / ".dlpose" / "settings.json").read_text())
    assert made["preset"] is None and [c["path"] for c in made["configs"]] == [str(mine)]
    capsys.readouterr()
    # named no settings: the folder's own are used, so nothing is stale
    assert main(["status", "--workdir", str(work)]) == 0
    captured = capsys.readouterr()
    assert "stale" not in captured.out and "total              up to date" in captured.out
    assert f"made with --config {mine}" in captured.err
    # other settings: refused with both, and nothing runs
    assert run(work, "--config", str(other)) == 2
    err = capsys.readouterr().err
    assert f"{work} was made with --config {mine}; this command gives --config {other}" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert (work / "total" / "total.txt").read_text() == "28"  # 2 * (1 + 4 + 9)
    # --reconfigure takes them, and records them for the commands after it
    assert run(work, "--config", str(other), "--reconfigure") == 0
    assert (work / "total" / "total.txt").read_text() == "42"
    capsys.readouterr()
    assert run(work) == 0 and ran(capsys) == []


def test_a_config_file_changed_since_the_folder_was_made_is_named(tmp_path, toy_registry, capsys):
    work, mine = tmp_path / "work", tmp_path / "mine.yaml"
    mine.write_text("total:\n  scale: 2.0\n")
    assert run(work, "--config", str(mine)) == 0
    mine.write_text("total:\n  scale: 5.0\n")
    capsys.readouterr()
    assert run(work) == 2
    err = capsys.readouterr().err
    assert f"its config file {mine} changed since the folder was made with it" in err
    assert run(work, "--config", str(mine), "--reconfigure") == 0


@pytest.fixture
def small_disk(tmp_path):
    """A tmpfs of a given size (root's `mount`), resized by calling the fixture again."""
    folder = tmp_path / "small"
    folder.mkdir()
    mounted = []

    def size(kib: int) -> Path:
        options = f"{'remount,' if mounted else ''}size={kib}k"
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(folder)], capture_output=True
        )
        if done.returncode != 0:
            pytest.skip(f"no tmpfs to fill here: {done.stderr.decode().strip()}")
        mounted.append(kib)
        return folder

    yield size
    if mounted:
        subprocess.run(["umount", str(folder)], check=True)


@pytest.mark.parametrize(
    ("kib", "jobs"), [*((kib, 1) for kib in range(12, 68, 4)), *((kib, 2) for kib in (16, 24, 32))]
)
def test_a_full_disk_is_one_sentence_and_a_rerun_finishes_the_work(
    kib, jobs, small_disk, toy_registry, capsys, tmp_path
):
    # at each size the disk fills at another place: a stage's output, a manifest, metrics.json,
    # the engine's hash cache (which gave a traceback in the main process before); with two
    # jobs, in the worker processes writing the videos' outputs
    work = small_disk(kib) / "work"
    code = main(["run", "--workdir", str(work), "-q", "--jobs", str(jobs)])
    out, err = capsys.readouterr()
    assert code in (1, 2) and "Traceback" not in out + err
    if code == 1:  # a job's write: the job fails, named, and its partial output goes
        assert "failed: the disk is full" in out
    else:  # the engine's own write: one line, naming what it was writing
        assert len(err.strip().splitlines()) == 1
        assert err.startswith(f"dlpose: error: the disk is full (writing {work}")
    small_disk(2048)
    assert main(["run", "--workdir", str(work), "-q"]) == 0
    assert (work / "total" / "total.txt").read_text() == "14"  # what an uninterrupted run gives
    assert not [p for p in work.rglob("*") if p.name.startswith((".tmp", ".old"))]


def _summary(ctx) -> None:
    (ctx.out / "scale.txt").write_text(str(ctx.settings["total"].scale))


def test_a_stage_runs_with_the_settings_it_reads_and_reruns_when_they_change(
    tmp_path, toy_registry, monkeypatch, capsys
):
    """Stage.reads_settings: `summary` is not downstream of `total`, yet reads its settings
    (as score-real runs frames with segment's): it sees them, and a change in them reruns it,
    saying so."""
    import tests.pipeline.toy_stages as toy
    from pipeline.stage import Stage

    summary = Stage(
        "summary", _summary, inputs=("numbers",), outputs=("summary",), reads_settings=("total",)
    )
    monkeypatch.setattr(toy, "STAGES", [*toy.STAGES, summary])
    assert run(tmp_path) == 0
    assert (tmp_path / "summary" / "scale.txt").read_text() == "1.0"
    capsys.readouterr()
    assert run(tmp_path, "--set", "total.scale=2") == 0
    assert ran(capsys) == ["total", "summary"]
    assert (tmp_path / "summary" / "scale.txt").read_text() == "2.0"
    assert main(["status", "--workdir", str(tmp_path)]) == 0
    assert "settings it reads changed: total.scale" in capsys.readouterr().out
    wrong = Stage("wrong", _summary, inputs=("numbers",), outputs=("w",), reads_settings=("nope",))
    monkeypatch.setattr(toy, "STAGES", [*toy.STAGES, wrong])
    assert run(tmp_path) != 0
    assert "stage 'wrong' reads the settings of no stage: 'nope'" in capsys.readouterr().err


def _report(ctx) -> None:
    seen = "extra" in ctx.inputs
    (ctx.out / "seen.txt").write_text(str(seen))
    if seen:
        (ctx.out / "extra.txt").write_text((ctx.inputs["extra"] / "note.txt").read_text())


def test_an_optional_input_that_cannot_be_made_is_left_out_and_bound_later_counts(
    tmp_path, toy_registry, monkeypatch, capsys
):
    """Stage.optional: `report` runs without `extra`, which no stage makes (the real frames a
    lab has not bound); bound to a folder, it is read, and a change in it reruns the stage."""
    import tests.pipeline.toy_stages as toy
    from pipeline.stage import Stage

    report = Stage(
        "report", _report, inputs=("total", "extra"), outputs=("report",), optional=("extra",)
    )
    monkeypatch.setattr(toy, "STAGES", [*toy.STAGES, report])
    work = tmp_path / "w"
    assert run(work) == 0
    assert (work / "report" / "seen.txt").read_text() == "False"
    assert main(["dag", "--workdir", str(work)]) == 0
    assert "report: total, extra [absent] -> report" in capsys.readouterr().out
    extra = tmp_path / "extra"
    extra.mkdir()
    (extra / "note.txt").write_text("hello")
    assert run(work, "--set", f"inputs.extra={extra}") == 0
    assert ran(capsys) == ["report"]
    assert (work / "report" / "extra.txt").read_text() == "hello"
    (extra / "note.txt").write_text("changed")
    assert run(work, "--set", f"inputs.extra={extra}") == 0
    assert ran(capsys) == ["report"]
