"""The larvaworld drive: a real larva track (dish01) played back as an L1 larva in our dish.

The real tracks (stages/common/larvaworld.py) are third-instar larvae at 16 Hz, about 3.6 mm long,
crawling at about 1.4 strides/s. Played back here they are scaled to the L1 body length, slowed
to the L1 stride frequency (0.5 Hz, the procedural drive's), and interpolated to the video rate
with a monotone cubic (PCHIP, no overshoot), so real body shapes and real sequences of behaviour
reach the renderer. Only the centerline is taken from the track; the width is our body plan's,
so both drives look alike. The dishes the tracks come from are far larger than our 5 mm one: when
the body centre nears our wall, the rest of the track is turned little by little about the body
(at most STEER_RAD_S), so the larva turns along the wall; body shapes are untouched by this.

Behaviour labels come from the track's motion: forward or backward crawling (speed along the
body axis), casts (head bent > 20 deg, body not advancing), turns (the body axis turning), and
pauses. The real data hold few stills longer than 2 s, which the pipeline needs to cut clips, so
a few holds are inserted (the track's clock stops); in every pause the pose is frozen, so pauses
are exactly still, as in the procedural drive.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.ndimage import uniform_filter1d

from pipeline.errors import DlposeError
from stages.common.larvaworld import TRACK_FPS, LarvaworldUnavailable, load_tracks
from stages.common.skeleton import centerline
from stages.simulation.behaviour import BACK, PAUSE, RUN, SWEEP, TURN, Arena, Motion
from stages.simulation.body import BodyPlan, bulged_half_widths

L3_STRIDE_HZ = 1.42  # free L3 crawling (larvaworld)
L1_STRIDE_HZ = 0.5  # our L1 target, as in the procedural drive
SLOWDOWN = L3_STRIDE_HZ / L1_STRIDE_HZ
STEER_RAD_S = 0.6  # how fast the wall may turn the track (video time)
MAX_GAP = 8  # track frames (0.5 s) of missing tracking bridged by interpolation
HOLD_EVERY_S = (18.0, 35.0)  # an inserted still every 18-35 s of video...
HOLD_S = (2.3, 4.0)  # ...lasting 2.3-4 s


def _fill_gaps(nodes: np.ndarray) -> np.ndarray:
    """Bridge gaps of up to MAX_GAP frames by linear interpolation; longer ones stay NaN."""
    good = np.isfinite(nodes).all(axis=(1, 2))
    out = nodes.copy()
    idx = np.arange(len(nodes))
    bad = np.nonzero(~good)[0]
    if len(bad) == 0 or good.sum() < 2:
        return out
    # Runs of missing frames and their lengths.
    starts = bad[np.r_[True, np.diff(bad) > 1]]
    ends = bad[np.r_[np.diff(bad) > 1, True]]
    flat = nodes.reshape(len(nodes), -1)
    filled = np.stack([np.interp(idx, idx[good], flat[good, j]) for j in range(flat.shape[1])], 1)
    for s, e in zip(starts, ends, strict=True):
        if e - s + 1 <= MAX_GAP and s > 0 and e < len(nodes) - 1:
            out[s : e + 1] = filled[s : e + 1].reshape(-1, *nodes.shape[1:])
    return out


def _longest_valid(nodes: np.ndarray) -> tuple[int, int]:
    good = np.isfinite(nodes).all(axis=(1, 2)).astype(int)
    edges = np.diff(np.r_[0, good, 0])
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    k = int(np.argmax(ends - starts))
    return int(starts[k]), int(ends[k])


def _hold_mask(n: int, fps: float, rng: np.random.Generator) -> np.ndarray:
    hold = np.zeros(n, bool)
    t = rng.uniform(*HOLD_EVERY_S) * fps * 0.5
    while t < n:
        length = int(rng.uniform(*HOLD_S) * fps)
        hold[int(t) : int(t) + length] = True
        t += length + rng.uniform(*HOLD_EVERY_S) * fps
    return hold


def _rotate(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return v @ np.array([[c, s], [-s, c]])


def _classify(nodes: np.ndarray, fps: float, length: float) -> np.ndarray:
    """Behaviour per frame from the centerline motion (thresholds in body lengths and deg)."""
    center = nodes.mean(axis=1)
    axis = nodes[:, -1] - nodes[:, 0]
    axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-9)
    velocity = np.gradient(center, axis=0) * fps / length  # body lengths / s
    forward = uniform_filter1d((velocity * axis).sum(axis=1), int(0.5 * fps))
    heading = np.unwrap(np.arctan2(axis[:, 1], axis[:, 0]))
    turning = np.abs(uniform_filter1d(np.gradient(heading) * fps, int(0.5 * fps)))
    rear = nodes[:, 6] - nodes[:, 0]
    front = nodes[:, -1] - nodes[:, 6]
    cross = rear[:, 0] * front[:, 1] - rear[:, 1] * front[:, 0]
    bend = np.abs(np.degrees(np.arctan2(cross, (rear * front).sum(axis=1))))
    state = np.full(len(nodes), RUN, np.int8)
    slow = np.abs(forward) < 0.02
    state[forward < -0.01] = BACK
    state[slow & (bend > 20)] = SWEEP
    state[slow & (turning > np.deg2rad(15))] = TURN
    state[slow & (bend <= 20) & (turning <= np.deg2rad(5)) & (np.abs(forward) < 0.004)] = PAUSE
    return state


def playback_motion(
    plan: BodyPlan, arena: Arena, fps: float, n_frames: int, index: int, rng: np.random.Generator
) -> tuple[Motion, str]:
    """Motion of one video from dish01 track number `index` (cycling); returns (Motion, name)."""
    try:
        tracks = load_tracks("dish01")
    except LarvaworldUnavailable as exc:
        raise DlposeError(
            f"simulate: the larvaworld drive needs the larvaworld tracks: {exc}; "
            "use the procedural drive instead (--drive procedural, or simulate.drive=procedural)"
        ) from None
    track = tracks[index % len(tracks)]
    nodes_mm = _fill_gaps(centerline(track.keypoints.astype(np.float64)))
    first, last = _longest_valid(nodes_mm)
    nodes_mm = nodes_mm[first:last]
    scale = plan.length_px / float(np.median(body_length_from_nodes(nodes_mm)))

    # The track's clock: slowed down, stopped during inserted holds.
    hold = _hold_mask(n_frames, fps, rng)
    step = np.where(hold, 0.0, TRACK_FPS / (fps * SLOWDOWN))
    available = len(nodes_mm) - 1
    start = rng.uniform(0, max(0.0, available - step.sum()))
    clock = np.minimum(start + np.concatenate([[0.0], np.cumsum(step[:-1])]), available)
    track_t = np.arange(len(nodes_mm))
    shapes = PchipInterpolator(track_t, nodes_mm * scale, axis=0)(clock)  # (n, 12, 2) px

    # Place the track in our dish and turn it along the wall.
    center = np.asarray(arena.center)
    centroid = shapes.mean(axis=1)
    local = shapes - centroid[:, None, :]
    position = center + rng.uniform(-0.3, 0.3, 2) * arena.radius
    angle = rng.uniform(0, 2 * np.pi)
    nodes = np.empty_like(shapes)
    max_turn = STEER_RAD_S / fps
    for t in range(n_frames):
        nodes[t] = position + _rotate(local[t], angle)
        if t + 1 == n_frames:
            break
        move = _rotate(centroid[t + 1] - centroid[t], angle)
        rel = position - center
        dist = np.linalg.norm(rel)
        if dist > arena.radius - 0.2 * plan.length_px and move @ rel > 0:
            side = np.sign(rel[0] * move[1] - rel[1] * move[0]) or 1.0
            angle += side * max_turn
            move = _rotate(centroid[t + 1] - centroid[t], angle)
        position = position + move
        rel = position - center
        dist = np.linalg.norm(rel)
        if dist > arena.radius:  # hard wall: slide along it
            position = center + rel * (arena.radius / dist)

    state = _classify(nodes, fps, plan.length_px)
    state[hold] = PAUSE
    # Pauses are exactly still: freeze each pause at its first pose.
    pause = state == PAUSE
    starts = np.nonzero(pause & ~np.r_[False, pause[:-1]])[0]
    for s in starts:
        e = s
        while e + 1 < n_frames and pause[e + 1]:
            e += 1
        nodes[s : e + 1] = nodes[s]

    lengths = segment_lengths_from_nodes(nodes)
    rest = np.percentile(lengths, 90, axis=0)
    shortening = np.clip(1.0 - lengths / rest, 0.0, 1.0)
    motion = Motion(
        nodes=nodes,
        half_widths=bulged_half_widths(plan, shortening),
        shortening=shortening,
        state=state,
    )
    return motion, track.name


def segment_lengths_from_nodes(nodes: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(nodes, axis=-2), axis=-1)


def body_length_from_nodes(nodes: np.ndarray) -> np.ndarray:
    return segment_lengths_from_nodes(nodes).sum(axis=-1)
