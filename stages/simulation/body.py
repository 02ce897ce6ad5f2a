"""The larva body: rest geometry, the outline through the 22 keypoints, and the dense centerline.

A body is 12 centerline nodes (11 segments, tail to head) and a half width at the 10 inner nodes;
stages.skeleton.contour_from_centerline turns them into the 22 keypoints. The body *outline* the
renderer fills is a smooth curve through exactly those 22 points (Catmull-Rom), rounded at the
tail and with a corner at the head, so head and tail look different, as in real larvae. The
ground-truth mask is that outline, computed from the keypoints alone (`body_polygon`), so the
truth can never disagree with what was drawn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.skeleton import HEAD, N_KEYPOINTS, N_SEGMENTS, TAIL

#: Rest segment lengths as fractions of the body length, tail (A8/9) to head (T1 + head). The
#: abdominal segments are about equal; the head segment is longest because it ends in the
#: pointed tip (measured by eye on the real DLPose crop, shared/reference/).
REST_FRACTIONS = np.array([0.075, 0.09, 0.09, 0.09, 0.09, 0.09, 0.09, 0.09, 0.085, 0.08, 0.12])
REST_FRACTIONS = REST_FRACTIONS / REST_FRACTIONS.sum()

#: Half width at the 10 inner nodes relative to the widest point, tail to head: a spindle,
#: widest behind the middle, a blunt tail (still wide at node 1), a narrow head (node 10).
WIDTH_PROFILE = np.array([0.62, 0.83, 0.95, 1.0, 1.0, 0.96, 0.89, 0.79, 0.67, 0.52])

#: Points per keypoint-to-keypoint span of the outline: 6 keeps the curve smooth at 2000 px.
OUTLINE_STEPS = 6

# The outline runs head -> side B -> tail -> side A -> head, as an open chain that starts and
# ends at the head: the chain's ends make a corner (the pointed head), while the tail is an
# inner point of the chain and gets a smooth, rounded cap.
_OUTLINE_ORDER = np.array([HEAD, *range(HEAD + 1, N_KEYPOINTS), TAIL, *range(1, HEAD), HEAD])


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


def _catmull_rom(points: np.ndarray, steps: int) -> np.ndarray:
    """Uniform Catmull-Rom curve through points (..., N, 2), `steps` samples per span.

    Written out because no library here gives an interpolating spline with the end behaviour we
    need (a corner where the chain ends) vectorized over leading axes. The ends are extended by
    reflection, so the first and last spans leave their end points in a straight line. Returns
    (..., (N - 1) * steps + 1, 2); the input points are samples 0, steps, 2 * steps, ...
    """
    p = np.asarray(points, dtype=np.float64)
    first = 2 * p[..., :1, :] - p[..., 1:2, :]
    last = 2 * p[..., -1:, :] - p[..., -2:-1, :]
    ext = np.concatenate([first, p, last], axis=-2)
    p0, p1, p2, p3 = ext[..., :-3, :], ext[..., 1:-2, :], ext[..., 2:-1, :], ext[..., 3:, :]
    t = (np.arange(steps) / steps)[:, None]  # (steps, 1)
    t2, t3 = t * t, t * t * t
    # Standard Catmull-Rom basis (tension 0.5), evaluated for every span at once.
    curve = 0.5 * (
        2 * p1[..., None, :]
        + (p2 - p0)[..., None, :] * t
        + (2 * p0 - 5 * p1 + 4 * p2 - p3)[..., None, :] * t2
        + (3 * p1 - p0 - 3 * p2 + p3)[..., None, :] * t3
    )  # (..., N - 1, steps, 2)
    curve = curve.reshape((*curve.shape[:-3], -1, 2))
    return np.concatenate([curve, p[..., -1:, :]], axis=-2)


def outline(keypoints: np.ndarray) -> np.ndarray:
    """The closed body outline (..., P, 2) through the 22 keypoints, P = 22 * OUTLINE_STEPS.

    Keypoint k lies on the outline exactly (the curve interpolates its points). The last point
    (the head again) is dropped, so the polygon is closed implicitly.
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.shape[-2:] != (N_KEYPOINTS, 2):
        raise ValueError(f"expected keypoints of shape (..., {N_KEYPOINTS}, 2), got {kp.shape}")
    return _catmull_rom(kp[..., _OUTLINE_ORDER, :], OUTLINE_STEPS)[..., :-1, :]


def dense_centerline(nodes: np.ndarray, steps: int) -> np.ndarray:
    """A smooth curve through the 12 centerline nodes: (11 * steps + 1, 2), tail to head."""
    return _catmull_rom(nodes, steps)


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
