"""The simulated annotator: labelme files made from the ground truth, with a person's errors.

The refinement loop sends frames to a person to click the 22 keypoints in labelme. In the demo
this stand-in does it: it writes the true keypoints with click noise (Gaussian, s.d. about 1% of
the body length per coordinate) and, now and then, the slips people make: the two sides swapped
(every side-A label on side B and back), or one point dropped somewhere wrong. The files say
they are simulated (labelme flag `simulated`, and a description), and `annotate` returns every
slip, so tests and scoring know which labels are wrong.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.labelme_format import write_annotation
from stages.skeleton import N_KEYPOINTS, PAIRS, body_length

DESCRIPTION = "simulated annotation: ground truth + click noise + slips (dlpose annotator)"


@dataclass(frozen=True)
class AnnotatorSettings:
    click_noise: float = 0.01  # s.d. of a click per coordinate, in body lengths
    swap_rate: float = 0.02  # chance per frame that the two sides are swapped
    misplace_rate: float = 0.005  # chance per keypoint that it is put somewhere wrong
    misplace_distance: tuple[float, float] = (0.08, 0.25)  # how far, in body lengths


@dataclass(frozen=True)
class Slip:
    """One human slip: in which file, what kind ("swap_sides" or "misplaced"), which points."""

    json_path: Path
    kind: str
    keypoints: tuple[int, ...]


def _swap_sides(kp: np.ndarray) -> np.ndarray:
    out = kp.copy()
    out[PAIRS[:, 0]], out[PAIRS[:, 1]] = kp[PAIRS[:, 1]], kp[PAIRS[:, 0]]
    return out


def click(
    truth: np.ndarray,
    image_size: tuple[int, int],
    rng: np.random.Generator,
    settings: AnnotatorSettings = AnnotatorSettings(),
) -> tuple[np.ndarray, list[tuple[str, tuple[int, ...]]]]:
    """What the simulated person clicks for one true pose (22, 2) on an image of size (w, h):
    (clicked keypoints, slips as (kind, keypoints))."""
    truth = np.asarray(truth, dtype=np.float64)
    length = float(body_length(truth))
    clicked = truth + rng.normal(0.0, settings.click_noise * length, truth.shape)
    slips: list[tuple[str, tuple[int, ...]]] = []
    if rng.uniform() < settings.swap_rate:
        clicked = _swap_sides(clicked)
        slips.append(("swap_sides", tuple(int(i) for i in PAIRS.ravel())))
    wrong = np.nonzero(rng.uniform(size=N_KEYPOINTS) < settings.misplace_rate)[0]
    for i in wrong:
        angle = rng.uniform(0, 2 * np.pi)
        distance = rng.uniform(*settings.misplace_distance) * length
        clicked[i] += distance * np.array([np.cos(angle), np.sin(angle)])
    if len(wrong):
        slips.append(("misplaced", tuple(int(i) for i in wrong)))
    # A click lands on the image: clip to the pixel area.
    width, height = image_size
    clicked[:, 0] = np.clip(clicked[:, 0], 0, width - 1)
    clicked[:, 1] = np.clip(clicked[:, 1], 0, height - 1)
    return clicked, slips


def annotate(
    json_paths: Sequence[str | Path],
    image_paths: Sequence[str | Path],
    keypoints: np.ndarray,
    image_size: tuple[int, int],
    rng: np.random.Generator,
    settings: AnnotatorSettings = AnnotatorSettings(),
) -> list[Slip]:
    """Write one labelme file per frame; keypoints (n, 22, 2) true pixels; image_size (w, h).

    Returns the slips made (empty when all labels are right up to click noise).
    """
    keypoints = np.asarray(keypoints, dtype=np.float64)
    if keypoints.ndim != 3 or keypoints.shape[1:] != (N_KEYPOINTS, 2):
        raise ValueError(f"expected keypoints (n, {N_KEYPOINTS}, 2), got {keypoints.shape}")
    if not len(json_paths) == len(image_paths) == len(keypoints):
        raise ValueError("need one json path, one image path and one pose per frame")
    width, height = image_size
    found: list[Slip] = []
    for json_path, image_path, truth in zip(json_paths, image_paths, keypoints, strict=True):
        clicked, slips = click(truth, image_size, rng, settings)
        found += [Slip(Path(json_path), kind, points) for kind, points in slips]
        write_annotation(
            json_path, image_path, clicked, width, height, simulated=True, description=DESCRIPTION
        )
    return found
