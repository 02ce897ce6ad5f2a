"""The 22-keypoint larva skeleton and the body geometry every stage uses.

Keypoint order follows the contour (see shared/spec/path2pose.md): 0 = tail, 1..10 = one
side from tail to head, 11 = head, 12..21 = the other side from head to tail. The pairs
(i, 22 - i) for i = 1..10 sit across the body from each other. This is also the contour order
of the real larvaworld tracks, so their poses need no reordering.

Every function is vectorized over leading axes: a pose array has shape (..., 22, 2), in pixels
(x right, y down) or any other unit; NaN marks a missing coordinate and propagates.
"""

from __future__ import annotations

import cv2
import numpy as np

N_KEYPOINTS = 22
N_CENTERLINE = 12
N_SEGMENTS = 11
TAIL = 0
HEAD = 11

#: Across-body pairs (i, 22 - i): left/right contour points at the same body position.
PAIRS = np.array([(i, N_KEYPOINTS - i) for i in range(1, 11)], dtype=np.intp)

#: Keypoint order after a left-right mirror: each side's points take the other side's labels
#: (`kp[MIRROR]`).
MIRROR = np.arange(N_KEYPOINTS)
MIRROR[PAIRS[:, 0]], MIRROR[PAIRS[:, 1]] = PAIRS[:, 1], PAIRS[:, 0]

#: Keypoint order of a head/tail swap that keeps the clockwise order (`kp[HEAD_TAIL_SWAP]`):
#: what a model that takes the body for turned by 180 degrees outputs.
HEAD_TAIL_SWAP = (np.arange(N_KEYPOINTS) + HEAD) % N_KEYPOINTS

#: The 2 x 11 grid of the discriminator and classifier (paper Fig. 2): row A holds keypoints
#: 0..10, row B keypoints 21, 20, ..., 11, so each column holds points close on the body.
GRID_INDEX = np.array([list(range(0, 11)), list(range(21, 10, -1))], dtype=np.intp)

#: Keypoint names for annotation tools (labelme labels), in index order.
KEYPOINT_NAMES = (
    "tail",
    *(f"side_a_{i:02d}" for i in range(1, 11)),
    "head",
    *(f"side_b_{i:02d}" for i in range(10, 0, -1)),
)


def _check(kp: np.ndarray) -> np.ndarray:
    kp = np.asarray(kp)
    if not np.issubdtype(kp.dtype, np.floating):
        kp = kp.astype(np.float64)
    if kp.ndim < 2 or kp.shape[-2:] != (N_KEYPOINTS, 2):
        raise ValueError(f"expected poses of shape (..., {N_KEYPOINTS}, 2), got {kp.shape}")
    return kp


def centerline(kp: np.ndarray) -> np.ndarray:
    """The 12 centerline nodes (..., 12, 2): tail, midpoints of the 10 pairs, head."""
    kp = _check(kp)
    mids = 0.5 * (kp[..., PAIRS[:, 0], :] + kp[..., PAIRS[:, 1], :])
    return np.concatenate([kp[..., TAIL : TAIL + 1, :], mids, kp[..., HEAD : HEAD + 1, :]], axis=-2)


def segment_vectors(kp: np.ndarray) -> np.ndarray:
    """The 11 centerline pieces as vectors (..., 11, 2), tail to head (segment 1 = tail end)."""
    return np.diff(centerline(kp), axis=-2)


def segment_lengths(kp: np.ndarray) -> np.ndarray:
    """Lengths of the 11 body segments (..., 11), tail to head."""
    return np.linalg.norm(segment_vectors(kp), axis=-1)


def body_length(kp: np.ndarray) -> np.ndarray:
    """Body length L (...): the sum of the 11 centerline segment lengths."""
    return segment_lengths(kp).sum(axis=-1)


def joint_angles(kp: np.ndarray) -> np.ndarray:
    """The 10 signed angles (radians, in (-pi, pi]) between adjacent centerline segments.

    Angle k is the turn from segment k to segment k+1 (tail to head); 0 for a straight body.
    The sign follows the image axes (x right, y down): positive turns clockwise on screen.
    """
    v = segment_vectors(kp)
    a, b = v[..., :-1, :], v[..., 1:, :]
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    dot = (a * b).sum(axis=-1)
    return np.arctan2(cross, dot)


def widths(kp: np.ndarray) -> np.ndarray:
    """Body width at the 10 pair positions (..., 10), tail to head."""
    kp = _check(kp)
    return np.linalg.norm(kp[..., PAIRS[:, 0], :] - kp[..., PAIRS[:, 1], :], axis=-1)


def to_grid(kp: np.ndarray) -> np.ndarray:
    """Arrange poses (..., 22, 2) on the 2 x 11 grid (..., 2, 11, 2) (see GRID_INDEX)."""
    kp = _check(kp)
    return kp[..., GRID_INDEX, :]


def from_grid(grid: np.ndarray) -> np.ndarray:
    """Inverse of to_grid: (..., 2, 11, 2) back to (..., 22, 2)."""
    grid = np.asarray(grid)
    if grid.shape[-3:] != (2, 11, 2):
        raise ValueError(f"expected a grid of shape (..., 2, 11, 2), got {grid.shape}")
    out = np.empty((*grid.shape[:-3], N_KEYPOINTS, 2), dtype=grid.dtype)
    out[..., GRID_INDEX.ravel(), :] = grid.reshape((*grid.shape[:-3], N_KEYPOINTS, 2))
    return out


def nmpjpe(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """NMPJPE per pose (...): mean keypoint distance divided by the true body length.

    (paper 2.1.5: (1 / (N L)) * sum_i ||p_est(i) - p_true(i)||_2, L from the reference pose.)
    """
    estimate, truth = _check(estimate), _check(truth)
    err = np.linalg.norm(estimate - truth, axis=-1).mean(axis=-1)
    return err / body_length(truth)


def contour_from_centerline(nodes: np.ndarray, half_widths: np.ndarray) -> np.ndarray:
    """Build the 22 keypoints from 12 centerline nodes (..., 12, 2) and 10 half widths (..., 10).

    Inner node k (1..10) is offset by +/- half_widths[k-1] along the local normal (the bisector
    of the adjacent segment directions): side A (keypoints 1..10) to the left of the tail->head
    direction in image coordinates, side B (keypoints 21..12) to the right. The inverse of
    centerline() for the inner nodes: midpoints of the pairs are the nodes again.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    half_widths = np.asarray(half_widths, dtype=np.float64)
    if nodes.shape[-2:] != (N_CENTERLINE, 2) or half_widths.shape[-1] != 10:
        raise ValueError(
            f"expected nodes (..., 12, 2) and half widths (..., 10), got {nodes.shape} and "
            f"{half_widths.shape}"
        )
    tangent = nodes[..., 2:, :] - nodes[..., :-2, :]
    tangent /= np.maximum(np.linalg.norm(tangent, axis=-1, keepdims=True), 1e-12)
    # Rotate the tangent by -90 degrees on screen (x right, y down): (tx, ty) -> (ty, -tx).
    normal = np.stack([tangent[..., 1], -tangent[..., 0]], axis=-1)
    offset = normal * half_widths[..., None]
    inner = nodes[..., 1:-1, :]
    kp = np.empty((*nodes.shape[:-2], N_KEYPOINTS, 2), dtype=np.float64)
    kp[..., TAIL, :] = nodes[..., 0, :]
    kp[..., HEAD, :] = nodes[..., -1, :]
    kp[..., PAIRS[:, 0], :] = inner + offset
    kp[..., PAIRS[:, 1], :] = inner - offset
    return kp


# --- the body outline and mask ---------------------------------------------------------------
#: Points per keypoint-to-keypoint span of the outline: 6 keeps the curve smooth at 2000 px.
OUTLINE_STEPS = 6

# The outline runs head -> side B -> tail -> side A -> head, as an open chain that starts and
# ends at the head: the chain's ends make a corner (the pointed head), while the tail is an
# inner point of the chain and gets a smooth, rounded cap.
_OUTLINE_ORDER = np.array([HEAD, *range(HEAD + 1, N_KEYPOINTS), TAIL, *range(1, HEAD), HEAD])


def catmull_rom(points: np.ndarray, steps: int) -> np.ndarray:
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


def body_outline(keypoints: np.ndarray) -> np.ndarray:
    """The closed body outline (..., P, 2) through the 22 keypoints, P = 22 * OUTLINE_STEPS: a
    smooth curve (Catmull-Rom), rounded at the tail, with a corner at the pointed head.

    Keypoint k lies on the outline exactly (the curve interpolates its points). The last point
    (the head again) is dropped, so the polygon is closed implicitly. The starting point is the
    head. This is the mask the segmenter learns from an annotation's keypoints, and the
    outline the simulator draws.
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.shape[-2:] != (N_KEYPOINTS, 2):
        raise ValueError(f"expected keypoints of shape (..., {N_KEYPOINTS}, 2), got {kp.shape}")
    return catmull_rom(kp[..., _OUTLINE_ORDER, :], OUTLINE_STEPS)[..., :-1, :]


def body_mask(keypoints: np.ndarray, height: int, width: int) -> np.ndarray:
    """Boolean mask (height, width) of one pose's body outline (pixel centres inside)."""
    return polygon_mask(body_outline(np.asarray(keypoints, np.float64)), height, width)


def polygon_mask(polygon: np.ndarray, height: int, width: int) -> np.ndarray:
    """Boolean mask (height, width) of a polygon (P, 2) in pixels, at 1/16 px vertex precision."""

    mask = np.zeros((height, width), np.uint8)
    shift = 4
    poly = np.round(np.asarray(polygon, np.float64) * (1 << shift)).astype(np.int32)
    cv2.fillPoly(mask, [poly], 1, lineType=cv2.LINE_8, shift=shift)
    return mask.astype(bool)


def nmpjpe_of(estimate: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The paper's NMPJPE of each pose (n,): mean error over the annotated keypoints divided by
    the reference's body length (poses with a keypoint not annotated use the others; the body
    length needs them all, so those poses get the median length of the others)."""
    err = np.linalg.norm(estimate - reference, axis=-1)
    length = body_length(reference)
    fallback = np.nanmedian(length) if np.isfinite(length).any() else np.nan
    length = np.where(np.isfinite(length), length, fallback)
    return np.nanmean(err, axis=-1) / length


#: Exact quarter-turn matrices, counterclockwise in the array's (x, y) axes: (x, y) -> R (x, y).
#: Integers, so a rotated window is the original with swapped and negated coordinates, exactly.
QUARTER_TURNS = {
    0: np.array([[1, 0], [0, 1]]),
    90: np.array([[0, -1], [1, 0]]),
    180: np.array([[-1, 0], [0, -1]]),
    270: np.array([[0, 1], [-1, 0]]),
}


def rotate(windows: np.ndarray, degrees: int) -> np.ndarray:
    """Windows (..., 2) turned by a quarter-turn multiple about the origin, exactly."""
    return windows @ QUARTER_TURNS[degrees].T.astype(windows.dtype)
