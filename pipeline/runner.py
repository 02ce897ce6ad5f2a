"""The runner: decides what is stale, runs it, and promotes finished outputs atomically.

A stage (or one video of a per-video stage) is up to date when every output folder holds a
manifest whose key equals the current key (params, input content hashes, code hash, seed).
Outputs are written to temporary folders and renamed into place only after the stage returned
and its manifest was written, so an interrupted run, even by kill -9, leaves no folder that
looks done but is not. Per-video stages fan out over --jobs worker processes (LocalExecutor)
or over a Dask cluster (pipeline/dask_executor.py); each worker promotes its own video's
output, so a failing video loses nobody else's work.
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import logging
import multiprocessing
import os
import random
import shutil
import sys
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from pipeline import manifest
from pipeline.config import Config, to_plain
from pipeline.dag import Graph
from pipeline.device import capped_threads, resolve_device, set_torch_threads
from pipeline.errors import DlposeError, GraphError, Waiting
from pipeline.pools import end_now
from pipeline.stage import ITEMS_FILE, Context, Stage
from pipeline.workdir import Workdir, file_digests, promote, temp_for, write_json_atomic

log = logging.getLogger("dlpose")


@dataclass(frozen=True)
class Job:
    """One unit of work: a once-scoped stage, or one video of a per-video stage. Picklable."""

    stage: Stage
    item: str | None
    params: Any
    settings: dict[str, Any]  # the other sections the stage reads (Stage.reads_settings)
    inputs: dict[str, Path]
    finals: dict[str, Path]
    key: dict[str, Any]
    device: str
    seed: int
    threads: int
    jobs: int
    show_progress: bool
    progress_lines: bool = False  # progress as log lines even on a terminal (Context)
    #: (file, token): promote the outputs only while the file holds the token. A Dask run
    #: removes its file when it is cancelled, so tasks still running then discard their work.
    guard: tuple[str, str] | None = None
    #: whether the stage may see its previous outputs (ctx.previous): not when one of them
    #: changed since it was made, or a trainer would take a damaged checkpoint up again
    reuse: bool = True
    #: the driver's process id, for a job in one of its local worker processes: the outputs
    #: are promoted only while the driver lives (a driver killed by SIGKILL promotes nothing)
    driver: int | None = None

    @property
    def label(self) -> str:
        return f"{self.stage.name}[{self.item}]" if self.item else self.stage.name


@dataclass
class Result:
    label: str
    ok: bool
    seconds: float = 0.0
    waiting: bool = False  # the stage waits for a person (pipeline.errors.Waiting)
    error: str = ""
    trace: str = ""
    metrics: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    worker: str = ""  # where it ran, when not in this machine's processes (a Dask worker)


def item_seed(seed: int, stage: str, item: str | None) -> int:
    text = f"{seed}/{stage}/{item or ''}".encode()
    return int.from_bytes(hashlib.sha256(text).digest()[:4], "little")


def execute(job: Job) -> Result:
    """Run one job and promote its outputs. Runs in a worker process or in the main one."""
    started = time.time()
    temps = {name: temp_for(final) for name, final in job.finals.items()}
    try:
        for tmp in temps.values():
            tmp.mkdir(parents=True)
        derived = item_seed(job.seed, job.stage.name, job.item)
        random.seed(derived)
        if "torch" in sys.modules:
            torch = sys.modules["torch"]
            torch.manual_seed(derived)
            set_torch_threads(job.threads)
        ctx = Context(
            stage=job.stage.name,
            params=job.params,
            settings=dict(job.settings),
            inputs=dict(job.inputs),
            outputs=dict(temps),
            device=job.device,
            seed=job.seed,
            item=job.item,
            previous={
                name: final if job.reuse and manifest.read(final) is not None else None
                for name, final in job.finals.items()
            },
            jobs=job.jobs,
            show_progress=job.show_progress,
            progress_lines=job.progress_lines,
        )
        job.stage.run(ctx)
        seconds = time.time() - started
        record = {
            "stage": job.stage.name,
            "item": job.item,
            "key": job.key,
            "metrics": ctx.metrics,
            "warnings": ctx.warnings,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(started)),
            "seconds": round(seconds, 3),
            "device": job.device,
            "versions": manifest.versions(),
        }
        for tmp in temps.values():
            manifest.write(tmp, {**record, manifest.FILES: file_digests(tmp)})
        if job.guard is not None and not _guard_holds(*job.guard):
            raise DlposeError("cancelled: the run that submitted it has ended; output discarded")
        if job.driver is not None and os.getppid() != job.driver:
            raise DlposeError("cancelled: the run that started it has ended; output discarded")
        for name, tmp in temps.items():
            promote(tmp, job.finals[name])
        return Result(job.label, True, seconds, metrics=ctx.metrics, warnings=ctx.warnings)
    except Exception as exc:
        for tmp in temps.values():
            shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError) and exc.errno in DISK_FULL:
            return Result(job.label, False, time.time() - started, error=_disk_full(exc, job))
        expected = isinstance(exc, DlposeError)
        return Result(
            job.label,
            False,
            time.time() - started,
            error=str(exc) if expected else f"{type(exc).__name__}: {exc}",
            trace="" if expected else traceback.format_exc(),
            waiting=isinstance(exc, Waiting),
        )


#: A full disk (or quota): the job's partial output is removed and the message names where.
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


def _disk_full(exc: OSError, job: Job) -> str:
    where = ", ".join(str(final) for final in job.finals.values()) or "its output"
    file = f" (writing {exc.filename})" if exc.filename else ""
    return (
        f"the disk is full{file}: {where} was not written (its partial output is removed); "
        "free some space and run again"
    )


def _guard_holds(path: str, token: str) -> bool:
    try:
        return Path(path).read_text() == token
    except OSError:
        return False


class Executor(Protocol):
    """Where jobs run. `start` checks, before any work, that the plan can run there (and sets
    the runner's device); `run` returns one Result per job, in the jobs' order, and hands each
    to `report` as soon as it is there, never raising for a failing job; `close` ends it."""

    def start(self, runner: Runner, plan: list[str]) -> None: ...

    def run(self, jobs: list[Job], report: Callable[[Result], None]) -> list[Result]: ...

    def close(self) -> None: ...


class LocalExecutor:
    """This machine: in-process for one job, else a pool of `jobs` worker processes, started
    at the first per-video stage and kept until `close`: a spawned worker takes seconds to
    start (Python, torch, the stage's modules), once per run instead of once per stage. Each
    job sets its own seeds and threads (`execute`), so what a worker ran before is no input."""

    def __init__(self, jobs: int = 1):
        self.jobs = jobs
        self._pool: ProcessPoolExecutor | None = None

    def start(self, runner: Runner, plan: list[str]) -> None:
        runner.device = resolve_device(runner.config.run.device)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def _workers(self) -> ProcessPoolExecutor:
        if self._pool is None:
            # spawn, not fork: stages use torch and OpenMP, which do not survive a fork
            # reliably. Spawned workers start with no logging set up: give them the driver's,
            # so their progress lines and warnings reach the same stderr.
            level = logging.getLogger("dlpose").getEffectiveLevel()
            self._pool = ProcessPoolExecutor(
                max_workers=self.jobs,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_start,
                initargs=(level, os.getpid()),
            )
        return self._pool

    def _stop_workers(self) -> None:
        """End the workers now, their jobs unfinished (Ctrl-C, SIGTERM): shutdown() alone
        would wait for every running job to finish and promote its outputs."""
        if self._pool is None:
            return
        end_now(self._pool)
        self._pool = None

    def run(self, jobs: list[Job], report: Callable[[Result], None]) -> list[Result]:
        if self.jobs == 1 or len(jobs) == 1:
            results = []
            for job in jobs:
                results.append(execute(job))
                report(results[-1])
            return results
        pool = self._workers()
        results = []
        here = os.getpid()
        futures = {pool.submit(execute, dataclasses.replace(job, driver=here)): job for job in jobs}
        try:
            for future in as_completed(futures):
                try:
                    results.append(future.result())
                except BrokenProcessPool:
                    results.append(Result(futures[future].label, False, error=_DIED))
                except Exception as exc:  # pickling, say
                    results.append(Result(futures[future].label, False, error=repr(exc)))
                report(results[-1])
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM (pipeline.cli): nothing more promotes
            self._stop_workers()
            raise
        if any(isinstance(f.exception(), BrokenProcessPool) for f in futures):
            self.close()  # a dead worker breaks the pool: the next stage starts a new one
        order = {job.label: i for i, job in enumerate(jobs)}
        return sorted(results, key=lambda r: order[r.label])


_DIED = "its worker process died (killed, or out of memory); nothing of it was kept: run again"


def _worker_start(level: int, driver: int) -> None:
    """A local worker's setup: the driver's logging, and an end when the driver ends."""
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    threading.Thread(target=_end_with, args=(driver,), daemon=True).start()


def _end_with(driver: int) -> None:
    """Exit this worker once the driver is gone (killed with SIGKILL, say: nothing could tell
    its workers). Its running job's temporary output stays, never taken as done, and the next
    run removes it (Workdir.remove_leftovers)."""
    while os.getppid() == driver:
        time.sleep(0.2)
    os._exit(1)


@dataclass
class State:
    status: str  # "up to date", "stale", "never run", "waits", "unavailable"
    reason: str = ""
    damaged: bool = False  # an output changed since it was made: not to be reused


def duration(seconds: float) -> str:
    """A duration for people: '40 s', '3 min', '1 h 10 min'."""
    if seconds < 90:
        return f"{max(1, round(seconds))} s"
    minutes = round(seconds / 60)
    return f"{minutes} min" if minutes < 60 else f"{minutes // 60} h {minutes % 60} min"


class Runner:
    def __init__(
        self,
        graph: Graph,
        config: Config,
        workdir: Workdir,
        device: str = "cpu",
        jobs: int = 1,
        show_progress: bool = True,
        echo: Callable[[str], None] = print,
        executor: Executor | None = None,
    ):
        self.graph = graph
        self.config = config
        self.workdir = workdir
        self.device = device
        self.jobs = jobs
        self.show_progress = show_progress
        self.echo = echo
        self.executor = executor or LocalExecutor(jobs)
        self._code: dict[str, str] = {}
        #: after run(): stage -> why it waits for a person; it and the stages downstream of it
        #: (self.held) did not run, and that is not a failure
        self.waiting: dict[str, str] = {}
        self.held: set[str] = set()
        #: after run(): the jobs that ran and finished ("segment[larva_00]", "windows", ...),
        #: and those found up to date (their outputs reused)
        self.ran: list[str] = []
        self.reused: list[str] = []
        #: after run(): stage -> the seconds its finished jobs ran, summed over its items (two
        #: at once with --jobs 2: a per-video stage's sum can exceed its wall time)
        self.stage_seconds: dict[str, float] = {}
        #: stage -> the seconds one of its jobs is expected to take in each of the stage's
        #: runs in turn, shown on the job's running line: a command of several passes (`dlpose
        #: demo`, from its reference run) shares one dict between its passes' runners; a run of
        #: a stage that did its work uses up the first time left, the last one stays (round 0's
        #: keypoint training is three times a later round's); empty: nothing shown
        self.expected_s: dict[str, list[float]] = {}

    # -- where artifacts are -----------------------------------------------------------
    def artifact(self, name: str) -> Path:
        return self.workdir.artifact(name, self.config.inputs)

    def is_per_video(self, artifact: str) -> bool:
        maker = self.graph.producers.get(artifact)
        return (
            maker is not None
            and artifact not in self.graph.bound
            and self.graph.stages[maker].scope == "per_video"
        )

    def items(self, stage: Stage) -> list[str] | None:
        """The videos a per-video stage runs over: its first input's items; None if not made."""
        root = self.artifact(stage.inputs[0])
        listing = root / ITEMS_FILE
        if listing.is_file():
            try:
                items = json.loads(listing.read_text())
            except ValueError:
                raise DlposeError(f"{listing}: not a valid list of items") from None
            return [str(i) for i in items]
        if not root.is_dir() or self.is_per_video(stage.inputs[0]):
            return None
        return sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))

    def view(self, artifact: str, item: str | None) -> Path:
        """What a job reads of an artifact: the video's subfolder when it has one."""
        root = self.artifact(artifact)
        if item is not None and (root / item).is_dir():
            return root / item
        return root

    def finals(self, stage: Stage, item: str | None) -> dict[str, Path]:
        return {
            name: self.artifact(name) / item if item is not None else self.artifact(name)
            for name in stage.outputs
        }

    def settings(self, stage: Stage) -> dict[str, Any]:
        """The params of the other stages' sections `stage` reads (Stage.reads_settings)."""
        return {section: self.config.sections[section] for section in stage.reads_settings}

    # -- keys and states ---------------------------------------------------------------
    def code(self, stage: Stage) -> str:
        if stage.name not in self._code:
            self._code[stage.name] = manifest.code_hash(stage)
        return self._code[stage.name]

    def key(self, stage: Stage, item: str | None) -> dict[str, Any] | None:
        """The current key, or None when an input is missing."""
        params = self.config.sections[stage.config_section]
        inputs = {}
        for artifact in self.graph.inputs_of(stage.name):
            path = self.view(artifact, item)
            if self.is_per_video(artifact) and item is not None and path == self.artifact(artifact):
                return None  # the per-video input has not been made for this video
            if artifact in stage.key_files:
                digest = self.workdir.files_hash(path, stage.key_files[artifact](path))
            else:
                digest = self.workdir.content_hash(path)
            if digest is None:
                return None
            inputs[artifact] = digest
        key = {"params": to_plain(dataclasses.asdict(params))}
        if stage.reads_settings:  # only then: the keys of every other stage stay as they were
            key["settings"] = {
                section: to_plain(dataclasses.asdict(settings))
                for section, settings in self.settings(stage).items()
            }
        return {
            **key,
            "inputs": inputs,
            "code": self.code(stage),
            "seed": self.config.run.seed,
        }

    def state_of(self, stage: Stage, item: str | None) -> tuple[State, dict | None]:
        key = self.key(stage, item)
        if key is None:
            return State("waits", "inputs not made yet"), None
        finals = self.finals(stage, item)
        stored = {name: manifest.read(path) for name, path in finals.items()}
        if any(m is None for m in stored.values()):
            return State("never run"), key
        for m in stored.values():
            if m.get("key") != key:
                return State("stale", "; ".join(manifest.diff_keys(m.get("key", {}), key))), key
        for name, m in stored.items():
            # an output changed since it was made (a truncated frame, a checkpoint cut short,
            # a file deleted): made again, as DVC does with a modified output. A folder made
            # before manifests recorded their files is not checked.
            recorded = m.get(manifest.FILES)
            changed = recorded is not None and self.workdir.changed_file(finals[name], recorded)
            if changed:
                why = f"its output changed since it was made: {changed}"
                return State("stale", why, damaged=True), key
        return State("up to date"), key

    def stage_states(self, stage: Stage) -> dict[str | None, tuple[State, dict | None]]:
        if stage.scope == "once":
            return {None: self.state_of(stage, None)}
        items = self.items(stage)
        if items is None:
            return {}
        return {item: self.state_of(stage, item) for item in items}

    def status(self) -> list[tuple[str, State]]:
        """One line per declared stage, in order."""
        rows: list[tuple[str, State]] = []
        not_current: set[str] = set()
        for name, stage in self.graph.stages.items():
            if name in self.graph.unavailable:
                rows.append((name, State("unavailable", self.graph.unavailable[name])))
                not_current.add(name)
                continue
            behind = [u for u in self.graph.upstream(name) if u in not_current]
            if behind:
                rows.append((name, State("waits", "after " + ", ".join(behind))))
                not_current.add(name)
                continue
            states = self.stage_states(stage)
            if not states:
                rows.append((name, State("waits", f"no videos listed in {stage.inputs[0]} yet")))
                not_current.add(name)
                continue
            rows.append((name, summarize(states)))
            if rows[-1][1].status != "up to date":
                not_current.add(name)
        return rows

    # -- running -----------------------------------------------------------------------
    def plan(self, targets: list[str], until: str | None) -> list[str]:
        self.graph.check_names([*targets, *([until] if until else [])])
        for name in [*targets, *([until] if until else [])]:
            if name in self.graph.unavailable:
                raise GraphError(f"stage {name} cannot run: {self.graph.unavailable[name]}")
        if until:
            order = self.graph.active
            return order[: order.index(until) + 1]
        if targets:
            return self.graph.closure(targets)
        return self.graph.active

    def run(self, plan: list[str], force: set[str]) -> bool:
        """Run the plan in order; returns True when no stage failed (stages that wait for a
        person, and what depends on them, are listed in self.waiting instead)."""
        failed: set[str] = set()
        for name in plan:
            stage = self.graph.stages[name]
            broken = [u for u in self.graph.upstream(name) if u in failed]
            if broken:
                self.echo(f"- {name}: skipped, upstream {', '.join(broken)} failed")
                failed.add(name)
                continue
            behind = [u for u in self.graph.upstream(name) if u in self.waiting or u in self.held]
            if behind:
                self.echo(f"- {name}: waits for {', '.join(behind)}")
                self.held.add(name)
                continue
            outcome = self._run_stage(stage, force=name in force)
            if outcome == "failed":
                failed.add(name)
        self.collect_metrics()
        return not failed

    def _run_stage(self, stage: Stage, force: bool) -> str:
        """Bring one stage up to date: "done", "failed" or "waiting"."""
        states = self.stage_states(stage)
        if stage.scope == "per_video" and not states:
            self.echo(f"x {stage.name}: no videos to run over ({stage.inputs[0]} lists none)")
            return "failed"
        todo = []
        for item, (state, key) in states.items():
            if key is None:
                self.echo(f"x {stage.name}: input missing for {item or 'the stage'}")
                return "failed"
            if state.status != "up to date" or force:
                todo.append(self._job(stage, item, key, reuse=not state.damaged))
            else:
                self.reused.append(f"{stage.name}[{item}]" if item else stage.name)
        if not todo:
            self.echo(f"= {stage.name}: up to date" + _count(states))
            return "done"
        why = {item: s.reason or s.status for item, (s, _) in states.items()}
        times = self.expected_s.get(stage.name) or [None]
        expected = times[0]
        for job in todo:
            reason = "forced" if force else why[job.item]
            reason += f"; expected about {duration(expected)}" if expected else ""
            self.echo(f"> {job.label}: running ({reason})")
        results = self._execute_all(todo)
        if len(times) > 1 and any(r.ok for r in results):
            times.pop(0)  # this run's time is used; a job that waits for a person did not run
        self.ran.extend(r.label for r in results if r.ok)
        done_s = sum(r.seconds for r in results if r.ok)
        self.stage_seconds[stage.name] = self.stage_seconds.get(stage.name, 0.0) + done_s
        bad = [r.label for r in results if not r.ok and not r.waiting]
        if bad:
            self.echo(f"x {stage.name}: {len(bad)} of {len(states)} failed: {', '.join(bad)}")
            return "failed"
        waiting = [r for r in results if r.waiting]
        if waiting:
            self.waiting[stage.name] = waiting[0].error
            return "waiting"
        if stage.scope == "per_video":
            self._finish_per_video(stage, list(states))
        return "done"

    def _job(self, stage: Stage, item: str | None, key: dict, reuse: bool = True) -> Job:
        # Parallel videos share the cores; a once-scoped stage gets them all.
        parallel = self.jobs if item is not None else 1
        threads = capped_threads((os.cpu_count() or 1) // parallel)
        return Job(
            stage=stage,
            item=item,
            params=self.config.sections[stage.config_section],
            settings=self.settings(stage),
            inputs={a: self.view(a, item) for a in self.graph.inputs_of(stage.name)},
            finals=self.finals(stage, item),
            key=key,
            device=self.device,
            seed=self.config.run.seed,
            threads=threads,
            jobs=self.jobs if item is None else 1,
            show_progress=self.show_progress,
            reuse=reuse,
        )

    def _execute_all(self, jobs: list[Job]) -> list[Result]:
        for job in jobs:
            for final in job.finals.values():
                final.parent.mkdir(parents=True, exist_ok=True)
        return self.executor.run(jobs, self._report)

    def _report(self, result: Result) -> None:
        """One line per finished job, as it finishes (its warnings were logged as they
        happened, and are in the manifest)."""
        where = f" on {result.worker}" if result.worker else ""
        if result.ok:
            self.echo(f"+ {result.label}: done in {result.seconds:.1f} s{where}")
        elif result.waiting:
            self.echo(f"… {result.label}: waiting: {result.error}")
        else:
            if result.trace:
                self.echo(result.trace.rstrip())
            self.echo(f"x {result.label}: failed{where}: {result.error}")

    def _finish_per_video(self, stage: Stage, items: list[str]) -> None:
        """List the videos in each output and drop folders of videos no longer listed."""
        for name in stage.outputs:
            root = self.artifact(name)
            root.mkdir(parents=True, exist_ok=True)
            write_json_atomic(root / ITEMS_FILE, items)
            for path in root.iterdir():
                if path.is_dir() and not path.name.startswith(".") and path.name not in items:
                    shutil.rmtree(path)

    # -- figures -----------------------------------------------------------------------
    def collect_metrics(self) -> dict[str, float]:
        """Gather every stage's recorded figures, and the run-level ones a command recorded
        (Workdir.record_figures: `demo.wall_s`), into <workdir>/metrics.json (flat)."""
        metrics: dict[str, float] = self.workdir.run_figures()
        for name, stage in self.graph.stages.items():
            if name in self.graph.unavailable:
                continue
            root = self.artifact(stage.outputs[0])
            folders = (
                [root]
                if stage.scope == "once"
                else sorted(p for p in root.glob("*") if p.is_dir() and not p.name.startswith("."))
            )
            for folder in folders:
                record = manifest.read(folder)
                if record:
                    metrics.update(record.get("metrics", {}))
        if metrics or self.workdir.metrics_file.exists():
            write_json_atomic(self.workdir.metrics_file, dict(sorted(metrics.items())))
        return metrics


def summarize(states: dict[str | None, tuple[State, dict | None]]) -> State:
    if list(states) == [None]:
        return states[None][0]
    by_status: dict[str, list[str]] = {}
    for item, (state, _) in states.items():
        by_status.setdefault(state.status, []).append(item)
    if list(by_status) == ["up to date"]:
        return State("up to date", f"{len(states)} videos")
    parts = []
    for status in ("stale", "never run", "waits"):
        names = by_status.get(status, [])
        if names:
            detail = [f"{i} ({states[i][0].reason})" if states[i][0].reason else i for i in names]
            parts.append(f"{status}: " + ", ".join(detail))
    worst = next(s for s in ("stale", "never run", "waits") if s in by_status)
    return State(worst, "; ".join(parts) + f" (of {len(states)} videos)")


def _count(states: dict) -> str:
    return f" ({len(states)} videos)" if list(states) != [None] else ""
