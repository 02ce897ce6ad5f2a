"""`dlpose demo`: the whole demo in one command, its wall time recorded as a figure.

What `make demo` runs: the refinement rounds with the simulated annotator (`dlpose refine
--annotator simulated`), then the rest of the DAG (`dlpose run`), then the headline figures
(`dlpose metrics`), in one process, so that the invocation's wall time is one number:
`demo.wall_s`, with `demo.jobs_run`, the jobs (a stage, or one video of a per-video stage) it
ran. A fresh work folder runs them all; a rerun after an interruption runs what was left, and
its figures say so. An invocation that finds every stage up to date records nothing: the
figures stay those of the run that did the work. Without --preset and --config it runs the
demo preset.
"""

from __future__ import annotations

import argparse
import time

from pipeline.command import Command


def _configure(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import _positive_int, add_common_arguments

    parser.add_argument(
        "--jobs", type=_positive_int, default=1, metavar="N", help="worker processes (1)"
    )
    add_common_arguments(parser)


def _demo(args: argparse.Namespace) -> int:
    from pipeline import registry
    from pipeline.cli import print_metrics, run_pipeline
    from stages.refine import refine_rounds

    started = time.monotonic()
    if not args.preset and not args.config:
        args.preset = "demo"
    args.annotator = "simulated"
    code, ran = refine_rounds(args)
    if code:
        return code
    reg = registry.load()
    ok, runner = run_pipeline(args, reg, [], jobs=args.jobs)
    if not ok:
        return 1
    ran += runner.ran
    if runner.waiting:
        print("demo: stopped before the end: a stage waits (above)")
        return 1
    wall_s = time.monotonic() - started
    if ran:
        runner.workdir.record_figures({"demo.wall_s": wall_s, "demo.jobs_run": len(ran)})
        runner.collect_metrics()
        print(f"demo: {len(ran)} jobs in {wall_s:.0f} s (demo.wall_s)")
    else:
        print(f"demo: every stage was up to date ({wall_s:.1f} s); the figures are as they were")
    print_metrics(runner.workdir, reg)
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
