"""A larva's mask held as the patch of the frame it lies in.

At the paper's 2,000 x 2,000 px a full-frame boolean array is 4 MB, and every pass over it
(thresholding the pasted probabilities, the classical redraw's dilation, the pixels for the
body axis, the box) costs several milliseconds, most of a frame's budget, while the larva
covers a few percent of it. So the segmenter's steps work on the patch around the larva; a
full-frame array is made only where a caller asks for one (scoring, tests).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.formats.crops import body_axis


@dataclass(frozen=True)
class FrameMask:
    """A boolean mask of a frame of `shape` (h, w): `patch` covers rows y0.. and columns x0..;
    every pixel outside it is False."""

    patch: np.ndarray
    x0: int
    y0: int
    shape: tuple[int, int]

    @classmethod
    def from_full(cls, mask: np.ndarray) -> FrameMask:
        """The patch of a full-frame mask that holds its True pixels (all of it when empty)."""
        rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
        shape = (int(mask.shape[0]), int(mask.shape[1]))
        if not len(rows):
            return cls(np.zeros((0, 0), bool), 0, 0, shape)
        y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        return cls(mask[y0:y1, x0:x1].astype(bool), int(x0), int(y0), shape)

    def tight(self) -> FrameMask:
        """The same mask with its patch cut to its True pixels."""
        inner = FrameMask.from_full(self.patch)
        return FrameMask(inner.patch, self.x0 + inner.x0, self.y0 + inner.y0, self.shape)

    def window(self, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """The mask over columns x0..x1 and rows y0..y1 of the frame (clipped to it)."""
        height, width = self.shape
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
        out = np.zeros((max(y1 - y0, 0), max(x1 - x0, 0)), bool)
        h, w = self.patch.shape
        # the overlap of the window and the patch, in frame pixels
        top, left = max(y0, self.y0), max(x0, self.x0)
        bottom, right = min(y1, self.y0 + h), min(x1, self.x0 + w)
        if bottom > top and right > left:
            out[top - y0 : bottom - y0, left - x0 : right - x0] = self.patch[
                top - self.y0 : bottom - self.y0, left - self.x0 : right - self.x0
            ]
        return out

    def full(self) -> np.ndarray:
        """The mask as a full-frame (h, w) boolean array."""
        return self.window(0, 0, *self.shape[::-1])

    @property
    def area(self) -> int:
        return int(self.patch.sum())

    def share_inside(self, other: FrameMask) -> float:
        """The share of this mask's pixels that `other` covers too (0 for an empty mask)."""
        h, w = self.patch.shape
        covered = other.window(self.x0, self.y0, self.x0 + w, self.y0 + h) & self.patch
        return float(covered.sum()) / self.area if self.area else 0.0

    def rot90(self, k: int = 1) -> FrameMask:
        """The same mask in the frame turned k quarters counter-clockwise, as np.rot90(frame, k)
        turns it: each quarter takes pixel (row r, column c) of a frame w wide to (w - 1 - c, r)."""
        mask = self
        for _ in range(k % 4):
            w = mask.patch.shape[1]
            x0, y0 = mask.y0, mask.shape[1] - mask.x0 - w
            mask = FrameMask(np.rot90(mask.patch), x0, y0, (mask.shape[1], mask.shape[0]))
        return mask

    def box(self) -> np.ndarray | None:
        """x0, y0, x1, y1 of its True pixels (pixel i spans [i, i + 1)); None when empty."""
        inner = self.tight()
        if not inner.area:
            return None
        h, w = inner.patch.shape
        return np.array([inner.x0, inner.y0, inner.x0 + w, inner.y0 + h], np.float64)

    def axis(self) -> tuple[np.ndarray, float, float] | None:
        """crop.body_axis of the mask, in frame pixels."""
        found = body_axis(self.patch)
        if found is None:
            return None
        centre, angle, length = found
        return centre + np.array([self.x0, self.y0], np.float64), angle, length


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two boxes x0, y0, x1, y1."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0
