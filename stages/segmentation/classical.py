"""The classical segmenter: blur, Otsu threshold, largest connected component, holes filled.

The baseline every learned segmenter is judged against, the fallback for a first round with no
trained model, and the simulator's measure of how hard its frames are (simulate.classical_iou).
On clean frames (a bright larva on a black field) it is hard to beat; every nuisance of a real
dish (uneven light, debris, a dim body) pulls it off.
"""

from __future__ import annotations

import cv2
import numpy as np

from stages.segmentation.mask import FrameMask

#: A bright object beside the largest counts as another object from this share of its area up
#: (debris, a food clump); smaller specks are the camera's noise crossing the threshold.
OTHER_MIN_AREA = 0.1


def classical_mask(image: np.ndarray, blur_sigma_px: float = 1.0) -> np.ndarray:
    """Boolean mask (H, W) of the largest bright object of a grayscale frame; all False when
    the frame is flat (no object to find)."""
    return classical_segment(image, blur_sigma_px)[0]


def classical_segment(
    image: np.ndarray, blur_sigma_px: float = 1.0, near: np.ndarray | None = None
) -> tuple[np.ndarray, int]:
    """(mask of the largest bright object, number of other bright objects of at least
    OTHER_MIN_AREA of its area) of a grayscale frame; (all False, 0) when the frame is flat.
    With `near` (a mask), the object chosen is the one overlapping it most, not the largest."""
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    smooth = image.astype(np.float32)
    if blur_sigma_px > 0:
        smooth = cv2.GaussianBlur(smooth, (0, 0), blur_sigma_px)
    low, high = float(smooth.min()), float(smooth.max())
    if high - low < 1e-6:
        return np.zeros(image.shape, bool), 0
    # OpenCV's Otsu works on 8 bits: the blurred frame is spread over 0..255 first (for an
    # 8-bit frame that is at most a stretch, so no level is merged with another).
    levels = np.round((smooth - low) * (255.0 / (high - low))).astype(np.uint8)
    _, foreground = cv2.threshold(levels, 0, 1, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(foreground, connectivity=8)
    if count < 2:
        return np.zeros(image.shape, bool), 0
    areas = stats[1:, cv2.CC_STAT_AREA]
    largest = 1 + int(np.argmax(areas))
    if near is not None:
        overlap = np.bincount(labels[near], minlength=count)[1:]
        if overlap.any():
            largest = 1 + int(np.argmax(overlap))
    others = int((areas >= OTHER_MIN_AREA * areas.max()).sum()) - 1
    # Holes filled: the outer contour of the component, drawn filled.
    contours, _ = cv2.findContours(
        (labels == largest).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
    )
    mask = np.zeros(image.shape, np.uint8)
    cv2.drawContours(mask, contours, -1, 1, thickness=cv2.FILLED)
    return mask.astype(bool), others


#: A refined mask whose area is off the detector's by more than this share is not trusted: the
#: detector's own mask is kept (a dim body, or a bright object inside the margin).
REFINE_AREA_TOLERANCE = 0.3


def refined_mask(image: np.ndarray, mask: FrameMask, margin_px: float) -> FrameMask:
    """A detector's mask with its boundary redrawn at full resolution: the classical segmenter
    run only on the pixels within `margin_px` of the mask (everything else set to black), the
    mask's pixels deeper inside than that kept.

    The detector says where the larva is, and is not fooled by debris, the rim or a food clump
    elsewhere in the dish; inside that neighbourhood the larva is the one bright object, and
    the threshold draws its edge to the pixel, which the mask head (a 28 x 28 grid over the box,
    from features at a quarter of the reduced frame) cannot. The work is done on the mask's
    patch widened by the margin, never on the whole frame."""
    margin = int(np.ceil(margin_px))
    mask = mask.tight()
    if margin < 1 or not mask.area:
        return mask
    height, width = mask.shape
    h, w = mask.patch.shape
    y0, x0 = max(mask.y0 - margin, 0), max(mask.x0 - margin, 0)
    y1, x1 = min(mask.y0 + h + margin, height), min(mask.x0 + w + margin, width)
    inside = np.zeros((y1 - y0, x1 - x0), np.uint8)
    inside[mask.y0 - y0 : mask.y0 - y0 + h, mask.x0 - x0 : mask.x0 - x0 + w] = mask.patch
    square = np.ones((2 * margin + 1,) * 2, np.uint8)
    near = cv2.dilate(inside, square) > 0
    # the bright object the detector's mask covers most: a food clump or debris reaching into
    # the margin may be larger, and must not take the larva's place
    found = classical_segment(np.where(near, image[y0:y1, x0:x1], 0), near=inside > 0)[0]
    # The threshold moves the edge by at most the margin, out or in: the detector's mask deeper
    # than the margin inside its edge stays larva. One threshold for the whole neighbourhood
    # cuts a dim part of the body off otherwise: a real larva's front end, dimmer than its
    # tail (its GCaMP signal), fell below it, and the 40 real frames' mask IoU against the
    # authors' outline was 0.78; 0.91 with the core kept (the simulated test larva 0.934 ->
    # 0.936; the detector's mask alone 0.86 and 0.885).
    found = (found & near) | (cv2.erode(inside, square) > 0)
    if abs(found.sum() / mask.area - 1.0) > REFINE_AREA_TOLERANCE:
        return mask
    return FrameMask(found, int(x0), int(y0), mask.shape)


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
