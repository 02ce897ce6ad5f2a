"""The simulated larva's body: rest geometry and the dense centerline.

A body is 12 centerline nodes (11 segments, tail to head) and a half width at the 10 inner nodes;
stages.common.skeleton.contour_from_centerline turns them into the 22 keypoints. The body *outline*
the renderer fills is stages.common.skeleton.body_outline, a smooth curve through exactly those 22
points, rounded at the tail and with a corner at the head; the ground-truth mask is that outline,
computed from the keypoints alone (skeleton.body_mask), so the truth can never disagree with
what was drawn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.common.skeleton import N_SEGMENTS, catmull_rom

#: Rest segment lengths as fractions of the body length, tail (A8/9) to head (T1 + head). The
#: abdominal segments are about equal; the head segment is longest because it ends in the
#: pointed tip (measured by eye on the real DLPose crop, shared/reference/).
REST_FRACTIONS = np.array([0.075, 0.09, 0.09, 0.09, 0.09, 0.09, 0.09, 0.09, 0.085, 0.08, 0.12])
REST_FRACTIONS = REST_FRACTIONS / REST_FRACTIONS.sum()

#: Half width at the 10 inner nodes relative to the widest point, tail to head: a spindle,
#: widest behind the middle, a blunt tail (still wide at node 1), a narrow head (node 10).
WIDTH_PROFILE = np.array([0.62, 0.83, 0.95, 1.0, 1.0, 0.96, 0.89, 0.79, 0.67, 0.52])


@dataclass(frozen=True)
class BodyPlan:
    """One larva's rest geometry in pixels."""

    length_px: float
    rest_lengths: np.ndarray  # (11,) px, tail to head
    half_widths: np.ndarray  # (10,) px at the inner nodes

    @property
    def width_px(self) -> float:
        return float(2 * self.half_widths.max())


def make_body_plan(length_px: float, width_ratio: float) -> BodyPlan:
    """Rest geometry of a larva `length_px` long whose widest point is `width_ratio` of that."""
    return BodyPlan(
        length_px=float(length_px),
        rest_lengths=REST_FRACTIONS * length_px,
        half_widths=0.5 * width_ratio * length_px * WIDTH_PROFILE,
    )


def dense_centerline(nodes: np.ndarray, steps: int) -> np.ndarray:
    """A smooth curve through the 12 centerline nodes: (11 * steps + 1, 2), tail to head."""
    return catmull_rom(nodes, steps)


def bulged_half_widths(plan: BodyPlan, shortening: np.ndarray) -> np.ndarray:
    """Half widths (..., 10) at the inner nodes, widened where the segments beside them shorten.

    A contracting segment keeps its volume roughly, so it gets wider: half the relative
    shortening of the two segments that meet at a node, times 0.2, goes into its width (a guess
    that keeps the bulge as subtle as in the real crop).
    """
    shortening = np.asarray(shortening, dtype=np.float64)
    if shortening.shape[-1] != N_SEGMENTS:
        raise ValueError(f"expected shortening (..., {N_SEGMENTS}), got {shortening.shape}")
    around = 0.5 * (shortening[..., :-1] + shortening[..., 1:])
    return plan.half_widths * (1.0 + 0.2 * np.clip(around, 0.0, 1.0))
