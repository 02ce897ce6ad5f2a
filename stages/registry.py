"""The registry the engine reads (pipeline/registry.py): every stage of dlpose, in order.

STAGES lists the stage declarations in pipeline order (the engine sorts them topologically
anyway); COMMANDS the extra `dlpose` subcommands; BENCHMARKS what `make bench` runs.
"""

from pathlib import Path

from stages import (
    clips,
    downsample,
    ingest,
    path2pose,
    report,
    score_clips,
    score_smooth,
    simulate,
    smooth,
    truth_poses,
    windows,
)

PRESETS_DIR = Path(__file__).parent / "presets"

STAGES = [
    simulate.STAGE,
    ingest.STAGE,
    downsample.STAGE,
    clips.STAGE,
    score_clips.STAGE,
    truth_poses.STAGE,
    smooth.STAGE,
    score_smooth.STAGE,
    windows.STAGE,
    path2pose.train.STAGE,
    path2pose.synthesize.STAGE,
    path2pose.train_baselines.STAGE,
    path2pose.evaluate.STAGE,
    report.STAGE,
]
COMMANDS = [
    simulate.COMMAND,
    windows.COMMAND,
    path2pose.train.COMMAND,
    path2pose.synthesize.COMMAND,
    path2pose.evaluate.COMMAND,
]
BENCHMARKS = [
    simulate.benchmark,
    downsample.benchmark,
    score_smooth.benchmark,
    path2pose.bench.benchmark,
]
