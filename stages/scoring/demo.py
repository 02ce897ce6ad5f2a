"""`dlpose demo`: the whole demo in one command, its wall time recorded as a figure.

What `make demo` runs: the refinement rounds with the simulated annotator (`dlpose refine
--annotator simulated`), then the rest of the DAG (`dlpose run`), then the headline figures
(`dlpose metrics`), in one process, so that the invocation's wall time is one number.

`demo.wall_s` is the wall time of a run that built everything (it reused no output made before
it started: a fresh work folder), with `demo.jobs_run`, the jobs (a stage, or one video of a
per-video stage) it ran. A run that reused some outputs (a rerun after an interruption or after
a change) does not take the demo's time: it records `demo.partial_wall_s`, its own
`demo.jobs_run` and `demo.jobs_reused`, and `demo.wall_s` stays that of the last full run (it
says so). An invocation that finds every stage up to date records nothing. A full run also records
`demo.stage_s.<stage>` (STAGE_S) and prints the stages by their time: where the demo's time
goes, for `make bench` and the README's table. Without --preset and --config it runs the
demo preset.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import time
from pathlib import Path

import torch

from pipeline import cli, registry
from pipeline.command import Command
from pipeline.device import torch_threads
from pipeline.errors import DlposeError
from pipeline.runner import duration
from pipeline.workdir import iter_files
from stages.common import training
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


#: The figures of a full run's time per stage: the seconds its jobs ran, summed over the
#: refinement passes (train-keypoints once per round) and, for a per-video stage, over its
#: videos (two at once with --jobs 2, so their sum can exceed the stage's wall time).
STAGE_S = "demo.stage_s."


def stage_table(seconds: dict[str, float]) -> str:
    """The stages by the time their jobs took, longest first, with their shares."""
    total = sum(seconds.values()) or 1.0
    rows = sorted(seconds.items(), key=lambda kv: -kv[1])
    lines = [f"{'stage':<26} {'seconds':>8} {'share':>6}"]
    lines += [f"{name:<26} {s:>8.0f} {s / total:>6.0%}" for name, s in rows if s >= 0.5]
    return "\n".join(lines)


#: The reference run the demo's estimate scales: `dlpose demo` of a fresh work folder (make demo,
#: the real frames bound) on a quiet machine, and its calibration there (the median of three
#: calibration_seconds(), 0.55-0.76 s). Per stage, the seconds one of its jobs took in each run
#: of the stage, the refinement passes in turn (a per-video stage's: the mean over its videos);
#: stages under 5 s in all left out. Its times vary by about a fifth from run to run on one
#: machine. The fresh clone of 2026-12-23 at the demo's keypoint batches of 16 (demo.wall_s
#: 1259 s; `make demo` 1407 s with its install).
REFERENCE = {
    "machine": "the 2-core AMD EPYC (AVX2) of 2026-12-23",
    "wall_s": 1259.0,
    # That machine has no native bfloat16, so its calibration is the same in both precisions.
    "calibration_s": 0.60,
    # The stages whose work is the vision models, which the demo runs in bfloat16 where the CPU
    # has it natively (the presets' cpu_precision: train-keypoints, train-segmenter, segment and
    # estimate, and score-real and refine-baseline with their settings), and their share of the
    # reference run's wall time (the per-video stages at two videos at once). On the Zen 5 EPYC
    # of 2026-12-24 (AVX512-BF16) those stages ran at 0.40-0.66x the reference's times, the
    # others (Path2Pose, the simulator, the evaluation: float32) at 0.58-0.77x; one float32
    # calibration there said 0.81x for all, and the demo took 0.58x.
    "bf16_stages": (
        "train-keypoints",
        "train-segmenter",
        "segment",
        "estimate",
        "score-real",
        "refine-baseline",
    ),
    "bf16_share": 0.59,
    "stages": {
        "train-keypoints": (181.0, 66.0, 62.0),
        "train-path2pose": (219.2,),
        "train-segmenter": (152.8, 0.1),
        "segment": (34.0,),
        "estimate": (8.5,),
        "simulate": (102.3,),
        "score-real": (87.9,),
        "evaluate": (75.3,),
        "refine-baseline": (73.1,),
        "train-baselines": (43.7,),
        "clips": (3.4,),
        "report": (9.0,),
        "synthesize": (7.7,),
        "downsample": (1.9,),
        "score-segment": (2.2,),
        "export-poses": (6.3,),
    },
}


def calibration_seconds(repeats: int = 3, precision: str = "fp32") -> float:
    """Seconds of a fixed piece of the demo's main work on this machine (training steps of a
    small convolutional network on crops, 2 threads, as train-keypoints runs), at `precision`
    ("bf16": under training.cpu_autocast, float32 where the CPU has no native bfloat16): the
    median of `repeats` after a warm-up, about a second in all. Its ratio to
    REFERENCE["calibration_s"] scales the reference run's times to this machine."""
    with torch_threads(2), torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        net = torch.nn.Sequential(
            torch.nn.Conv2d(1, 32, 3, padding=1),
            torch.nn.ReLU(),
            torch.nn.Conv2d(32, 32, 3, padding=1),
            torch.nn.ReLU(),
            torch.nn.Conv2d(32, 22, 1),
        )
        crops = torch.randn(16, 1, 128, 64)
        optimizer = torch.optim.SGD(net.parameters(), lr=1e-3)

        def steps() -> float:
            started = time.perf_counter()
            for _ in range(5):
                optimizer.zero_grad()
                with training.cpu_autocast("cpu", precision):
                    loss = net(crops).float().square().mean()
                loss.backward()
                optimizer.step()
            return time.perf_counter() - started

        steps()
        return statistics.median(steps() for _ in range(repeats))


def estimate(args) -> None:
    """Say how long the demo will take here, and set each stage's expected time per job
    (shown on its running line): the reference run's, scaled by this machine's speed."""
    reference = REFERENCE["calibration_s"]
    fp32 = calibration_seconds() / reference
    # Without native bfloat16 the vision models run in float32 too: one measurement will do.
    native_bf16 = training.cpu_bf16_native()
    bf16 = calibration_seconds(precision="bf16") / reference if native_bf16 else fp32
    share = REFERENCE["bf16_share"]
    factor = share * bf16 + (1 - share) * fp32
    args.expected_s = {
        stage: [seconds * (bf16 if stage in REFERENCE["bf16_stages"] else fp32) for seconds in runs]
        for stage, runs in REFERENCE["stages"].items()
    }
    split = f": the vision models' bfloat16 {bf16:.2f}x, float32 {fp32:.2f}x" if native_bf16 else ""
    print(
        f"demo: a full run takes about {duration(REFERENCE['wall_s'] * factor)} on this machine "
        f"({REFERENCE['wall_s']:.0f} s on {REFERENCE['machine']}; this one does the demo's kind "
        f"of work in {factor:.2f}x its time{split}); a resumed run takes less"
    )


def _demo(args: argparse.Namespace) -> int:
    started = time.monotonic()
    if not args.preset and not args.config:
        args.preset = "demo"
    check_free_disk(Path(args.workdir))
    if args.preset == "demo" and not args.config:  # the reference is the demo preset's run
        estimate(args)
    args.annotator = "simulated"
    reg = registry.load()
    with cli.shared_workers(args, reg, args.jobs) as workers:  # one pool for every pass
        passes = refine_rounds(args, workers)
        if passes.code:
            return passes.code
        ok, runner = cli.run_pipeline(args, reg, [], jobs=args.jobs, workers=workers)
    if not ok:
        return 1
    passes.add(runner)
    ran, reused = passes.ran, passes.reused
    if runner.waiting:
        print("demo: stopped before the end: a stage waits (above)")
        return 1
    wall_s = time.monotonic() - started
    # a job found up to date after this invocation ran it (an earlier pass) is its own work
    made_before = sorted(set(reused) - set(ran))
    if not ran:
        print(f"demo: every stage was up to date ({wall_s:.1f} s); the figures are as they were")
    elif not made_before:
        stages = {f"{STAGE_S}{name}": round(s, 1) for name, s in passes.seconds.items()}
        runner.workdir.record_figures(
            {"demo.wall_s": wall_s, "demo.jobs_run": len(ran), **stages},
            drop=("demo.partial_wall_s", "demo.jobs_reused"),  # of a partial run before it
        )
        print(f"demo: {len(ran)} jobs in {wall_s:.0f} s (demo.wall_s)")
        print(stage_table(passes.seconds))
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
