"""labelme JSON of the 22 larva keypoints: the one module that writes and reads it.

One JSON file per image, as labelme itself saves it (written through `labelme.LabelFile`, so
the files open in the labelme GUI): one "point" shape per keypoint, labelled with
stages.common.skeleton.KEYPOINT_NAMES; a keypoint without a shape is missing (NaN when read back).
Optionally one "polygon" shape labelled `body`: the body outline, where a person drew one (the
segmenter then learns that mask instead of the outline through the keypoints).
Annotations made by a program (the simulated annotator) carry the image-level flag
`simulated: true` and a top-level "description" saying who made them, so they are never
mistaken for a person's work. Image-level flags a person can tick in labelme (such as
`reviewed`, on exported rounds) are kept as they are.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from labelme import LabelFile

from pipeline.errors import InputError
from stages.common.skeleton import KEYPOINT_NAMES, N_KEYPOINTS

SIMULATED_FLAG = "simulated"
#: The label of the optional body outline polygon.
BODY_LABEL = "body"
_INDEX = {name: i for i, name in enumerate(KEYPOINT_NAMES)}
_FLOAT32_MAX = float(np.finfo(np.float32).max)


@dataclass(frozen=True)
class Annotation:
    """One labelme file read back: keypoints (22, 2) float32 pixels, NaN where not clicked."""

    path: Path
    image_path: str  # as written in the file, relative to the JSON's folder
    width: int
    height: int
    keypoints: np.ndarray
    simulated: bool
    description: str = ""
    flags: dict[str, bool] = field(default_factory=dict)
    polygon: np.ndarray | None = None  # (P, 2) body outline drawn by a person, if any


def write_annotation(
    json_path: str | Path,
    image_path: str | Path,
    keypoints: np.ndarray,
    width: int,
    height: int,
    simulated: bool = False,
    description: str = "",
    flags: dict[str, bool] | None = None,
) -> Path:
    """Write one labelme JSON file; NaN keypoints are left out (labelme has no 'missing' point).
    `flags` are image-level flags shown as check boxes in labelme (`simulated` is added for a
    program's annotations).

    image_path is stored relative to the JSON's folder (labelme resolves it that way); the image
    itself is not embedded (imageData null), so the file stays small and the frame is not copied.
    """
    json_path = Path(json_path)
    keypoints = np.asarray(keypoints, dtype=np.float64)
    if keypoints.shape != (N_KEYPOINTS, 2):
        raise ValueError(f"expected keypoints of shape ({N_KEYPOINTS}, 2), got {keypoints.shape}")
    rel_image = Path(image_path)
    if rel_image.is_absolute():
        rel_image = Path(os.path.relpath(rel_image, json_path.parent))
    shapes = [
        {
            "label": name,
            "points": [[float(x), float(y)]],
            "group_id": None,
            "description": "",
            "shape_type": "point",
            "flags": {},
            "mask": None,
        }
        for name, (x, y) in zip(KEYPOINT_NAMES, keypoints, strict=True)
        if np.isfinite(x) and np.isfinite(y)
    ]
    flags = {**(flags or {}), **({SIMULATED_FLAG: True} if simulated else {})}
    other = {"description": description} if description else {}
    json_path.parent.mkdir(parents=True, exist_ok=True)
    # Positional arguments: labelme 5.x names them imagePath/otherData, 6.x image_path/other_data.
    LabelFile().save(
        str(json_path), shapes, rel_image.as_posix(), height, width, None, other, flags
    )
    return json_path


def read_annotation(json_path: str | Path) -> Annotation:
    """Read one labelme file of the 22 keypoints; InputError naming the file if it is not one.

    Read as plain JSON (not through LabelFile, which also decodes the image) so that a file can be
    checked without its frame at hand; an embedded image (imageData, when labelme was run
    without --nodata) is not decoded. Unknown labels, non-point shapes for a keypoint label, or a
    keypoint clicked twice are errors: they mean the file does not follow annotations/labels.txt.
    """
    json_path = Path(json_path)
    try:
        # utf-8-sig: some editors save JSON with a byte-order mark, which plain utf-8 refuses
        raw = json.loads(json_path.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(json_path, f"not a readable labelme JSON file: {exc}") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("shapes"), list):
        raise InputError(json_path, "not a labelme file: no 'shapes' list")
    for key in ("imagePath", "imageWidth", "imageHeight"):
        if key not in raw:
            raise InputError(json_path, f"not a labelme file: no {key!r}")
    if not isinstance(raw["imagePath"], str):
        raise InputError(json_path, f"imagePath must be a file name, got {raw['imagePath']!r}")
    flags = raw.get("flags") or {}
    if not isinstance(flags, dict):
        raise InputError(json_path, f"flags must be an object of check boxes, got {flags!r}")
    for key in ("imageWidth", "imageHeight"):
        value = raw[key]
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise InputError(json_path, f"{key} must be a whole number of pixels, got {value!r}")
    keypoints = np.full((N_KEYPOINTS, 2), np.nan, dtype=np.float32)
    polygon = None
    for shape in raw["shapes"]:
        if not isinstance(shape, dict):
            raise InputError(json_path, "not a labelme file: a shape is not an object")
        label = shape.get("label")
        if not isinstance(label, str):
            raise InputError(json_path, f"a shape's label must be a name, got {label!r}")
        points = shape.get("points")
        if not isinstance(points, list) or not all(_is_point(p) for p in points):
            raise InputError(json_path, f"label {label!r}: points must be [x, y] numbers")
        for point in points:
            # JSON's NaN, Infinity and 1e999 parse as floats; a point not seen is deleted,
            # never written as a number that is not one
            if not all(_storable(v) for v in point):
                raise InputError(
                    json_path,
                    f"label {label!r}: point {point} is not a finite position (NaN, "
                    "infinity or too large a number); delete a point that cannot be seen",
                )
        if label == BODY_LABEL:
            if shape.get("shape_type") != "polygon" or len(points) < 3:
                raise InputError(json_path, f"label {label!r} must be a polygon of 3+ points")
            if polygon is not None:
                raise InputError(json_path, f"label {label!r} appears twice")
            polygon = np.asarray(points, dtype=np.float32)
            continue
        if label not in _INDEX:
            raise InputError(
                json_path,
                f"unknown label {label!r} (expected one of the 22 keypoint names or "
                f"{BODY_LABEL!r}; see annotations/labels.txt)",
            )
        if shape.get("shape_type") != "point" or len(points) != 1:
            raise InputError(
                json_path,
                f"label {label!r} must be a single point shape, got a "
                f"{shape.get('shape_type')!r} of {len(points)} point(s)",
            )
        index = _INDEX[label]
        if np.isfinite(keypoints[index]).all():
            raise InputError(json_path, f"label {label!r} appears twice")
        keypoints[index] = points[0]
    flags = {str(k): bool(v) for k, v in flags.items()}
    return Annotation(
        path=json_path,
        image_path=str(raw["imagePath"]),
        width=int(raw["imageWidth"]),
        height=int(raw["imageHeight"]),
        keypoints=keypoints,
        simulated=flags.get(SIMULATED_FLAG, False),
        description=str(raw.get("description") or ""),
        flags=flags,
        polygon=polygon,
    )


def _storable(value: float | int) -> bool:
    """A coordinate that is a finite float32: JSON's NaN and Infinity are not, nor a number
    past float32's range (1e308 is infinity once stored, 10**400 no float at all)."""
    try:
        return math.isfinite(value) and abs(value) <= _FLOAT32_MAX
    except OverflowError:
        return False


def _is_point(point) -> bool:
    return (
        isinstance(point, list | tuple)
        and len(point) == 2
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in point)
    )
