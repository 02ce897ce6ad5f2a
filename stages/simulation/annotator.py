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
import pandas as pd

from pipeline.errors import DlposeError
from stages.common.skeleton import N_KEYPOINTS, PAIRS, body_length
from stages.formats import posetable, rounds
from stages.formats.labelme import write_annotation
from stages.formats.truth import load_truth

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


def simulated_labels(
    picks: pd.DataFrame, truth_root: Path, rng: np.random.Generator, round_: int
) -> pd.DataFrame:
    """Annotation-table rows for frames (video, source_frame, frame) that the simulated
    annotator labelled from the truth (its click noise and slips), as of round `round_`."""
    truths, rows = {}, []
    for row in picks.itertuples(index=False):
        if row.video not in truths:
            truths[row.video] = load_truth(Path(truth_root) / row.video)
        truth = truths[row.video]
        clicked, _ = click(truth.keypoints[int(row.source_frame)], (truth.width, truth.height), rng)
        rows.append(
            {
                "video": row.video,
                "source_frame": int(row.source_frame),
                "frame": int(row.frame),
                "round": round_,
                **dict(zip(posetable.COORD_COLUMNS, clicked.ravel(), strict=True)),
                "polygon": "",
                "annotator": "simulated",
                "file": "",
                "file_sha256": "",
                "imported_at": "",
                "superseded": 0,
            }
        )
    return pd.DataFrame(rows)


SLIPS_FILE = "simulated_slips.csv"  # what the simulated annotator got wrong, per round


# --- the simulated annotator (demo) ----------------------------------------------------------
def simulated_slips(root: Path) -> pd.DataFrame:
    """Every round's simulated_slips.csv: round, file (round_NN/x.json), kind, keypoints."""
    parts = [
        pd.read_csv(folder / SLIPS_FILE, dtype={"file": str, "kind": str, "keypoints": str})
        for _, folder in rounds.round_folders(root)
        if (folder / SLIPS_FILE).is_file()
    ]
    return (
        pd.concat(parts, ignore_index=True)
        if parts
        else pd.DataFrame(columns=["round", "file", "kind", "keypoints"])
    )


def simulate_round(
    round_: rounds.Round,
    truth_root: Path,
    seed: int,
    settings: AnnotatorSettings | None = None,
) -> int:
    """Annotate the pending frames of a round as the simulated person: labelme files from the
    truth with click noise and slips (flagged simulated), and the slips in simulated_slips.csv.
    Each frame draws from its own random stream, so an interrupted round finishes the same.
    Returns the number of files written; refuses a round holding a person's files."""
    people = round_.saved_by_a_person()
    if people:
        raise DlposeError(
            f"{round_.folder}: holds {len(people)} file(s) a person saved; the simulated "
            "annotator leaves it alone"
        )
    truths: dict = {}
    written, slips = 0, []
    for frame in round_.frames:
        if frame.video not in truths:
            truths[frame.video] = load_truth(truth_root / frame.video)
        truth = truths[frame.video].keypoints[frame.source_frame]
        code = [seed, round_.number, frame.source_frame, *map(ord, frame.video)]
        rng = np.random.default_rng(code)
        clicked, made = click(
            truth, (frame.width, frame.height), rng, settings or AnnotatorSettings()
        )
        relative = f"{round_.folder.name}/{frame.json}"
        slips += [(round_.number, relative, kind, " ".join(map(str, k))) for kind, k in made]
        if round_.state(frame) == "pending":
            write_annotation(
                round_.folder / frame.json,
                frame.image,
                clicked,
                frame.width,
                frame.height,
                simulated=True,
                description=DESCRIPTION,
                flags={rounds.REVIEWED_FLAG: True},
            )
            written += 1
    table = pd.DataFrame(slips, columns=["round", "file", "kind", "keypoints"])
    table.to_csv(round_.folder / SLIPS_FILE, index=False)
    return written
