"""The Dask executor on a LocalCluster of 2 worker processes: the local executor's guarantees,
and the checks a cluster needs (scheduler, package and code, shared folder, GPU resource)."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import pipeline.dask_executor
from pipeline.cli import main
from pipeline.dask_executor import SCHEDULER_ENV, new_local_cluster
from tests.pipeline.test_runner import ROOT, ran, tree


def dask_run(workdir: Path, scheduler: str, *args: str) -> int:
    argv = ["run", "--workdir", str(workdir), "--executor", "dask", "--scheduler", scheduler]
    return main([*argv, *args])


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if line.startswith("dlpose: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_the_same_outputs_as_the_local_executor_with_one_line_per_item_and_its_worker(
    tmp_path, toy_registry, dask_scheduler, capsys
):
    assert main(["run", "--workdir", str(tmp_path / "local"), "-q", "--jobs", "2"]) == 0
    capsys.readouterr()
    assert dask_run(tmp_path / "dask", dask_scheduler) == 0
    assert tree(tmp_path / "local") == tree(tmp_path / "dask")
    out, err = capsys.readouterr()
    assert "MALLOC_TRIM_THRESHOLD_" not in err  # dlpose's own clusters do not trim
    done = [line for line in out.splitlines() if line.startswith("+ ")]
    assert [line.split(":")[0] for line in done if not line.startswith("+ square")] == [
        "+ make-items",
        "+ total",
    ]
    assert sorted(line.split(":")[0] for line in done if line.startswith("+ square")) == [
        "+ square[v0]",
        "+ square[v1]",
        "+ square[v2]",
    ]
    assert all(" on tcp://127.0.0.1:" in line for line in done)
    # the workers' log records (progress lines, figures) reach the driver's log
    deadline = time.time() + 10
    while "total.sum = 14" not in err and time.time() < deadline:
        time.sleep(0.1)
        err += capsys.readouterr().err
    for item in ("v0", "v1", "v2"):
        assert f"INFO dlpose: square[{item}] steps: 4/4 (100%)" in err
    assert "INFO dlpose: total.sum = 14" in err
    # up to date on either executor: the keys and manifests are the same
    assert main(["run", "--workdir", str(tmp_path / "dask")]) == 0
    assert ran(capsys) == []
    assert dask_run(tmp_path / "local", dask_scheduler, "--set", "total.scale=2") == 0
    assert ran(capsys) == ["total"]


def test_a_failing_video_is_named_and_the_others_are_kept(
    tmp_path, toy_registry, dask_scheduler, capsys
):
    word = ("--set", "make-items.word=v1")
    assert main(["run", "--workdir", str(tmp_path), "make-items", "-q", *word]) == 0
    value = tmp_path / "numbers" / "v1" / "value.txt"
    assert dask_run(tmp_path, dask_scheduler, *word) == 1
    out = capsys.readouterr().out
    assert f": {value}: expected a number, got 'two'" in out
    assert "x square[v1]: failed on tcp://127.0.0.1:" in out and "Traceback" not in out
    assert (tmp_path / "squares" / "v0" / "value.txt").read_text() == "1"
    assert (tmp_path / "squares" / "v2" / "value.txt").read_text() == "9"
    assert not (tmp_path / "squares" / "v1").exists()
    assert dask_run(tmp_path, dask_scheduler) == 0
    assert ran(capsys) == ["make-items", "square[v1]", "total"]


def test_a_worker_killed_mid_task_leaves_no_output_taken_as_done(
    tmp_path, toy_registry, dask_scheduler, capsys
):
    marker = tmp_path / "marker"
    killed = []

    def kill_the_first_worker_that_starts():
        deadline = time.time() + 60
        while time.time() < deadline:
            parts = marker.read_text().split() if marker.exists() else []
            if len(parts) == 2:
                killed.append(parts[0])
                os.kill(int(parts[1]), signal.SIGKILL)  # its nanny starts a new one
                return
            time.sleep(0.02)

    killer = threading.Thread(target=kill_the_first_worker_that_starts)
    killer.start()
    work = tmp_path / "work"
    sets = ["--set", "square.sleep_s=1.5", "--set", f"square.marker={marker}"]
    code = dask_run(work, dask_scheduler, *sets)
    killer.join()
    out = capsys.readouterr().out
    assert killed, "no task started"
    # The scheduler ran the killed video again on a live worker; the killed attempt left only
    # a temporary folder, which nothing took as done.
    assert code == 0, out
    assert list((work / "squares").glob(f".tmp-{killed[0]}-*"))
    assert main(["run", "--workdir", str(tmp_path / "clean"), "-q", *sets]) == 0
    assert tree(work) == tree(tmp_path / "clean")
    capsys.readouterr()
    # The rerun removes the leftover and finds everything up to date.
    assert dask_run(work, dask_scheduler, *sets) == 0
    assert ran(capsys) == []
    assert not list(work.rglob(".tmp-*"))


@pytest.fixture
def own_scheduler():
    """A cluster of its own (2 workers) for a test that restarts workers: on a loaded machine
    a nanny took minutes to bring a restarted worker back, and the session's cluster, one
    worker short, then failed the tests after it."""
    cluster = new_local_cluster(2)
    yield cluster.scheduler_address
    cluster.close()


@pytest.mark.parametrize(
    ("sig", "code", "line"),
    [
        (signal.SIGINT, 130, "dlpose: interrupted; what was finished is kept"),
        (signal.SIGTERM, 128 + signal.SIGTERM, "dlpose: stopped by SIGTERM; what was finished"),
    ],
)
def test_ctrl_c_and_sigterm_cancel_the_submitted_tasks(tmp_path, own_scheduler, sig, code, line):
    from dask.distributed import Client

    marker, work = tmp_path / "marker", tmp_path / "work"
    env = {**os.environ, "DLPOSE_REGISTRY": "tests.pipeline.toy_stages", "PYTHONPATH": str(ROOT)}
    # The driver as a person's terminal starts it, Ctrl-C raising KeyboardInterrupt, even when
    # this suite itself runs in the background (`make test &`), which starts every child with
    # SIGINT ignored, a disposition Python then keeps.
    foreground = (
        "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "from pipeline.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    cmd = [sys.executable, "-c", foreground, "run", "--workdir", str(work)]
    cmd += ["--executor", "dask", "--scheduler", own_scheduler]
    driver = subprocess.Popen(
        [*cmd, "--set", "square.sleep_s=8", "--set", f"square.marker={marker}"],
        env=env,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.time() + 60
    while not marker.exists():
        assert driver.poll() is None and time.time() < deadline, "no task started"
        time.sleep(0.05)
    driver.send_signal(sig)
    out, _ = driver.communicate(timeout=60)
    assert driver.returncode == code, out
    assert line in out and "Traceback" not in out
    with Client(own_scheduler, set_as_default=False) as client:
        # nothing of the run computes any more (restarted workers may still be on their way
        # back: this cluster is the test's own)
        assert all(not running for running in client.processing().values())
    time.sleep(1)
    # Nothing of the cancelled run was promoted, then or later.
    assert not [p for p in (work / "squares").iterdir() if not p.name.startswith(".")]
    subprocess.run(cmd, env=env, cwd=ROOT, check=True, capture_output=True)
    assert (work / "total" / "total.txt").read_text() == "14"


def test_the_scheduler_comes_from_the_environment_or_the_config(
    tmp_path, toy_registry, dask_scheduler, monkeypatch, capsys
):
    monkeypatch.setenv(SCHEDULER_ENV, dask_scheduler)
    assert main(["run", "--workdir", str(tmp_path / "env"), "--executor", "dask"]) == 0
    assert " on tcp://" in capsys.readouterr().out
    monkeypatch.delenv(SCHEDULER_ENV)
    config = tmp_path / "cluster.yaml"
    config.write_text(f"run:\n  executor: dask\n  scheduler: {dask_scheduler}\n")
    assert main(["run", "--workdir", str(tmp_path / "cfg"), "--config", str(config)]) == 0
    assert " on tcp://" in capsys.readouterr().out
    assert main(["run", "--workdir", str(tmp_path / "cfg2"), "--executor", "local"]) == 0
    assert " on tcp://" not in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--executor", "dask"], "--executor dask needs the scheduler's address: --scheduler"),
        (["--scheduler", "tcp://127.0.0.1:8786"], "--scheduler ADDRESS needs --executor dask"),
        (
            ["--executor", "dask", "--scheduler", "tcp://127.0.0.1"],
            "scheduler address 'tcp://127.0.0.1' is not SCHEME://HOST:PORT",
        ),
        (["--set", "run.executor=slurm"], "run.executor = 'slurm' (from --set): expected one of"),
    ],
)
def test_bad_executor_settings_are_one_line(
    tmp_path, toy_registry, monkeypatch, capsys, argv, message
):
    monkeypatch.delenv(SCHEDULER_ENV, raising=False)
    assert main(["run", "--workdir", str(tmp_path), *argv]) == 2
    assert message in one_error_line(capsys)
    assert not (tmp_path / "numbers").exists()


def test_a_scheduler_that_does_not_answer_is_one_line_within_the_timeout(
    tmp_path, toy_registry, capsys
):
    import socket

    with socket.socket() as sock:  # a port nothing listens on
        sock.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{sock.getsockname()[1]}"
    started = time.time()
    assert dask_run(tmp_path, address, "--set", "run.scheduler_timeout_s=1") == 2
    assert time.time() - started < 15
    line = one_error_line(capsys)
    assert f"the Dask scheduler {address} does not answer within 1 s" in line
    assert not (tmp_path / "numbers").exists()


def test_workers_without_the_package_or_with_other_code_are_refused_before_work(
    tmp_path, toy_registry, dask_scheduler, monkeypatch, capsys
):
    # A distribution no worker has: what a worker without dlpose reports.
    monkeypatch.setattr(pipeline.dask_executor, "DISTRIBUTION", "dlpose-not-installed")
    assert dask_run(tmp_path, dask_scheduler) == 2
    line = one_error_line(capsys)
    assert "lacks the package dlpose-not-installed (PackageNotFoundError)" in line
    monkeypatch.undo()
    monkeypatch.setenv("DLPOSE_REGISTRY", "tests.pipeline.toy_stages")
    # A driver with another version, then with other code, than its workers.
    monkeypatch.setattr(pipeline.dask_executor, "installed_version", lambda: "0.0.1")
    assert dask_run(tmp_path, dask_scheduler) == 2
    assert "has dlpose 0.1.0, this driver 0.0.1" in one_error_line(capsys)
    monkeypatch.setattr(pipeline.dask_executor, "installed_version", lambda: "0.1.0")
    real = pipeline.dask_executor.fingerprint
    monkeypatch.setattr(
        pipeline.dask_executor, "fingerprint", lambda stages: {**real(stages), "square": "edited"}
    )
    assert dask_run(tmp_path, dask_scheduler) == 2
    assert "runs other code than this driver for square: install" in one_error_line(capsys)
    assert not (tmp_path / "numbers").exists()


def gpu_total(monkeypatch):
    """Declare the toy `total` a GPU stage."""
    import tests.pipeline.toy_stages as toy

    stages = [dataclasses.replace(s, gpu=True) if s.name == "total" else s for s in toy.STAGES]
    monkeypatch.setattr(toy, "STAGES", stages)


def test_a_gpu_stage_on_a_cluster_without_a_gpu_worker_names_the_resource(
    tmp_path, toy_registry, dask_scheduler, monkeypatch, capsys
):
    gpu_total(monkeypatch)
    assert dask_run(tmp_path, dask_scheduler, "--device", "cuda") == 2
    line = one_error_line(capsys)
    assert "stage total needs a GPU (device cuda) but no worker of the Dask cluster" in line
    assert "offers the resource GPU" in line and "--resources GPU=1" in line
    assert not (tmp_path / "numbers").exists()
    # auto (or cpu): the cluster has no GPU, so the stage runs on a CPU worker
    assert dask_run(tmp_path, dask_scheduler, "-q") == 0


def start_worker(scheduler: str, *args: str, prefix: tuple[str, ...] = ()) -> subprocess.Popen:
    cmd = [*prefix, sys.executable, "-m", "distributed.cli.dask_worker", scheduler]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [*cmd, "--nthreads", "1", "--no-dashboard", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


@pytest.fixture
def bare_scheduler():
    """A scheduler with no worker yet, for workers the test starts itself."""
    from dask.distributed import Client

    cluster = new_local_cluster(0)
    workers: list[subprocess.Popen] = []
    client = Client(cluster, set_as_default=False)
    yield cluster.scheduler_address, workers, client
    client.close()
    for worker in workers:
        worker.terminate()
        worker.wait(30)
    cluster.close()


def test_a_gpu_stage_goes_to_the_worker_offering_the_resource(
    tmp_path, toy_registry, bare_scheduler, monkeypatch, capsys
):
    address, workers, client = bare_scheduler
    workers.append(start_worker(address))
    workers.append(start_worker(address, "--resources", "GPU=1"))
    client.wait_for_workers(2, timeout=60)
    info = client.scheduler_info(n_workers=-1)["workers"]
    (gpu,) = [a for a, w in info.items() if w["resources"].get("GPU")]
    gpu_total(monkeypatch)
    # auto with a GPU worker present: the stage asks for the resource (the worker, with no
    # CUDA here, then resolves auto to cpu)
    assert dask_run(tmp_path, address) == 0
    out, err = capsys.readouterr()
    # (plain `dask worker`s: the driver says what slows them down)
    assert "2 Dask worker(s) run with MALLOC_TRIM_THRESHOLD_ set" in err
    assert "+ total: done in " in out
    assert next(line for line in out.splitlines() if line.startswith("+ total")).endswith(gpu)


def test_folders_the_workers_cannot_see_are_one_line_before_any_work(
    tmp_path, toy_registry, bare_scheduler, capsys
):
    # The worker runs in its own mount namespace, where an empty file system covers `hidden`:
    # what a worker on a machine without the driver's file system sees there.
    hidden = tmp_path / "hidden"
    hidden.mkdir()
    unshare = ("unshare", "-m", "--propagation", "private", "sh", "-c")
    hide = f'mount -t tmpfs none {hidden} && exec "$@"'
    if subprocess.run([*unshare, hide, "sh", "true"], check=False).returncode != 0:
        pytest.skip("this machine does not allow a private mount namespace (unshare -m)")
    address, workers, client = bare_scheduler
    workers.append(start_worker(address, prefix=(*unshare, hide, "sh")))
    client.wait_for_workers(1, timeout=60)
    work = hidden / "work"
    assert dask_run(work, address) == 2
    line = one_error_line(capsys)
    reading = f"reading {work}/.dlpose/dask-run: No such file or directory"
    assert f"cannot see the work folder {work} ({reading})" in line
    assert "every worker mounts at the same path" in line
    assert not (work / "numbers").exists()
    # a bound input folder the workers cannot see, with a work folder they can
    lab = hidden / "lab_numbers"
    (lab / "a").mkdir(parents=True)
    (lab / "a" / "value.txt").write_text("3")
    assert dask_run(tmp_path / "work", address, "--set", f"inputs.numbers={lab}") == 2
    assert f"cannot see inputs.numbers ({lab}): bound input folders" in one_error_line(capsys)
    assert not (tmp_path / "work" / "squares").exists()


def test_dlpose_cluster_local_prints_its_address_and_stops_on_sigterm(tmp_path):
    from dask.distributed import Client

    cmd = [
        sys.executable,
        "-m",
        "pipeline.cli",
        "cluster",
        "local",
        "--workers",
        "2",
        "--port",
        "0",
    ]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    try:
        first = proc.stdout.readline()
        assert first.startswith("Dask scheduler at tcp://127.0.0.1:"), first
        address = first.split()[3]
        assert (
            proc.stdout.readline().strip()
            == f"use it with: dlpose run --executor dask --scheduler {address}"
        )
        with Client(address, set_as_default=False, timeout=30) as client:
            client.wait_for_workers(2, timeout=60)
            assert len(client.scheduler_info(n_workers=-1)["workers"]) == 2
    finally:
        proc.send_signal(signal.SIGTERM)  # as a batch system ends a job; Ctrl-C does the same
        assert proc.wait(60) == 0


def test_each_task_repeats_the_checks_for_workers_that_joined_later(
    tmp_path, toy_registry, dask_scheduler
):
    """A batch cluster grows after the run started: every task checks its worker's code and
    that it sees the work folder (here the driver's view changes after start() instead)."""
    from pipeline import dag, registry
    from pipeline.config import load_config
    from pipeline.dask_executor import DaskExecutor
    from pipeline.runner import Runner
    from pipeline.workdir import Workdir

    reg = registry.load()
    config = load_config(reg.param_types())
    executor = DaskExecutor(dask_scheduler)
    runner = Runner(dag.build_graph(reg.stages), config, Workdir(tmp_path), executor=executor,
                    echo=lambda text: None)  # fmt: skip
    plan = runner.plan([], None)
    runner.workdir.open()
    try:
        executor.start(runner, plan)
        assert runner.run(["make-items"], set())
        square = runner.graph.stages["square"]
        job = runner._job(square, "v0", runner.key(square, "v0"))
        right = dict(executor.code)
        executor.code["square"] = "edited"
        (result,) = executor.run([job], lambda result: None)
        assert not result.ok
        assert result.error == f"worker {result.worker} runs other code than the driver for square"
        executor.code = right
        executor.token_file.unlink()
        (result,) = executor.run([job], lambda result: None)
        assert not result.ok and "cannot read this run's token" in result.error
        assert not (tmp_path / "squares" / "v0").exists()
    finally:
        executor.close()
        runner.workdir.close()
