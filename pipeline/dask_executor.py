"""The Dask executor: the same DAG on a dask.distributed cluster (`--executor dask`).

Each job (a once-scoped stage, or one video of a per-video stage) becomes one Dask task. The
runner still walks the stages in order and decides what is stale, so cache keys, manifests and
atomic promotion are the local executor's: the task runs `runner.execute` on a worker, which
writes into a `.tmp-*` folder beside the final one and renames it into place. That needs the
work folder on a file system every worker mounts at the same path, which start() checks,
before any work, together with everything else a cluster can get wrong:

- the scheduler answers, and has a worker, within `run.scheduler_timeout_s`;
- every worker has the driver's dlpose: the same distribution version, and the same code for
  the engine and for every stage of the plan (a worker running other code would write outputs
  under a key that claims this code);
- every worker reads back a token the driver wrote into `<workdir>/.dlpose/dask-run`, and sees
  the bound input folders (`inputs:`);
- a GPU stage (`Stage.gpu`) on a CUDA device finds a worker offering the resource `GPU`, which
  its task then asks for (`dask worker --resources GPU=1`).

Workers' log records (progress lines, figures, warnings) are forwarded to the driver, and the
driver prints one line per finished item with the worker it ran on. Ctrl-C removes the token
file (a task still running anywhere then discards its output instead of promoting it), cancels
the queued tasks and restarts, through their nannies, the workers that were running ours.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib.metadata
import logging
import os
import secrets
from collections.abc import Callable, Iterable
from pathlib import Path

from pipeline import manifest
from pipeline.device import capped_threads, resolve_device
from pipeline.errors import DlposeError
from pipeline.runner import Job, Result, Runner, execute
from pipeline.stage import Stage

log = logging.getLogger("dlpose")

#: The environment variable that names the scheduler when neither --scheduler nor
#: run.scheduler does (a cluster job script sets it).
SCHEDULER_ENV = "DLPOSE_DASK_SCHEDULER"
#: The distribution every worker must have, at the driver's version.
DISTRIBUTION = "dlpose"
#: The Dask worker resource a GPU stage asks for on a CUDA device.
GPU = "GPU"
#: Dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536 (against memory
#: fragmentation); with it glibc maps and unmaps every frame-sized array, and the image stages
#: ran 2-3 times slower (a cv2 blur + resize loop: 0.11 s -> 0.27 s here). dlpose's clusters
#: unset it; on other clusters set this variable in the workers' environment (the README's
#: SLURM example does).
TRIM_SETTING = "DASK_DISTRIBUTED__NANNY__PRE_SPAWN_ENVIRON__MALLOC_TRIM_THRESHOLD_=None"


class DaskExecutor:
    def __init__(self, address: str, timeout_s: float = 30.0):
        self.address = address
        self.timeout_s = timeout_s
        self.client = None
        self.token = secrets.token_hex(16)
        self.token_file: Path | None = None
        self.gpu = False  # whether GPU stages ask for the GPU resource
        self.threads: dict[str, tuple[int, int]] = {}  # worker -> (cpus, cpus per task)
        self._submitted = 0
        self.code: dict[str, str] = {}  # the driver's fingerprint() of the plan

    # -- before any work ---------------------------------------------------------------
    def start(self, runner: Runner, plan: list[str]) -> None:
        from dask.distributed import Client
        from distributed.comm import parse_address
        from distributed.comm.addressing import parse_host_port

        try:
            parse_host_port(parse_address(self.address)[1])
        except ValueError as exc:
            raise DlposeError(
                f"scheduler address {self.address!r} is not SCHEME://HOST:PORT "
                f"(tcp://10.1.2.3:8786, say): {exc}"
            ) from None
        try:
            self.client = Client(self.address, timeout=self.timeout_s, set_as_default=False)
        except Exception as exc:  # OSError, TimeoutError
            raise DlposeError(
                f"the Dask scheduler {self.address} does not answer within "
                f"{self.timeout_s:g} s ({_first_line(exc)}); start one with "
                "`dlpose cluster local --workers 2`"
            ) from None
        try:
            self.client.wait_for_workers(1, timeout=self.timeout_s)
        except TimeoutError:
            raise DlposeError(
                f"the Dask scheduler {self.address} has no worker (waited "
                f"{self.timeout_s:g} s; raise run.scheduler_timeout_s for a queued cluster)"
            ) from None
        stages = [runner.graph.stages[name] for name in plan]
        self._check_versions()
        self.token_file = runner.workdir.engine_dir / "dask-run"
        self.token_file.write_text(self.token)
        inputs = {name: str(path) for name, path in runner.config.inputs.items()}
        reports = self._run_on_workers(_worker_report, stages, str(self.token_file), inputs)
        here = self.code = fingerprint(stages)
        for worker, report in reports.items():
            if isinstance(report, BaseException):
                raise DlposeError(
                    f"worker {worker} cannot load this run's stages ({_first_line(report)}): "
                    "install this checkout of dlpose on every worker"
                )
            if report["token"] != self.token:
                why = report["token_error"] or "it holds another token: another folder"
                raise DlposeError(
                    f"worker {worker} cannot see the work folder {runner.workdir.root} "
                    f"(reading {self.token_file}: {why}): put the work folder on a file "
                    "system every worker mounts at the same path"
                )
            if report["missing_inputs"]:
                name = report["missing_inputs"][0]
                raise DlposeError(
                    f"worker {worker} cannot see inputs.{name} ({inputs[name]}): bound input "
                    "folders must be on a file system every worker mounts at the same path"
                )
            changed = sorted(k for k in here if report["code"].get(k) != here[k])
            if changed:
                raise DlposeError(
                    f"worker {worker} runs other code than this driver for "
                    f"{', '.join(changed)}: install this checkout of dlpose on every worker"
                )
        # The device is resolved on each worker (execute_task): this driver may have no GPU.
        runner.device = runner.config.run.device
        self._check_gpu(runner.device, stages)
        self._plan_threads(reports)
        trimmed = [w for w, report in reports.items() if report["malloc_trim"]]
        if trimmed:
            log.warning(
                "%d Dask worker(s) run with MALLOC_TRIM_THRESHOLD_ set (Dask's default), which "
                "slows the image stages 2-3x; start them with %s",
                len(trimmed),
                TRIM_SETTING,
            )
        self.client.forward_logging("dlpose", level=logging.getLogger("dlpose").getEffectiveLevel())

    def _run_on_workers(self, fn: Callable, *args) -> dict[str, object]:
        return self.client.run(fn, *args, on_error="return")

    def _check_versions(self) -> None:
        mine = installed_version()
        versions = self._run_on_workers(importlib.metadata.version, DISTRIBUTION)
        wanted = f"{DISTRIBUTION} {mine}" if mine else DISTRIBUTION
        for worker, version in versions.items():
            if isinstance(version, BaseException):
                raise DlposeError(
                    f"worker {worker} lacks the package {DISTRIBUTION} "
                    f"({type(version).__name__}): install {wanted} on every worker"
                )
            if mine is not None and version != mine:
                raise DlposeError(
                    f"worker {worker} has {DISTRIBUTION} {version}, this driver {mine}: "
                    "install the same dlpose on every worker"
                )

    def _check_gpu(self, device: str, stages: list[Stage]) -> None:
        info = self.client.scheduler_info(n_workers=-1)["workers"]
        offered = any(w.get("resources", {}).get(GPU, 0) >= 1 for w in info.values())
        needs = [s.name for s in stages if s.gpu]
        if needs and device.startswith("cuda") and not offered:
            raise DlposeError(
                f"stage {needs[0]} needs a GPU (device {device}) but no worker of the Dask "
                f"cluster at {self.address} offers the resource {GPU} (start GPU workers with "
                f"`--resources {GPU}=1`, or use --device cpu)"
            )
        # auto: GPU stages go to GPU workers where the cluster has some, else run on CPUs
        self.gpu = offered and device != "cpu"

    def _plan_threads(self, reports: dict[str, dict]) -> None:
        """Each task's torch threads: a once-scoped stage runs alone and gets its worker's
        CPUs; items share their host's CPUs between the host's worker threads, as the local
        executor shares the machine's between its processes."""
        info = self.client.scheduler_info(n_workers=-1)["workers"]
        per_host: dict[str, int] = {}
        for address, worker in info.items():
            host = worker.get("host", address)
            per_host[host] = per_host.get(host, 0) + int(worker.get("nthreads", 1))
        for address, report in reports.items():
            worker = info.get(address, {})
            sharing = per_host.get(worker.get("host", address), 1)
            cpus = int(report["cpus"])
            self.threads[address] = (cpus, max(1, cpus // sharing))

    # -- running -----------------------------------------------------------------------
    def run(self, jobs: list[Job], report: Callable[[Result], None]) -> list[Result]:
        from dask.distributed import as_completed

        level = logging.getLogger("dlpose").getEffectiveLevel()
        futures = {}
        for job in jobs:
            self._submitted += 1
            job = dataclasses.replace(
                job, progress_lines=True, guard=(str(self.token_file), self.token)
            )
            future = self.client.submit(
                execute_task,
                job,
                {k: v for k, v in self.code.items() if k in ("engine", job.stage.name)},
                self.threads,
                level,
                key=f"dlpose-{job.label}-{self.token[:8]}-{self._submitted}",
                pure=False,
                resources={GPU: 1} if self.gpu and job.stage.gpu else None,
            )
            futures[future] = job
        results = []
        try:
            for future in as_completed(futures, loop=self.client.loop):
                try:
                    result = future.result()
                except Exception as exc:  # the task never returned: a worker died, say
                    result = Result(futures[future].label, False, error=_first_line(exc))
                results.append(result)
                report(result)
        except KeyboardInterrupt:
            self._cancel(list(futures))
            raise
        order = {job.label: i for i, job in enumerate(jobs)}
        return sorted(results, key=lambda r: order[r.label])

    def _cancel(self, futures: list) -> None:
        if self.token_file is not None:
            self.token_file.unlink(missing_ok=True)  # first: nothing promotes from now on
        keys = {f.key for f in futures}
        busy = [w for w, running in self.client.processing().items() if keys & set(running)]
        self.client.cancel(futures, force=True)
        if busy:
            log.warning("interrupted: restarting the workers running this run's tasks: %s",
                        ", ".join(busy))  # fmt: skip
            self.client.restart_workers(busy, timeout=self.timeout_s, raise_for_error=False)

    def close(self) -> None:
        if self.token_file is not None:
            self.token_file.unlink(missing_ok=True)
        if self.client is not None:
            with contextlib.suppress(Exception):  # start() failed before forwarding began
                self.client.unforward_logging("dlpose")
            self.client.close()
            self.client = None


# -- on the workers ---------------------------------------------------------------------
def execute_task(
    job: Job, code: dict[str, str], threads: dict[str, tuple[int, int]], level: int
) -> Result:
    """One job on a worker: check it may run here, resolve the device here, share the CPUs,
    run, say where. The checks repeat start()'s for workers that joined the cluster later (a
    batch cluster grows as its jobs leave the queue)."""
    from dask.distributed import get_worker

    worker = get_worker().address
    logging.getLogger("dlpose").setLevel(level)
    try:
        if _stage_code(job.stage) != code:
            raise DlposeError(
                f"worker {worker} runs other code than the driver for {job.stage.name}"
            )
        token_file, token = job.guard
        if _read(token_file)[0] != token:
            raise DlposeError(
                f"worker {worker} cannot read this run's token {token_file} (the run was "
                "cancelled, or the work folder is not on a file system this worker shares)"
            )
        device = resolve_device(job.device)
    except DlposeError as exc:
        return Result(job.label, False, error=str(exc), worker=worker)
    cpus, per_item = threads.get(worker) or (_cpus(), 1)
    # jobs=1: worker processes are daemons, which may not start processes of their own
    # the worker's own DLPOSE_TORCH_THREADS caps them, as the local executor's does there
    threads = capped_threads(cpus if job.item is None else per_item)
    job = dataclasses.replace(job, device=device, threads=threads, jobs=1)
    result = execute(job)
    result.worker = worker
    return result


_CODE: dict[str, dict[str, str]] = {}  # stage name -> fingerprint, once per worker process


def _stage_code(stage: Stage) -> dict[str, str]:
    if stage.name not in _CODE:
        _CODE[stage.name] = fingerprint([stage])
    return _CODE[stage.name]


def _read(path: str) -> tuple[str | None, str]:
    """(the file's text, "") or (None, why it cannot be read)."""
    try:
        return Path(path).read_text(), ""
    except OSError as exc:
        return None, exc.strerror or str(exc)


def _worker_report(stages: list[Stage], token_file: str, inputs: dict[str, str]) -> dict:
    token, token_error = _read(token_file)
    return {
        "token": token,
        "token_error": token_error,
        "missing_inputs": [name for name, path in inputs.items() if not os.path.exists(path)],
        "code": fingerprint(stages),
        "cpus": _cpus(),
        "malloc_trim": "MALLOC_TRIM_THRESHOLD_" in os.environ,
    }


def installed_version() -> str | None:
    """This process's dlpose version; None when run from source without an install (the code
    check still compares)."""
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        return None


def fingerprint(stages: Iterable[Stage]) -> dict[str, str]:
    """The code a run depends on: the engine's source and each stage's code hash."""
    digest = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return {"engine": digest.hexdigest()[:16], **{s.name: manifest.code_hash(s) for s in stages}}


def _cpus() -> int:
    """The CPUs this process may use (a batch job's allocation, not the whole node's)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


# -- dlpose cluster local ---------------------------------------------------------------
def new_local_cluster(workers: int, threads: int = 1, **options):
    """A LocalCluster of `workers` processes under nannies, without Dask's malloc trimming."""
    import dask
    from dask.distributed import LocalCluster

    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        return LocalCluster(
            n_workers=workers,
            threads_per_worker=threads,
            processes=True,
            dashboard_address=None,
            **options,
        )


def local_cluster(
    workers: int, threads: int, host: str, port: int, resources: dict[str, float]
) -> int:
    """Start a LocalCluster, print its address, and keep it until Ctrl-C (or SIGTERM, as a
    batch system's time limit sends: pipeline.cli raises it as a KeyboardInterrupt)."""
    import time

    cluster = new_local_cluster(
        workers, threads, host=host, scheduler_port=port, resources=resources or None
    )
    address = cluster.scheduler_address
    print(f"Dask scheduler at {address} ({workers} workers x {threads} threads)", flush=True)
    print(f"use it with: dlpose run --executor dask --scheduler {address}", flush=True)
    print("(Ctrl-C stops the cluster)", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        cluster.close()
    return 0
