"""`dlpose demo`: the whole demo in one command, its wall time recorded as a figure.

What `make demo` runs: the refinement rounds with the simulated annotator (`dlpose refine
--annotator simulated`), then the rest of the DAG (`dlpose run`), then the headline figures
(`dlpose metrics`), in one process, so that the invocation's wall time is one number.

`demo.wall_s` is the wall time of a run that built everything (it reused no output made before
it started: a fresh work folder), with `demo.jobs_run`, the jobs (a stage, or one video of a
per-video stage) it ran. A run that reused some outputs (a rerun after an interruption or after
a change) does not take the demo's time: it records `demo.partial_wall_s`, its own
`demo.jobs_run` and `demo.jobs_reused`, and `demo.wall_s` stays that of the last full run (it
says so). An invocation that finds every stage up to date records nothing. Without --preset
and --config it runs the demo preset.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from pipeline import cli, registry
from pipeline.command import Command
from pipeline.errors import DlposeError
from pipeline.workdir import iter_files
from stages.refinement.refine import refine_rounds


def _configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--jobs", type=cli.positive_int, default=1, metavar="N", help="worker processes (1)"
    )
    cli.add_common_arguments(parser)


#: What the demo's work folder holds when it is done: 1.2 GB measured on 2026-12-22 (the
#: simulated videos 0.68 GB, frames, crops, models), with a margin for the temporary outputs a
#: stage writes beside the ones it replaces.
DEMO_DISK_BYTES = 1.5e9


def check_free_disk(workdir: Path) -> None:
    """Refuse, before any work, a demo whose work folder's disk lacks the room it will need
    (less what the folder already holds: a resumed demo needs only the rest)."""
    holds = sum(f.stat().st_size for f in iter_files(workdir)) if workdir.is_dir() else 0
    need = max(0.0, DEMO_DISK_BYTES - holds)
    existing = next(p for p in (workdir, *workdir.absolute().parents) if p.exists())
    free = shutil.disk_usage(existing).free
    if free < need:
        raise DlposeError(
            f"the demo needs about {need / 1e9:.1f} GB free for {workdir} (a finished demo "
            f"holds 1.2 GB), and its disk has {free / 1e9:.2f} GB: free some space or give "
            "another --workdir"
        )


def _demo(args: argparse.Namespace) -> int:
    started = time.monotonic()
    if not args.preset and not args.config:
        args.preset = "demo"
    check_free_disk(Path(args.workdir))
    args.annotator = "simulated"
    code, ran, reused = refine_rounds(args)
    if code:
        return code
    reg = registry.load()
    ok, runner = cli.run_pipeline(args, reg, [], jobs=args.jobs)
    if not ok:
        return 1
    ran += runner.ran
    reused += runner.reused
    if runner.waiting:
        print("demo: stopped before the end: a stage waits (above)")
        return 1
    wall_s = time.monotonic() - started
    # a job found up to date after this invocation ran it (an earlier pass) is its own work
    made_before = sorted(set(reused) - set(ran))
    if not ran:
        print(f"demo: every stage was up to date ({wall_s:.1f} s); the figures are as they were")
    elif not made_before:
        runner.workdir.record_figures(
            {"demo.wall_s": wall_s, "demo.jobs_run": len(ran)},
            drop=("demo.partial_wall_s", "demo.jobs_reused"),  # of a partial run before it
        )
        print(f"demo: {len(ran)} jobs in {wall_s:.0f} s (demo.wall_s)")
    else:
        runner.workdir.record_figures(
            {
                "demo.partial_wall_s": wall_s,
                "demo.jobs_run": len(ran),
                "demo.jobs_reused": len(made_before),
            }
        )
        full = runner.workdir.run_figures().get("demo.wall_s")
        last = f"{full:.0f} s, the last full run's" if full is not None else "no full run yet"
        print(
            f"demo: {len(ran)} jobs in {wall_s:.0f} s, {len(made_before)} reused "
            f"(demo.partial_wall_s; demo.wall_s is the time of a run from an empty work folder: "
            f"{last})"
        )
    if ran:
        runner.collect_metrics()
    cli.print_metrics(runner.workdir, reg)
    report = runner.artifact("report") / "index.html"
    if report.is_file():
        print(f"report: {report}")
    return 0


COMMAND = Command(
    name="demo",
    help="the whole demo: refinement rounds (simulated annotator), the rest, the figures",
    configure=_configure,
    run=_demo,
)
