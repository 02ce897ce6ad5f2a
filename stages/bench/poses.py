"""`make bench` figures of the pose stages: frames per second from a stored frame to its pose.

Per frame, as the stages do it: read the stored PNG (decoded while the batch before is segmented),
the segment stage's Mask R-CNN segmenter (the reduced frame and its quarter turn through the model,
turn_test; the best detection's mask pasted back at full resolution and its edge redrawn there),
the body axis and a rotated crop (crop), HRNet on the crop with the flip and turn tests (estimate).
The models have the demo preset's sizes and untrained weights: the cost of a forward pass does not
depend on the weights, and the score threshold is 0 so that every frame's best detection is pasted
and cropped, as a trained model's is. Frames are the simulator's (mild nuisances) at 384 x 384, and
the same frames scaled to 2000 x 2000 (the paper's size: the detector still sees 192 px, the mask
and crop are made at full size). Each figure in float32, and with `_bf16` in bfloat16
(cpu_precision, the demo preset's) where the CPU computes it natively. The classical segmenter on
the same frames is the baseline run in the same process (`segment.speed_vs_classical`); torch uses
the engine's threads (2 here). Each timing is the best of REPEATS passes: the machine may be
shared."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from pipeline import registry
from stages.common import training
from stages.formats.crops import crop_transform, video_scale, warp
from stages.keypoints.model import FLIP_TEST, TURN_TEST, HeatmapNet, predict
from stages.segmentation.crop import Params as CropParams
from stages.segmentation.model import build_maskrcnn
from stages.segmentation.segmenters import ClassicalSegmenter, MaskRCNNSegmenter, prefetched
from stages.segmentation.segmenters import Params as SegmentParams
from stages.simulation import world

BATCH = 4  # segment.batch_size
REPEATS = 2


def _frames(n: int) -> list[np.ndarray]:
    """n simulated 384 x 384 frames (mild nuisances), one every 0.33 s as the kept frames."""
    import av

    with tempfile.TemporaryDirectory(prefix="dlpose-bench-") as tmp:
        params = world.Params(
            larvae=1, seconds=n / 3 + 0.5, size=(384, 384), codec="raw", nuisance="mild"
        )
        world.simulate(params, 5, Path(tmp) / "videos", Path(tmp) / "truth")
        with av.open(str(next((Path(tmp) / "videos").iterdir()))) as container:
            frames = [f.to_ndarray(format="gray") for f in container.decode(video=0)]
    return frames[::33][:n]


def _stored(frames: list[np.ndarray], folder: Path) -> list[Path]:
    paths = []
    for i, frame in enumerate(frames):
        paths.append(folder / f"{i:06d}.png")
        cv2.imwrite(str(paths[-1]), frame, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    return paths


def _segment_and_crop(paths: list[Path], segmenter, crop_size) -> tuple[list[np.ndarray], float]:
    """Crops of the stored frames, and the seconds from reading to the crops, the frames read
    as the segment stage reads them (the next batch decoded while one is segmented)."""
    started = time.perf_counter()
    crops = []
    segmenter.reset()
    folder = paths[0].parent
    batches = [
        [p.name for p in paths[start : start + BATCH]] for start in range(0, len(paths), BATCH)
    ]
    for images in prefetched(folder, batches):
        for image, found in zip(images, segmenter(images), strict=True):
            axis = found[0].axis() if found is not None else None
            if axis is None:
                continue
            (cx, cy), angle, length = axis
            scale = video_scale(np.array([length]), crop_size, CropParams().margin)
            crops.append(
                warp(image, crop_transform(np.array([cx, cy]), angle, scale, crop_size), crop_size)
            )
    return crops, time.perf_counter() - started


def benchmark() -> dict[str, float]:
    torch.manual_seed(0)
    # the demo preset's models (train-segmenter's and train-keypoints' sizes)
    stages = registry.load(registry.DEFAULT)
    segmenter_cfg = stages.preset_section("demo", "train-segmenter").model_config()
    keypoint_cfg = stages.preset_section("demo", "train-keypoints").model_config()
    detector = build_maskrcnn(segmenter_cfg).eval()
    keypoints = HeatmapNet(keypoint_cfg).eval()
    # the stage's segmenters; the best detection whatever its score, the edge redrawn
    margin, turn_test = SegmentParams().refine_margin, SegmentParams().turn_test  # the demo's
    classical = ClassicalSegmenter()
    # float32 (the default keys) and, where the CPU computes it natively, bfloat16 (the demo
    # preset's cpu_precision: the `_bf16` keys)
    precisions = [("fp32", "")] + ([("bf16", "_bf16")] if training.cpu_bf16_native() else [])

    frames = _frames(24)
    results = {}
    with tempfile.TemporaryDirectory(prefix="dlpose-bench-") as tmp:
        for size, suffix in ((384, ""), (2000, "_2000")):
            folder = Path(tmp) / str(size)
            folder.mkdir()
            scaled = [cv2.resize(f, (size, size), interpolation=cv2.INTER_LINEAR) for f in frames]
            paths = _stored(scaled, folder)
            classical_s = min(
                _segment_and_crop(paths, classical, keypoint_cfg.crop_size)[1]
                for _ in range(REPEATS)
            )
            for precision, kind in precisions:
                maskrcnn = MaskRCNNSegmenter(
                    detector, segmenter_cfg, "cpu", 0.0, margin, precision, turn_test=turn_test
                )
                _segment_and_crop(paths[:BATCH], maskrcnn, keypoint_cfg.crop_size)  # warm-up
                # each timing is the best of REPEATS (the machine may be shared)
                runs = [
                    _segment_and_crop(paths, maskrcnn, keypoint_cfg.crop_size)
                    for _ in range(REPEATS)
                ]
                crops, seconds = min(runs, key=lambda run: run[1])
                results[f"segment.frames_per_s{suffix}{kind}"] = len(paths) / seconds
                results[f"segment.speed_vs_classical{suffix}{kind}"] = classical_s / seconds
                if size != 384:
                    continue
                batch = np.stack(crops).astype(np.float32) / 255.0
                estimate_s = np.inf
                for repeat in range(REPEATS + 1):  # the first a warm-up
                    started = time.perf_counter()
                    predict(
                        keypoints,
                        batch[:8] if repeat == 0 else batch,
                        keypoint_cfg,
                        "cpu",
                        flip_test=FLIP_TEST,
                        cpu_precision=precision,
                        turn_test=TURN_TEST,
                    )
                    if repeat:
                        estimate_s = min(estimate_s, time.perf_counter() - started)
                results[f"keypoints.crops_per_s{kind}"] = len(batch) / estimate_s
                results[f"pose.frames_per_s{kind}"] = len(paths) / (
                    seconds + estimate_s * len(paths) / len(batch)
                )
    return results
