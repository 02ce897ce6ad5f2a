"""Stage `crop`: a fixed-size picture of the larva in every frame, for the keypoint model.

Each crop is an affine warp of the full-resolution frame: the body's main axis (from the mask's
second moments) turned vertical, the mask's centre in the middle, at one scale per video (the
median body length, times `margin`, fills the crop's height). Which end is up is not decided:
the mask cannot tell the head from the tail, the keypoint model does. The exact 2 x 3 transform
(frame px -> crop px) is stored per frame, so keypoints found in a crop map back exactly.

Layout of `crops/<video>/`: crops.npy (n, height, width) uint8, row i for row i of crops.csv:
frame, source_frame, status ("ok" or why there is no crop: "missing" when the segmenter found no
larva), a00 a01 a02 a10 a11 a12 (the transform; NaN when missing); crop.json: size, scale,
margin. Rows of missing frames hold zeros in crops.npy.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd

from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages.formats.crops import (
    AFFINE,
    CROPS_FILE,
    META_FILE,
    TABLE_FILE,
    crop_transform,
    video_scale,
    warp,
)
from stages.formats.segments import SEGMENTS_FILE


@dataclass(frozen=True)
class Params:
    # HRNet's usual input is 256 x 192 (H x W); a larva is about 3.5 times longer than wide,
    # so a 2:1 box wastes less. Height x width of the crop, in crop pixels.
    size: tuple[int, int] = (256, 128)
    margin: float = 1.3  # the median body length times this fills the crop's height

    def __post_init__(self):
        if len(self.size) != 2 or min(self.size) < 16:
            raise ValueError(f"crop.size must be (height, width), each >= 16 px, got {self.size}")
        if not self.margin >= 1:
            raise ValueError(f"crop.margin must be at least 1, got {self.margin}")


def run(ctx: Context) -> None:
    params: Params = ctx.params
    frames_dir, segments_dir = ctx.inputs["frames"], ctx.inputs["segments"]
    segments = pd.read_csv(segments_dir / SEGMENTS_FILE)
    frames = pd.read_csv(frames_dir / "frames.csv").set_index("frame")
    found = segments["status"] == "ok"
    if not found.any():
        raise InputError(segments_dir / SEGMENTS_FILE, "the segmenter found the larva in no frame")
    lengths = segments.loc[found, "length"].to_numpy(float)
    scale = video_scale(lengths, params.size, params.margin)
    height, width = params.size
    stack = np.lib.format.open_memmap(
        ctx.out / CROPS_FILE, mode="w+", dtype=np.uint8, shape=(len(segments), height, width)
    )
    rows = []
    for i, seg in enumerate(ctx.progress(segments.itertuples(index=False), len(segments), "crops")):
        affine = np.full((2, 3), np.nan)
        if seg.status == "ok":
            affine = crop_transform(np.array([seg.cx, seg.cy]), seg.angle, scale, params.size)
            file = frames_dir / frames.loc[int(seg.frame), "file"]
            image = cv2.imread(str(file), cv2.IMREAD_GRAYSCALE)
            if image is None:
                raise InputError(file, "cannot read the stored frame")
            stack[i] = warp(image, affine, params.size)
        rows.append((int(seg.frame), int(seg.source_frame), seg.status, *affine.ravel()))
    stack.flush()
    del stack
    pd.DataFrame(rows, columns=["frame", "source_frame", "status", *AFFINE]).to_csv(
        ctx.out / TABLE_FILE, index=False
    )
    meta = {"size": list(params.size), "scale": scale, "margin": params.margin}
    (ctx.out / META_FILE).write_text(json.dumps(meta, indent=1))


STAGE = Stage(
    name="crop",
    run=run,
    inputs=("frames", "segments"),
    outputs=("crops",),
    params=Params,
    scope="per_video",
    doc="a fixed-size crop per frame, the body axis vertical, with its exact transform",
)
