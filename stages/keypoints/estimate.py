"""Stage `estimate`: the 22 keypoints of every crop, mapped back to frame coordinates: the poses.

The keypoint model (train-keypoints) runs on each video's crops in batches on the chosen device; its
heatmaps are decoded to sub-pixel points with a confidence each (stages/keypoints/model.py),
optionally averaged with the mirrored crop's (`flip_test`) and the crop turned 180 degrees
(`turn_test`), and mapped back through each crop's stored transform. A frame the segmenter found no
larva in gets a missing pose (NaN), never zeros, and is counted.

Output `poses/<video>/poses.csv`: the pose table (stages/formats/posetable.py) of every kept frame
in a clip, with the source frame and a confidence per keypoint; estimate.json: the model, counts.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd

from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages.common import training
from stages.formats import posetable
from stages.formats.clips import clip_frames
from stages.formats.crops import AFFINE, read_crops, to_frame
from stages.keypoints.model import FLIP_TEST, TURN_TEST, load_model
from stages.keypoints.reading import read_keypoints, recut


@dataclass(frozen=True)
class Params:
    batch_size: int = 64
    flip_test: bool = FLIP_TEST  # average with the mirrored crop: better, twice the work
    # Average with the crop turned 180 degrees too (with flip_test: four views, twice the work
    # again). The crop's up end is the mask's arbitrary choice; with the turn test the pose does
    # not depend on it. Measured on the demo (a fresh clone at f20d925, its rounds' models): on
    # the simulated videos' crops NMPJPE 0.00746 / 0.00747 / 0.00711 -> 0.00721 / 0.00714 /
    # 0.00676; on the 40 real frames cut from the authors' outline, the rounds 1 and 2 models
    # had put the head at the crop's bottom whatever the larva showed (head-up frames 100 % / 97
    # % swapped, head-down 0 %): with the turn test 23 % / 45 % either way up (a fresh clone's
    # demo at d99dfe7: real.swap_rate.round1 / 2 0.975 / 0.95 -> 0.10 / 0.075).
    turn_test: bool = TURN_TEST
    # On the CPU, "bf16" runs the keypoint model under bfloat16 autocast (training.cpu_autocast:
    # 2.7x faster on AMX, the demo's NMPJPE 0.00747 either way); "fp32" is plain float32.
    cpu_precision: str = "fp32"
    # A frame whose pose lies more than recut_offset body lengths off its crop's middle, or
    # turned more than recut_angle degrees off its axis, is cut again around the pose and read
    # again, up to recut_passes times; the surer read is kept (stages/keypoints/reading.py).
    # Chosen on the annotated larvae (larva_00-02, not the test larva) of a world with food
    # clumps on the larvae's paths, round 2's model, poses already recut at 0.1 L / 20 degrees:
    # 95 of their 1,241 frames lie past 0.05 L or 10 degrees (masks that took a clump in);
    # recut, 26 read better by > 0.005 NMPJPE and 2 worse, gross errors 6 -> 2. In the default
    # demo no annotated larva's frame lies past them (at most 0.027 L, 1.5 degrees).
    recut_passes: int = 2
    recut_offset: float = 0.05
    recut_angle: float = 10.0

    def __post_init__(self):
        if self.batch_size < 1:
            raise ValueError(f"estimate.batch_size must be at least 1, got {self.batch_size}")
        training.check_cpu_precision(self.cpu_precision, "estimate")
        if self.recut_passes < 0:
            raise ValueError(f"estimate.recut_passes must be 0 or more, got {self.recut_passes}")
        if not self.recut_offset > 0:
            raise ValueError(f"estimate.recut_offset must be above 0, got {self.recut_offset}")
        if not 0 < self.recut_angle <= 90:
            raise ValueError(
                f"estimate.recut_angle must be in (0, 90] degrees, got {self.recut_angle}"
            )


def run(ctx: Context) -> None:
    params: Params = ctx.params
    training.warn_cpu_precision(ctx, params.cpu_precision)
    model, cfg = load_model(ctx.inputs["keypoint_model"], ctx.device)
    crops, table, meta = read_crops(ctx.inputs["crops"])
    if tuple(meta["size"]) != tuple(cfg.crop_size):
        raise InputError(
            ctx.inputs["crops"] / "crop.json",
            f"crops are {tuple(meta['size'])} (crop.size) but the keypoint model was trained on "
            f"{tuple(cfg.crop_size)} (train-keypoints.crop_size): make them the same",
        )
    ok = (table["status"] == "ok").to_numpy()
    n = len(table)
    keypoints = np.full((n, 22, 2), np.nan)
    conf = np.zeros((n, 22), np.float32)
    affines = table[AFFINE].to_numpy(np.float64).reshape(n, 2, 3)
    index = np.flatnonzero(ok)
    for start in ctx.progress(range(0, len(index), params.batch_size), desc="batches"):
        rows = index[start : start + params.batch_size]
        points, conf[rows] = read_keypoints(model, cfg, crops[rows], ctx.device, params)
        for row, p in zip(rows, points, strict=True):
            keypoints[row] = to_frame(p, affines[row])
    frames_dir = ctx.inputs["frames"]
    stored = pd.read_csv(frames_dir / "frames.csv").set_index("frame")

    def image_of(row: int) -> np.ndarray:
        file = frames_dir / stored.loc[int(table["frame"].iat[row]), "file"]
        image = cv2.imread(str(file), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise InputError(file, "cannot read the stored frame")
        return image

    scale, margin = meta["scale"], meta["margin"]
    recut_frames = recut(
        model, cfg, ctx.device, params, keypoints, conf, affines, image_of, scale, margin
    )
    frames = clip_frames(frames_dir, ctx.inputs["clips"]).set_index("frame")
    times = stored["time_s"]
    kept = table["frame"].to_numpy()
    poses = posetable.make_table(
        ctx.item or "",
        frames.loc[kept, "clip"].to_numpy(),
        kept,
        times.loc[kept].to_numpy(),
        keypoints.astype(np.float32),
        conf,
        source_frame=table["source_frame"].to_numpy(),
    )
    posetable.write(poses, ctx.out / posetable.FILE_NAME)
    info = {
        "frames": n,
        "missing": int((~ok).sum()),
        "flip_test": params.flip_test,
        "turn_test": params.turn_test,
        "recut": recut_frames,
        "model": json.loads((ctx.inputs["keypoint_model"] / "model.json").read_text())["model"],
    }
    (ctx.out / "estimate.json").write_text(json.dumps(info, indent=1))
    if info["missing"]:
        ctx.warn(f"{info['missing']} of {n} frames have no pose (no larva segmented in them)")
    ctx.metric(f"estimate.missing.{ctx.item}", info["missing"])
    if params.recut_passes:
        ctx.metric(f"estimate.recut.{ctx.item}", recut_frames)


STAGE = Stage(
    name="estimate",
    run=run,
    inputs=("crops", "frames", "clips", "keypoint_model"),
    outputs=("poses",),
    params=Params,
    scope="per_video",
    doc="the 22 keypoints of every crop, mapped back to the frame: the pose table",
    gpu=True,
)
