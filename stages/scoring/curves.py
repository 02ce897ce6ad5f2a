"""What the pretraining curves share: the frames each point draws and the checks of their
settings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.errors import ConfigError
from stages.formats.clips import clip_frames
from stages.formats.pretrained import (
    INFO_FILE,
)

#: The numpy streams: the frames drawn (one draw for every point) and each point's training.
PICK_STREAM = 41


TRAIN_STREAM = 43


def draw_frames(frames_root: Path, clips_root: Path, videos, count: int, seed: int):
    """`count` kept frames in clips of `videos`, in a random order (a prefix is a smaller draw)."""
    candidates = pd.concat(
        [clip_frames(Path(frames_root) / v, Path(clips_root) / v).assign(video=v) for v in videos],
        ignore_index=True,
    )
    if count > len(candidates):
        raise ConfigError(
            f"pretrain-curve.annotated asks for {count} frames; the annotated larvae have "
            f"{len(candidates)} kept frames in clips"
        )
    order = np.random.default_rng([seed, PICK_STREAM]).permutation(len(candidates))[:count]
    return candidates.iloc[order].reset_index(drop=True)


# --- the stage --------------------------------------------------------------------------------
def check_curve_params(params, section: str) -> None:
    """A curve stage's annotated counts and training budget, checked and named."""
    if not params.annotated or min(params.annotated) < 0:
        raise ValueError(f"{section}.annotated = {params.annotated}: counts >= 0")
    for name in ("steps", "batch_size"):
        if getattr(params, name) < 1:
            raise ValueError(f"{section}.{name} must be at least 1")


def curve_is_off(ctx) -> bool:
    """A curve stage's check that pretrain ran: when it is off (pretrain.enabled), the stage
    says so and writes scores.json {"enabled": false}, its whole output."""
    if json.loads((ctx.inputs["pretrained"] / INFO_FILE).read_text()).get("enabled"):
        return False
    ctx.log.info(f"{ctx.stage}: pretrain is off (pretrain.enabled); no curve")
    (ctx.out / "scores.json").write_text(json.dumps({"enabled": False}, indent=1))
    return True
