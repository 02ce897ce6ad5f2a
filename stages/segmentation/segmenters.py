"""The segmenters a `segment` run uses: Mask R-CNN (with its edge redraw) and the classical
threshold, loaded from a `segmenter` artifact, and the loop that segments one video's kept
frames."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import torch

from pipeline.errors import InputError
from stages.common import training
from stages.common.training import check_cpu_precision
from stages.formats.clips import clip_frames
from stages.formats.segments import COLUMNS, MASKS, SEGMENTS_FILE
from stages.segmentation.classical import classical_segment, refined_mask
from stages.segmentation.mask import FrameMask, box_iou
from stages.segmentation.model import (
    FORMAT,
    detect,
    detection_mask,
    model_of,
    reduce,
    reduce_factor,
)


@dataclass(frozen=True)
class Params:
    batch_size: int = 4  # frames per forward pass
    score_threshold: float = 0.5  # a detection below this is no larva
    # The mask's edge redrawn by the classical threshold within this many detector pixels of
    # the mask head's mask (0: the mask head's mask as it is). On the demo's test larva: mask
    # IoU 0.88 as the mask head draws it, 0.94 redrawn (stages/segmentation/classical.py).
    refine_margin: float = 2.0
    # On the CPU, "bf16" runs Mask R-CNN under bfloat16 autocast (training.cpu_autocast: 2.1x
    # faster on AMX, the demo's mask IoU 0.9333 -> 0.9331); "fp32" is plain float32.
    cpu_precision: str = "fp32"
    # The detection near where the larva was in the frame before is kept over a better-scoring
    # one elsewhere only while the detector scores it within this of the best (choose_detection).
    track_margin: float = 0.05
    # The detector also reads each frame turned a quarter, and the larger of the two larvae it
    # finds is kept (the detector reads the frame twice). A detector's failures depend on the
    # larva's heading: the demo's, on the real frames 0-19 (score-real's tuning half), found the
    # larva whole when it lay up or down the frame (mask IoU 0.93 / 0.92) and cut off its head
    # end when it lay across it (0.84 turned 90 degrees, 0.90 at 270; NMPJPE 0.044 / 0.037
    # against 0.035); with the turned reading 0.92-0.93 at every heading, NMPJPE 0.035-0.036.
    # The larger, not the surer: by score the same frames gave 0.86-0.92.
    turn_test: bool = True

    def __post_init__(self):
        if self.batch_size < 1:
            raise ValueError(f"segment.batch_size must be at least 1, got {self.batch_size}")
        check_cpu_precision(self.cpu_precision, "segment")
        if not 0 <= self.track_margin <= 1:
            raise ValueError(f"segment.track_margin must be in [0, 1], got {self.track_margin}")
        if self.refine_margin < 0:
            raise ValueError(f"segment.refine_margin must be >= 0, got {self.refine_margin}")
        if not 0 <= self.score_threshold < 1:
            raise ValueError(
                f"segment.score_threshold must be in [0, 1), got {self.score_threshold}"
            )


#: The scales a video's frames are tried at to find its larva's size (scale_frames): the
#: default reduction times 2^(k/2) for these k, coarse to fine. From an eighth of the default
#: (a larva that fills a 2,000 px frame) to 2.8 times it (one a tenth as long as the field).
SCALE_STEPS = tuple(range(-6, 4))
#: The most a frame is enlarged (frame px -> detector px) to bring a small larva to size.
MAX_ENLARGE = 2.0
#: A larva within this factor of the size the detector learned on is left at the default
#: reduction: the training crops' own scale jitter covers it (trainer.Augment: 0.85-1.2).
SIZE_TOLERANCE = 1.5
#: Frames of a video its larva's size is measured on, spread over it.
SCALE_FRAMES = 5
#: A scale other than the default is taken only where the detector is this much surer of the
#: larva there (median best score) than at the default: the real frames' larva, filling the
#: frame, scored 0.93 whole at 0.11 against 0.61 for pieces of it at the default 0.31, where a
#: food clump cut by the frame's edge, read at a finer scale as a larva of the learned length,
#: scored 0.999 against the larva's 0.995 at the default (a demo detector trained on renders of
#: a larva with a dark gut core: taken, 389 of its video's 405 frames were segmented as the clump).
SCORE_MARGIN = 0.1
#: ... or where it is surer there at all and the default's detections are pieces of the larva
#: found there: the median share of a default detection's mask inside the one found at the
#: other scale is at least this. The real frames turned 35 degrees: the larva whole at 0.12
#: (0.92) against confident pieces at the default 0.27 (0.91), 84-95 % inside it; kept at the
#: default, mask IoU 0.30. A food clump elsewhere in the frame holds none of the larva; the
#: between world's blob of larva and glow (above) held it whole but was less sure than the
#: larva's default reading.
PIECE_INSIDE = 0.5
#: A larva is long and narrow: its mask's length along its axis, squared, over its area is
#: about 5 stretched out (0.27 as wide as long, filling 3/4 of that box) and still above 2
#: curled into a C, where a round object (a food clump, a bubble) gives 4 / pi = 1.3. The scale
#: search reads the larva's length only off a detection this elongated.
MIN_ELONGATION = 2.0


def near_size(ratio: float) -> bool:
    """Whether a ratio of two larva lengths is within SIZE_TOLERANCE of 1."""
    return 1 / SIZE_TOLERANCE <= ratio <= SIZE_TOLERANCE


def choose_detection(
    scores: np.ndarray,
    boxes: np.ndarray,
    last: tuple[np.ndarray, float] | None,
    threshold: float,
    margin: float,
) -> int | None:
    """The index of the detection that is the larva (None: none at or above `threshold`).

    The best-scoring one, unless one whose box centre lies within a body length of where the
    larva was in the frame before (`last`: its centre and length) scores within `margin` of it:
    then the best-scoring such one. A larva does not jump across the dish in a third of a
    second, so where the detector cannot tell the larva from a food clump it also likes,
    continuity decides. Beyond the margin the detector's preference wins: following the object
    of the frame before whatever its score locks onto the first wrong choice, as a food clump
    stays where it is while the larva crawls away. Measured on the annotated larvae of a demo
    world with food clumps on every larva's path (simulate.rare bouts and clumps_on_path,
    2026-12-24; the detection the truth's mask overlaps at IoU > 0.5), the share of a clump-
    crossing larva's frames on the larva, with round 0's and round 2's segmenters: always
    following 0.25 / 0.49, a margin of 0.05 0.73 / 0.72, 0.1 0.58 / 0.71, the best score
    alone 0.78 / 0.72; the demo's own world the same for every rule (1.0 on its four larvae)."""
    keep = np.flatnonzero(scores >= threshold)
    if not len(keep):
        return None
    keep = keep[np.argsort(-scores[keep], kind="stable")]
    best = int(keep[0])
    if last is not None:
        centres = (boxes[keep, :2] + boxes[keep, 2:]) / 2
        near = np.linalg.norm(centres - last[0], axis=1) <= last[1]
        if near.any():
            candidate = int(keep[np.argmax(near)])
            if scores[candidate] >= scores[best] - margin:
                best = candidate
    return best


def sample_frames(n: int) -> np.ndarray:
    """Which of a video's n frames its larva's size is measured on: SCALE_FRAMES, spread."""
    return np.unique(np.linspace(0, n - 1, min(SCALE_FRAMES, n)).round().astype(int))


def border_pixels(image: np.ndarray) -> np.ndarray:
    """A frame's outermost pixels (its four edges): the dish around the larva."""
    return np.r_[image[0], image[-1], image[:, 0], image[:, -1]]


def border_level(image: np.ndarray) -> float:
    """The median gray level of a frame's outermost pixels."""
    return float(np.median(border_pixels(image)))


def scaled_input(image: np.ndarray, factor: float, input_size: int, fill: float):
    """A gray frame scaled by `factor` (area interpolation down, linear up) as the detector
    reads it, float32 in [0, 1]; a frame scaled below input_size is set into a field of its
    border's level up to it (torchvision would pad it with black), at its top left so that
    detector px / factor is the frame px. Returns it and the frame size it stands for."""
    height, width = image.shape[:2]
    if factor == 1:
        small = image
    else:
        size = (max(round(width * factor), 1), max(round(height * factor), 1))
        interpolation = cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR
        small = cv2.resize(image, size, interpolation=interpolation)
    h, w = small.shape
    if max(h, w) < input_size:
        field = np.full((input_size, input_size), fill, small.dtype)
        field[:h, :w] = small
        small = field
    # the frame px the detector's pixels stand for, per axis (resize rounds the size)
    full = (round(small.shape[0] * height / h), round(small.shape[1] * width / w))
    return small.astype(np.float32) / 255.0, full


@dataclass(frozen=True)
class Reading:
    """What the detector makes of a video's sample frames at one scale (measure): per frame
    the best larva-shaped detection's mask and length (frame px), or None; the median score."""

    found: list[tuple[FrameMask, float] | None]
    score: float

    @property
    def lengths(self) -> list[float]:
        return [length for _, length in filter(None, self.found)]

    def holds_pieces_of(self, other: Reading) -> bool:
        """Whether `other`'s detections lie inside these (PIECE_INSIDE, the median over the
        frames where both found one): this reading finds whole what `other` finds in pieces."""
        shares = [
            theirs[0].share_inside(ours[0])
            for ours, theirs in zip(self.found, other.found, strict=True)
            if ours is not None and theirs is not None
        ]
        return bool(shares) and float(np.median(shares)) >= PIECE_INSIDE


class MaskRCNNSegmenter:
    """A trained Mask R-CNN run on scaled frames in batches; masks back at full resolution.

    A video's frames are reduced so their long side is the detector's input size, unless its
    larva is of another size than those the detector learned on (`larva_length`, in detector
    px, from the checkpoint): `scale_frames` measures it on a few frames and then every frame
    of the video is scaled so its larva is the learned size. A larva that fills the frame is
    otherwise three times too long for the detector, which then finds pieces of it."""

    def __init__(
        self,
        model,
        cfg,
        device: str,
        score_threshold: float,
        refine_margin: float = 0.0,
        cpu_precision: str = "fp32",
        larva_length: float | None = None,
        track_margin: float = Params.track_margin,
        turn_test: bool = False,
    ):
        # Channels-last weights make the convolutions channels-last (oneDNN's native layout):
        # the demo's detector on 8 frames 0.157 -> 0.123 s (bf16), detections equal to 1e-5.
        # Inference only: a training step is no faster, and the trajectory would change.
        self.model, self.cfg = model.to(memory_format=torch.channels_last), cfg
        self.device, self.threshold = device, score_threshold
        self.refine_margin, self.cpu_precision = refine_margin, cpu_precision
        self.larva_length, self.track_margin = larva_length, track_margin
        self.turn_test = turn_test
        self.last: tuple[np.ndarray, float] | None = None  # the larva's centre and length
        self.factor: float | None = None  # detector px per frame px; None: the default

    @classmethod
    def load(
        cls,
        checkpoint: Path,
        device: str,
        score_threshold: float,
        refine_margin: float = 0.0,
        cpu_precision: str = "fp32",
        track_margin: float = Params.track_margin,
        turn_test: bool = False,
    ) -> MaskRCNNSegmenter:
        """The segmenter of a train-segmenter (or pretrain) checkpoint."""
        ckpt = training.load_checkpoint(checkpoint, FORMAT, "segmenter")
        model, cfg = model_of(ckpt, device)
        length = ckpt.get("larva_length")
        return cls(
            model, cfg, device, score_threshold, refine_margin, cpu_precision, length,
            track_margin, turn_test,
        )  # fmt: skip

    def reset(self, sample: list[np.ndarray] = ()) -> None:
        """Forget the larva of the frames before (a new video starts), and measure its size on
        `sample`, a few of the new video's frames (scale_frames)."""
        self.last = None
        self.factor = self.scale_frames(list(sample)) if len(sample) else None

    def default_factor(self, image: np.ndarray) -> float:
        return reduce_factor(image.shape, self.cfg.input_size)

    def _detect(self, images: list[np.ndarray], factor: float):
        """Detections of frames scaled by `factor`, boxes in frame px."""
        inputs = [
            scaled_input(image, factor, self.cfg.input_size, border_level(image))
            for image in images
        ]
        return detect(
            self.model, [i[0] for i in inputs], [i[1] for i in inputs], self.device,
            self.cpu_precision,
        )  # fmt: skip

    def measure(self, sample: list[np.ndarray], factor: float) -> Reading:
        """The sample's frames scaled by `factor` through the detector: the best larva-shaped
        detection (MIN_ELONGATION) at or above the threshold in each frame (None where a
        frame has none), its length (frame px) and the median of those detections' scores
        over the frames (0 where a frame has none): a round object (a food clump, a bubble)
        is passed over."""
        readings, scores = [], []
        for image, out in zip(sample, self._detect(sample, factor), strict=True):
            found = out["scores"].cpu().numpy()
            best, score = None, 0.0
            for i in np.nonzero(found >= self.threshold)[0]:  # best first
                mask = detection_mask(out, int(i), image.shape[:2])
                axis = mask.axis()
                if axis is not None and axis[2] ** 2 >= MIN_ELONGATION * mask.area:
                    best, score = (mask, axis[2]), float(found[i])
                    break
            readings.append(best)
            scores.append(score)
        return Reading(readings, float(np.median(scores)))

    def scale_frames(self, sample: list[np.ndarray]) -> float | None:
        """The factor (detector px per frame px) that brings the larva of `sample` to the
        length the detector learned on; None (the default reduction) when it is that length
        already within SIZE_TOLERANCE, or when the checkpoint does not record it.

        The sample is tried from the coarsest of SCALE_STEPS to the finest; the first scale at
        which the larva is found in most sample frames gives its length in frame px. Coarse
        first, because at too fine a scale a detector finds pieces of a larva of the length it
        learned on (a real larva filling the frame: the tail at its learned length, mask IoU
        0.13), while a larva seen smaller than it learned is still found whole. A length
        measured so is taken only when, scaled by it, the sample's larva is found again at the
        learned length and the detector is surer of it there than at the default scale by
        SCORE_MARGIN (the median best score): a coarse view can also give a self-consistent wrong
        length. The between world's round 2 segmenter, retrained on 58 frames, drew blobs of
        the larva and its glow up to twice its length at a third of the default scale (scores
        0.3-0.96, median 0.79 against the default's 0.94); taken, they segmented its test
        larva's video at 0.28 for 0.5, and 158 of its 415 frames were missing. A detector
        can also be as sure of the pieces as of the whole larva (the real frames turned 35
        degrees): then the length is taken where the detector is surer of it at all and the
        default's detections lie inside the larva it finds (PIECE_INSIDE)."""
        if self.larva_length is None:
            return None
        default = self.default_factor(sample[0])
        at_default: Reading | None = None
        for k in SCALE_STEPS:
            factor = default * 2 ** (k / 2)
            if factor > MAX_ENLARGE:
                break
            lengths = self.measure(sample, factor).lengths
            if 2 * len(lengths) <= len(sample):
                continue
            wanted = self.larva_length / float(np.median(lengths))
            if near_size(wanted / default):
                return None
            wanted = min(wanted, MAX_ENLARGE)
            again = self.measure(sample, wanted)
            if 2 * len(again.lengths) <= len(sample):
                continue
            if not near_size(float(np.median(again.lengths)) * wanted / self.larva_length):
                continue
            if at_default is None:
                at_default = self.measure(sample, default)
            if again.score >= at_default.score + SCORE_MARGIN or (
                again.score > at_default.score and again.holds_pieces_of(at_default)
            ):
                return wanted
        return None

    def __call__(self, images: list[np.ndarray]):
        """(mask, score, box, other objects) of each frame, in order, or None where no larva is
        found (choose_detection: the best-scoring confident detection, or one near where the
        larva was in the frame before that scores within `track_margin` of it). With
        turn_test, the larger of that larva and the one found so in the frame turned a quarter."""
        outputs = self._outputs(images)
        if self.turn_test:
            turned = self._outputs([np.ascontiguousarray(np.rot90(image)) for image in images])
        results = []
        for n, (image, out) in enumerate(zip(images, outputs, strict=True)):
            found = self._larva(image, out, turned=False)
            if self.turn_test:
                other = self._larva(image, turned[n], turned=True)
                if other is not None and (found is None or other[0].area > found[0].area):
                    found = other
            if found is not None:
                axis = found[0].axis()
                if axis is not None:
                    self.last = (np.asarray(axis[0], np.float64), float(axis[2]))
            results.append(found)
        return results

    def _outputs(self, images: list[np.ndarray]) -> list[dict]:
        """The detector's detections of each frame, boxes in frame px."""
        if self.factor is None:
            reduced = [reduce(image, self.cfg.input_size)[0] for image in images]
            sizes = [i.shape[:2] for i in images]
            return detect(self.model, reduced, sizes, self.device, self.cpu_precision)
        return self._detect(images, self.factor)

    def _larva(self, image: np.ndarray, out: dict, turned: bool):
        """(mask, score, box, other objects) of the larva in `out`, the detections of `image`
        (turned: of image turned a quarter counter-clockwise; boxes and mask are turned back),
        with its edge redrawn; None where none is confident."""
        scores, boxes = out["scores"].cpu().numpy(), out["boxes"].cpu().numpy()
        if turned:  # x = width - y', y = x' (continuous coordinates, np.rot90's turn undone)
            width = image.shape[1]
            boxes = np.stack(
                [width - boxes[:, 3], boxes[:, 0], width - boxes[:, 1], boxes[:, 2]], axis=1
            )
        best = choose_detection(scores, boxes, self.last, self.threshold, self.track_margin)
        if best is None:
            return None
        keep = np.flatnonzero(scores >= self.threshold)
        others = sum(box_iou(boxes[i], boxes[best]) < 0.5 for i in keep if i != best)
        if turned:
            mask = detection_mask(out, best, (image.shape[1], image.shape[0])).rot90(-1)
        else:
            mask = detection_mask(out, best, image.shape[:2])
        if self.refine_margin > 0:  # in detector pixels: the frame's are 1 / factor times
            factor = self.factor or self.default_factor(image)
            mask = refined_mask(image, mask, self.refine_margin / factor)
        mask = mask.tight()
        # the larva's box is its mask's (the redrawn edge may reach past the detector's box)
        box = mask.box()
        return mask, float(scores[best]), boxes[best] if box is None else box, others


class ClassicalSegmenter:
    """The classical segmenter on full frames: blur, Otsu, largest component (the others of
    some size are counted as other bright objects)."""

    def reset(self, sample: list[np.ndarray] = ()) -> None:
        """Nothing to forget or measure: every frame is segmented on its own, at full size."""

    def __call__(self, images: list[np.ndarray]):
        results = []
        for image in images:
            full, others = classical_segment(image)
            mask = FrameMask.from_full(full)
            results.append(None if not mask.area else (mask, 1.0, mask.box(), others))
        return results


def load_segmenter(folder: Path, device: str, params: Params):
    """The segmenter a `segmenter` artifact holds (see train-segmenter)."""
    info_path = folder / training.MODEL_FILE
    if not info_path.is_file():
        raise InputError(info_path, "missing (the `segmenter` artifact of train-segmenter)")
    info = json.loads(info_path.read_text())
    if info["method"] == "classical":
        return ClassicalSegmenter(), info
    segmenter = MaskRCNNSegmenter.load(
        folder / training.CHECKPOINT,
        device,
        params.score_threshold,
        params.refine_margin,
        params.cpu_precision,
        params.track_margin,
        params.turn_test,
    )
    return segmenter, info


def read_frames(folder: Path, files: list[str]) -> list[np.ndarray]:
    """The stored gray frames `files` of `folder`; InputError naming one that cannot be read."""
    images = []
    for file in files:
        image = cv2.imread(str(folder / file), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise InputError(folder / file, "cannot read the stored frame")
        images.append(image)
    return images


def prefetched(folder: Path, batches: list[list[str]]):
    """Each batch of frames, read while the batch before is segmented: a PNG's decoding
    (41 ms at 2,000 x 2,000 px) runs in a thread (OpenCV releases the GIL) on the core the
    detector leaves idle between its multi-threaded layers and during the mask's steps."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(read_frames, folder, batches[0]) if batches else None
        for k in range(len(batches)):
            images = pending.result()
            if k + 1 < len(batches):
                pending = pool.submit(read_frames, folder, batches[k + 1])
            yield images


def segment_video(
    frames_dir: Path, clips_dir: Path, out: Path, segmenter, params: Params, progress
):
    """Segment one video's kept frames in clips; writes segments.csv and masks/."""
    todo = clip_frames(frames_dir, clips_dir)
    (out / MASKS).mkdir()
    segmenter.reset(read_frames(frames_dir, list(todo["file"].iloc[sample_frames(len(todo))])))
    rows = []
    starts = range(0, len(todo), params.batch_size)
    batches = [list(todo["file"].iloc[start : start + params.batch_size]) for start in starts]
    images = prefetched(frames_dir, batches)
    for start in progress(starts):
        chunk = todo.iloc[start : start + params.batch_size]
        for row, found in zip(chunk.itertuples(index=False), segmenter(next(images)), strict=True):
            axis = found[0].axis() if found is not None else None
            if found is None or axis is None:
                rows.append((row.frame, row.source_frame, "missing", *[np.nan] * 10, 0))
                continue
            mask, score, box, others = found
            (cx, cy), angle, length = axis
            x0, y0 = int(np.floor(box[0])), int(np.floor(box[1]))
            x1, y1 = int(np.ceil(box[2])), int(np.ceil(box[3]))
            x0, y0 = max(x0, 0), max(y0, 0)
            cv2.imwrite(
                str(out / MASKS / f"{int(row.frame):06d}.png"),
                mask.window(x0, y0, x1, y1).astype(np.uint8) * 255,
            )
            rows.append(
                (
                    row.frame,
                    row.source_frame,
                    "ok",
                    score,
                    x0,
                    y0,
                    x1,
                    y1,
                    mask.area,
                    cx,
                    cy,
                    angle,
                    length,
                    others,
                )
            )
    table = pd.DataFrame(rows, columns=COLUMNS)
    table.to_csv(out / SEGMENTS_FILE, index=False)
    return table
