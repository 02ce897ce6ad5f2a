"""The `dlpose` command: run, status, dag, config show, bench, plus the stages' own commands."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import yaml

from pipeline import bench, checks, dag, registry
from pipeline.config import Config, load_config
from pipeline.dask_executor import GPU, SCHEDULER_ENV, DaskExecutor, local_cluster
from pipeline.errors import ConfigError, DlposeError
from pipeline.runner import DISK_FULL, LocalExecutor, Runner
from pipeline.workdir import Workdir, holding

log = logging.getLogger("dlpose")


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one line naming the problem (exit 2)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _common() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    add_common_arguments(common)
    return common


def add_common_arguments(common: argparse.ArgumentParser) -> None:
    """The options every command that reads the config takes (--workdir, --preset, ...); stage
    modules' commands that run stages add them too (see run_pipeline)."""
    common.add_argument("--workdir", type=Path, default=Path("work"), help="work folder (work/)")
    common.add_argument("--preset", help="config preset shipped with the stages (demo, paper)")
    common.add_argument(
        "--config",
        type=Path,
        action="append",
        default=[],
        metavar="FILE",
        help="YAML config file with a section per stage (repeatable)",
    )
    common.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        dest="sets",
        help="override one config value (repeatable)",
    )
    common.add_argument(
        "--reconfigure",
        action="store_true",
        help="make this command's --preset and --config the work folder's settings from now on",
    )
    common.add_argument("--device", help="auto | cpu | cuda | cuda:N (default: run.device)")
    common.add_argument("--seed", type=int, help="global seed (default: run.seed)")
    common.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    common.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def build_parser(reg: registry.Registry) -> argparse.ArgumentParser:
    parser = _Parser(prog="dlpose", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    common = _common()

    run = sub.add_parser("run", parents=[common], help="run stages that are not up to date")
    run.add_argument("stages", nargs="*", metavar="STAGE", help="stages to run (with upstream)")
    run.add_argument("--until", metavar="STAGE", help="run the pipeline up to this stage")
    run.add_argument("--force", action="store_true", help="rerun even if up to date")
    run.add_argument(
        "--jobs",
        type=positive_int,
        default=1,
        metavar="N",
        help="worker processes for per-video stages (local executor)",
    )
    run.add_argument(
        "--executor",
        choices=("local", "dask"),
        help="where jobs run: this machine's processes, or a Dask cluster (default: run.executor)",
    )
    run.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help=f"the Dask scheduler, tcp://HOST:PORT (default: ${SCHEDULER_ENV}, run.scheduler)",
    )
    cluster = sub.add_parser("cluster", help="start a Dask cluster for --executor dask")
    cluster_sub = cluster.add_subparsers(
        dest="cluster_command", required=True, parser_class=_Parser
    )
    local = cluster_sub.add_parser("local", help="a LocalCluster on this machine, until Ctrl-C")
    local.add_argument(
        "--workers", type=positive_int, default=2, metavar="N", help="worker processes (2)"
    )
    local.add_argument(
        "--threads-per-worker",
        type=positive_int,
        default=1,
        metavar="N",
        help="tasks each worker runs at once (1)",
    )
    local.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1)")
    local.add_argument("--port", type=int, default=8786, help="scheduler port (8786; 0: any)")
    local.add_argument(
        "--resources",
        action="append",
        default=[],
        metavar="NAME=N",
        help=f"a resource each worker offers, e.g. {GPU}=1 on a GPU machine (repeatable)",
    )
    local.set_defaults(handler=_cluster_local)

    sub.add_parser("status", parents=[common], help="which stages are up to date, and why not")
    dag_cmd = sub.add_parser("dag", parents=[common], help="print the stage graph")
    dag_cmd.add_argument("--dot", type=Path, metavar="FILE", help="also write it as Graphviz DOT")
    config = sub.add_parser("config", help="inspect the config")
    config_sub = config.add_subparsers(dest="config_command", required=True, parser_class=_Parser)
    config_sub.add_parser("show", parents=[common], help="print the resolved config as YAML")
    bench_cmd = sub.add_parser("bench", parents=[common], help="run the benchmarks")
    bench_cmd.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="WORD",
        help="run only the benchmarks of modules named with WORD",
    )
    metrics = sub.add_parser(
        "metrics", parents=[common], help="print the headline figures in metrics.json"
    )
    metrics.add_argument("--all", action="store_true", help="every figure, per-video ones too")
    metrics.add_argument(
        "--check",
        action="store_true",
        help="hold the figures to the issues' bars (pass/FAIL each); exit 1 on a failure",
    )

    for command in reg.commands:
        extra = sub.add_parser(command.name, help=command.help)
        command.configure(extra)
        extra.set_defaults(handler=command.run)
    return parser


def _cluster_local(args) -> int:
    resources = {}
    for text in args.resources:
        name, _, amount = text.partition("=")
        try:
            resources[name] = float(amount)
        except ValueError:
            raise DlposeError(f"--resources {text!r}: expected NAME=N, e.g. {GPU}=1") from None
    return local_cluster(args.workers, args.threads_per_worker, args.host, args.port, resources)


def _executor(args, config: Config, jobs: int) -> LocalExecutor | DaskExecutor:
    """--executor / run.executor; commands other than `dlpose run` have no --executor."""
    kind = getattr(args, "executor", None) or config.run.executor
    scheduler = getattr(args, "scheduler", None)
    if kind == "local":
        if scheduler:
            raise ConfigError("--scheduler ADDRESS needs --executor dask")
        cores = os.cpu_count() or 1
        if jobs > cores:  # more processes than cores only share them, each slower
            log.warning("--jobs %d is more than this machine's %d cores: %d", jobs, cores, cores)
            jobs = cores
        return LocalExecutor(jobs)
    address = scheduler or os.environ.get(SCHEDULER_ENV) or config.run.scheduler
    if not address:
        raise ConfigError(
            f"--executor dask needs the scheduler's address: --scheduler ADDRESS, "
            f"${SCHEDULER_ENV} or run.scheduler (`dlpose cluster local` starts one)"
        )
    return DaskExecutor(address, config.run.scheduler_timeout_s)


def _file_sha256(path: Path) -> str:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as exc:
        raise ConfigError(f"--config {path}: {exc.strerror or exc}") from None


def _settings_of(preset: str | None, configs: list[Path]) -> dict:
    """What a work folder records of the settings it was made with: the preset's name and each
    config file's absolute path and content hash (--set values are per command, and the DAG
    reruns what they change)."""
    files = [{"path": str(Path(c).resolve()), "sha256": _file_sha256(Path(c))} for c in configs]
    return {"preset": preset, "configs": files}


def _described(settings: dict) -> str:
    parts = [f"--preset {settings['preset']}"] if settings["preset"] else []
    parts += [f"--config {c['path']}" for c in settings["configs"]]
    return " ".join(parts) or "the defaults (no preset, no config file)"


def folder_settings(args) -> tuple[str | None, list[Path]]:
    """The preset and config files a command on a work folder runs with: the folder's own, as
    recorded by its first run (.dlpose/settings.json), when the command names none; the
    command's where they are the folder's, or with --reconfigure. A command that names other
    settings is refused with both: its outputs would be replaced by others made from settings
    no one chose for that folder."""
    given = (args.preset, [Path(c) for c in args.config])
    workdir = getattr(args, "workdir", None)
    made = Workdir(workdir).settings() if workdir is not None else None
    if made is None or getattr(args, "reconfigure", False):
        return given
    if not args.preset and not args.config:
        for config in made["configs"]:
            if _file_sha256(Path(config["path"])) != config["sha256"]:
                raise ConfigError(
                    f"{workdir}: its config file {config['path']} changed since the folder was "
                    f"made with it: name it (--config) with --reconfigure to take the new content"
                )
        if made["preset"] or made["configs"]:
            log.info("%s: made with %s", workdir, _described(made))
        return made["preset"], [Path(c["path"]) for c in made["configs"]]
    if _settings_of(*given) != made:
        raise ConfigError(
            f"{workdir} was made with {_described(made)}; this command gives "
            f"{_described(_settings_of(*given))}: give the folder's settings (or none: its own "
            "are used), or add --reconfigure to make these the folder's"
        )
    return given


def resolve_config(args, reg: registry.Registry) -> Config:
    """The config of the command line (on the work folder's own settings, folder_settings);
    source artifacts (folders people fill) that the config does not bind elsewhere are bound
    to their place in the work folder."""
    preset_name, configs = folder_settings(args)
    preset = reg.preset(preset_name) if preset_name else None
    sets = list(args.sets)
    if args.device:
        sets.append(f"run.device={args.device}")
    if args.seed is not None:
        sets.append(f"run.seed={args.seed}")
    config = load_config(reg.param_types(), preset, tuple(configs), tuple(sets))
    workdir = getattr(args, "workdir", Path("work"))
    sources = {name: workdir / name for name in reg.sources if name not in config.inputs}
    return dataclasses.replace(config, inputs={**sources, **config.inputs})


def _setup_logging(args) -> None:
    level = logging.DEBUG if getattr(args, "verbose", False) else logging.INFO
    if getattr(args, "quiet", False):
        level = logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", force=True)


def dispatch(args, reg: registry.Registry) -> int:
    if getattr(args, "handler", None):
        return int(args.handler(args) or 0)
    config = resolve_config(args, reg)
    if args.command == "config":
        sys.stdout.write(yaml.safe_dump(config.as_dict(), sort_keys=False))
        return 0
    graph = dag.build_graph(reg.stages, bound=config.inputs)
    if args.command == "dag":
        print(dag.to_text(graph))
        if args.dot:
            args.dot.write_text(dag.to_dot(graph))
            print(f"wrote {args.dot}")
        return 0
    workdir = Workdir(args.workdir)
    if args.command == "bench":
        results = bench.run_benchmarks(reg.benchmarks, tuple(args.only))
        out = bench.write(results, args.workdir / "bench", merge=bool(args.only))
        print(bench.table(results))
        print(f"wrote {out}")
        return 0
    if args.command == "metrics":
        figures = print_metrics(workdir, reg, args.all)
        if not args.check:
            return 0
        if not reg.checks:
            raise DlposeError(f"{reg.module.__name__} sets no CHECKS: nothing to check")
        lines, passed = checks.report(reg.checks, reg.goals, figures)
        print("\n".join(lines))
        return 0 if passed else 1
    if args.command == "status":
        if not args.workdir.exists():
            print(f"(work folder {args.workdir} does not exist yet: nothing has run)")
        runner = Runner(graph, config, workdir)
        for name, state in runner.status():
            reason = f": {state.reason}" if state.reason else ""
            print(f"{name:<18} {state.status}{reason}")
        return 0
    ok, _ = run_pipeline(args, reg, args.stages, args.until, args.force, args.jobs)
    return 0 if ok else 1


def print_metrics(workdir: Workdir, reg: registry.Registry, show_all: bool = False) -> dict:
    """Print the headline figures of metrics.json (every figure with show_all); returns all."""
    if not workdir.metrics_file.is_file():
        raise DlposeError(f"{workdir.metrics_file} does not exist yet: run the pipeline first")
    figures = json.loads(workdir.metrics_file.read_text())
    shown = figures if show_all else reg.headline_figures(figures)
    print(bench.table(shown) if shown else "(none of the headline figures exists yet)")
    if len(shown) < len(figures):
        more = len(figures) - len(shown)
        print(f"({more} more figure{'s' * (more != 1)}: dlpose metrics --all shows them)")
    return figures


@contextlib.contextmanager
def shared_workers(args, reg: registry.Registry, jobs: int) -> Iterator[LocalExecutor | None]:
    """One local executor for a command's several runs (the passes of `dlpose refine` and
    `dlpose demo`), closed after the last: its worker processes start once, not once a pass (a
    spawned worker imports torch and the stages, 5-8 s of a 2-core CPU each). Jobs set their own
    seeds and threads, so what a worker ran in an earlier pass is no input. None on a Dask
    cluster, whose workers outlive the runs anyway: each run connects its own client."""
    executor = _executor(args, resolve_config(args, reg), jobs)
    if not isinstance(executor, LocalExecutor):
        yield None
        return
    try:
        yield executor
    finally:
        executor.close()


def run_pipeline(
    args,
    reg: registry.Registry,
    targets: list[str],
    until: str | None = None,
    force: bool = False,
    jobs: int = 1,
    workers: LocalExecutor | None = None,
) -> tuple[bool, Runner]:
    """Run `targets` (and what they need; all stages when empty) as `dlpose run` does, with the
    config of the common options in `args`. Returns (no stage failed, the runner). `workers`:
    a caller's executor (shared_workers), left open for its next run; else one of this run's."""
    config = resolve_config(args, reg)
    executor = workers or _executor(args, config, jobs)
    workdir = Workdir(args.workdir)
    if isinstance(executor, DaskExecutor):  # workers' current folders are not this one
        workdir = Workdir(args.workdir.absolute())
        inputs = {name: path.absolute() for name, path in config.inputs.items()}
        config = dataclasses.replace(config, inputs=inputs)
    graph = dag.build_graph(reg.stages, bound=config.inputs)
    if isinstance(executor, LocalExecutor):
        jobs = executor.jobs  # clamped to the cores
    runner = Runner(
        graph, config, workdir, jobs=jobs, show_progress=not args.quiet, executor=executor
    )
    runner.expected_s = getattr(args, "expected_s", None) or {}  # a command's estimates
    plan = runner.plan(targets, until)
    skipped = [n for n in graph.unavailable if n not in plan]
    workdir.open()
    if workdir.settings() is None or args.reconfigure:
        workdir.record_settings(_settings_of(*folder_settings(args)))
    sources = contextlib.ExitStack()
    try:
        for name in reg.sources:  # a source folder nobody has filled yet is an empty one
            sources.enter_context(holding(config.inputs[name], f"the run of {workdir.root}"))
        for leftover in workdir.remove_leftovers():
            log.info("removed the partial output of an interrupted run: %s", leftover)
        executor.start(runner, plan)  # checks the cluster (if any) and sets the device
        # --force reruns the named stages, or the whole plan when none is named.
        forced = (set(targets) or set(plan)) if force else set()
        ok = runner.run(plan, forced)
    finally:
        if workers is None:
            executor.close()
        workdir.close()
        sources.close()
    for name, why in runner.waiting.items():
        print(f"waiting for you: {name}: {why}")
    if skipped and not targets and not until:
        print(
            "not run (unavailable): " + "; ".join(f"{n} ({graph.unavailable[n]})" for n in skipped)
        )
    if runner.workdir.metrics_file.exists():
        print(f"figures: {runner.workdir.metrics_file}")
    return ok, runner


def main(argv: list[str] | None = None) -> int:
    # OpenMP's wait policy is left to the library (libgomp: spin a little, then sleep). The
    # engine never gives a machine more torch threads than cores (a once-scoped stage gets them
    # all, parallel videos one each), and there its default is the fast one: a passive wait
    # makes two-thread training no faster than one thread (`make bench`:
    # threads.passive_slowdown). Where another busy process shares the cores, two threads lose
    # to one whatever the policy: DLPOSE_TORCH_THREADS=1 there (pipeline/device.py).
    # SIGTERM ends a run as Ctrl-C does (signal handlers belong to the main thread only)
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _stopped) if main_thread else None
    try:
        reg = registry.load()
        parser = build_parser(reg)
        args = parser.parse_args(argv)
        _setup_logging(args)
        return dispatch(args, reg)
    except DlposeError as exc:
        print(f"dlpose: error: {exc}", file=sys.stderr)
        return 2
    except Stopped:
        print(f"dlpose: stopped by SIGTERM; {_KEPT}", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print(f"dlpose: interrupted; {_KEPT}", file=sys.stderr)
        return 130
    except OSError as exc:
        if exc.errno not in DISK_FULL:
            raise
        where = f" (writing {exc.filename})" if exc.filename else ""
        print(
            f"dlpose: error: the disk is full{where}: free some space and run again; what was "
            "finished is kept and the run resumes from there",
            file=sys.stderr,
        )
        return 2
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


_KEPT = "what was finished is kept: run the same command again to resume"


class Stopped(KeyboardInterrupt):
    """SIGTERM (a batch system's time limit, `kill`): ends a run the way Ctrl-C does, its
    running jobs cancelled and nothing partial kept."""


def _stopped(signum, frame):
    raise Stopped


if __name__ == "__main__":
    sys.exit(main())
