"""Poses read off a video's crops, and the crop cut again around the pose where the mask was off.

The crop stage centres and turns each crop on the segmenter's mask. Where the mask is wrong (a
food clump merged into it, the glow past a real larva's edge, an end cut off), the crop is off
the larva and can leave an end of it out: the pose read there is wrong at that end. The pose
knows better where the larva is. Its outline's centre and axis (the same `body_axis` the crop
stage takes of a mask) give the crop a right mask would have given; a frame whose pose lies more
than `recut_offset` body lengths off its crop's middle, or turned more than `recut_angle` degrees
off its axis, is cut again there, at the video's scale, and read again, up to `recut_passes`
times (estimate's settings). The new read is kept only where the model is at least as sure of it
(mean keypoint confidence), so a frame the mask got right keeps its pose.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from stages.common.skeleton import body_outline, polygon_mask
from stages.formats.crops import body_axis, crop_transform, to_frame, warp
from stages.keypoints.model import predict


def read_keypoints(model, cfg, crops: np.ndarray, device, settings):
    """Keypoints (n, 22, 2) in crop px and confidences (n, 22) of uint8 crops (n, h, w), read as
    `settings` (estimate's Params) say."""
    return predict(
        model,
        crops.astype(np.float32) / 255.0,
        cfg,
        device,
        settings.batch_size,
        flip_test=settings.flip_test,
        cpu_precision=settings.cpu_precision,
        turn_test=settings.turn_test,
    )


def pose_axis(pose: np.ndarray) -> tuple[np.ndarray, float] | None:
    """(centre, axis angle in degrees) of a pose's body outline (frame px), as body_axis reads a
    mask; None where the pose has a missing point."""
    if not np.isfinite(pose).all():
        return None
    outline = body_outline(pose)
    corner = np.floor(outline.min(axis=0)) - 1
    height, width = (np.ceil(outline.max(axis=0) - corner) + 2).astype(int)[::-1]
    axis = body_axis(polygon_mask(outline - corner, height, width))
    if axis is None:
        return None
    return axis[0] + corner, axis[1]


def crop_axis(affine: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, float]:
    """(centre, axis angle in degrees) in frame px of the crop `affine` cuts: its middle, and
    the direction its vertical comes from (crop_transform's inverse)."""
    height, width = size
    middle = to_frame(np.array([(width - 1) / 2, (height - 1) / 2]), affine)
    down = to_frame(np.array([(width - 1) / 2, height - 1.0]), affine) - middle
    return middle, float(np.degrees(np.arctan2(down[1], down[0])))


def axis_turn(a: float, b: float) -> float:
    """Degrees between two axis directions (an axis has no sign: 0-90)."""
    d = abs(a - b) % 180.0
    return min(d, 180.0 - d)


def recut(
    model,
    cfg,
    device,
    settings,
    poses: np.ndarray,
    conf: np.ndarray,
    affines: np.ndarray,
    image_of: Callable[[int], np.ndarray],
    scale: float,
    margin: float,
) -> int:
    """Cut again around the pose every crop its pose lies off (module docstring), read it, keep
    the surer read, as `settings` (estimate's Params: recut_passes, recut_offset, recut_angle)
    say. Updates poses (n, 22, 2) frame px, conf (n, 22) and affines (n, 2, 3) in
    place; image_of(i) is row i's frame; `scale` and `margin` are the video's crop scale and
    crop.margin. Returns how many frames took a recut read."""
    size = tuple(cfg.crop_size)
    length = size[0] / (margin * scale)  # the median body length video_scale fitted, frame px
    candidates = np.flatnonzero(np.isfinite(poses).all(axis=(1, 2)))
    taken: set[int] = set()
    for _ in range(settings.recut_passes):
        rows, cuts = [], []
        for i in candidates:
            target = pose_axis(poses[i])
            if target is None:
                continue
            middle, angle = crop_axis(affines[i], size)
            off = np.linalg.norm(target[0] - middle) / length
            if off > settings.recut_offset or axis_turn(target[1], angle) > settings.recut_angle:
                rows.append(i)
                cuts.append(crop_transform(target[0], target[1], scale, size))
        if not rows:
            break
        crops = np.stack([warp(image_of(i), a, size) for i, a in zip(rows, cuts, strict=True)])
        points, surety = read_keypoints(model, cfg, crops, device, settings)
        kept = []
        for i, cut, p, c in zip(rows, cuts, points, surety, strict=True):
            if c.mean() >= conf[i].mean():
                poses[i], conf[i], affines[i] = to_frame(p, cut), c, cut
                kept.append(i)
        taken.update(kept)
        candidates = np.asarray(kept, int)  # a read not taken would be cut the same way again
    return len(taken)
