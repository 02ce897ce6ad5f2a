"""The science of dlpose: one module per stage. This module is the registry the engine reads.

STAGES lists the stage declarations in pipeline order (the engine sorts them topologically
anyway); COMMANDS the extra `dlpose` subcommands; BENCHMARKS what `make bench` runs.
"""

from pathlib import Path

from stages import score_smooth, smooth, truth_poses, windows

PRESETS_DIR = Path(__file__).parent / "presets"

STAGES = [
    truth_poses.STAGE,
    smooth.STAGE,
    score_smooth.STAGE,
    windows.STAGE,
]
COMMANDS = [windows.COMMAND]
BENCHMARKS = [score_smooth.benchmark]
