"""The procedural drive: a behaviour state machine moving a peristaltic body inside the dish.

The body lies on a *trail*, a curve in the dish that the head lays down as it crawls (a
follow-the-leader model): every centerline node has a position along the trail, so bends made
by the head travel back along the body as it crawls, which is how larvae turn.

Forward runs are strides: per stride one contraction wave runs tail to head; each node moves
forward by the stride length S along the trail, in a smooth ramp lasting RAMP of the cycle,
starting at its segment's onset phase (Greaney 2026). While a node has moved and the one ahead of
it has not, the segment between them is shorter: it contracts. Nodes whose ramps are over or not
begun do not move: those segments anchor the body. S = 0.17 L with ramps of 0.55 cycle and
onset lags of 0.096 cycle per abdominal segment shortens A2-A7 by about 50%, the thorax by 32%.
Backward bouts run the same waves head to tail. Head sweeps bend the front joints and relax
again; turns bend them and then crawl on in the new direction (the trail is redrawn through the
bent front, so the bend propagates back). Pauses are exactly still.

Rarer bouts, each a share of the bouts (`RareBouts`; none unless asked for), are what a 1-in-30
uniform sample of frames seldom holds and a round-0 model reads worst: C-bends (the whole body
curled, head towards tail), rears (the front lifted off the agar, so its segments shorten in
the image by the cosine of its elevation) and rolls (curled into a C, the body rolls sideways
over the agar, about a body length a second). Each returns to the body's shape from before;
a roll leaves it displaced, and the trail with it.

All lengths are pixels; one frame is 1/fps s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.common.skeleton import N_CENTERLINE, N_SEGMENTS
from stages.simulation.body import BodyPlan, bulged_half_widths

STATE_NAMES = ("run", "pause", "sweep", "turn", "back", "c_bend", "rear", "roll")
RUN, PAUSE, SWEEP, TURN, BACK, C_BEND, REAR, ROLL = range(len(STATE_NAMES))
#: The rare bouts, in RareBouts' order.
RARE_STATES = (C_BEND, REAR, ROLL)

# Contraction onset of segments 1..11 (tail A8/9 ... T1+head) as a fraction of the stride
# cycle: A7 0.05, A1 0.72 (Greaney 2026; A4 lands at 0.34 against 0.31 measured, because the
# abdominal lag is kept equal), T3 0.78, then the same 0.06 lag through the thorax.
_ABDOMEN = np.linspace(0.05, 0.72, 7)  # A7..A1
SEGMENT_ONSET = np.array([0.05 - 0.0957, *_ABDOMEN, 0.78, 0.84, 0.90])
# Node i is the posterior end of segment i+1: it starts moving when that segment contracts.
# The head node moves last, one thoracic lag after T1.
NODE_ONSET = np.array([*SEGMENT_ONSET, 0.96])
RAMP = 0.55  # cycles a node takes to move one stride; a segment is > half contracted ~40%
BACK_NODE_ONSET = NODE_ONSET.max() - NODE_ONSET  # the same wave, head to tail
STRAIGHTEN = 0.6  # share of its bend the body sheds over one forward run (see _waves)

#: How much of the head's bend each front joint (0..9, tail to head) takes during a cast.
_CAST_WEIGHTS = np.zeros(N_CENTERLINE - 2)
# Spread over the front 7 joints, so that no joint bends more than about 15 deg and the inner
# side of the bent body never folds over itself (the half width is about a segment length).
_CAST_WEIGHTS[-7:] = [0.04, 0.08, 0.12, 0.15, 0.18, 0.21, 0.22]
#: Seconds (low, high) a C-bend or a rear takes to form, to hold, to undo.
CURL_SECONDS = ((0.4, 0.8), (0.5, 1.5), (0.5, 1.0))


@dataclass(frozen=True)
class Behaviour:
    """Per-larva behaviour parameters, drawn once (`draw_behaviour`); numbers from the spec."""

    stride_hz: float  # L1 free crawling, guessed 0.4-1.0 Hz; kept slow so 3 FPS sees the wave
    stride_fraction: float  # stride length / body length (0.15-0.25)
    back_stride_fraction: float
    wander: float  # s.d. of the trail's curvature (1/px): sets the bend during runs (median 8 deg)


def draw_behaviour(rng: np.random.Generator) -> Behaviour:
    return Behaviour(
        stride_hz=float(rng.uniform(0.45, 0.65)),
        stride_fraction=float(rng.uniform(0.15, 0.19)),
        back_stride_fraction=float(rng.uniform(0.1, 0.14)),
        wander=float(rng.uniform(0.3, 0.5)),
    )


@dataclass(frozen=True)
class RareBouts:
    """The share of the bouts a free larva (not at the wall) gives to each rare behaviour; the
    other bouts follow the state machine's table. Zero for all (the default) draws nothing extra
    from the random stream, so a world without them is the same world as before they existed."""

    c_bend: float = 0.0
    rear: float = 0.0
    roll: float = 0.0

    @property
    def shares(self) -> np.ndarray:
        return np.array([self.c_bend, self.rear, self.roll])


@dataclass(frozen=True)
class Arena:
    """The dish wall as the body feels it: a circle the trail stays inside (pixels)."""

    center: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class Motion:
    """What a drive hands the renderer, one row per video frame."""

    nodes: np.ndarray  # (T, 12, 2) centerline, px
    half_widths: np.ndarray  # (T, 10) px
    shortening: np.ndarray  # (T, 11) relative shortening of each segment (0 = rest)
    state: np.ndarray  # (T,) int8, codes into STATE_NAMES


def _ramp(x: np.ndarray) -> np.ndarray:
    """A node's stride profile: 0 before x = 0, 1 after x = 1, smooth (C1) in between.

    The node's speed is a Tukey window: cosine tapers over the first and last quarter, constant
    in the middle, so the segment behind a moving node shortens steadily and starts and stops
    without a jerk. This is its integral, normalized to 1.
    """
    x = np.clip(x, 0.0, 1.0)
    a = 0.25  # taper length
    rise = 0.5 * (x - a / np.pi * np.sin(np.pi * x / a))
    y = 1.0 - x
    fall = 1.0 - a - 0.5 * (y - a / np.pi * np.sin(np.pi * y / a))
    middle = 0.5 * a + (x - a)
    return np.where(x < a, rise, np.where(x > 1.0 - a, fall, middle)) / (1.0 - a)


class Trail:
    """The curve the body lies on: points with arc length, extended ahead of the head and behind
    the tail as needed. Curvature wanders (an Ornstein-Uhlenbeck process); near the wall the
    heading turns along it, so the trail never leaves the arena."""

    def __init__(
        self,
        start: np.ndarray,
        heading: float,
        plan: BodyPlan,
        arena: Arena,
        wander: float,
        rng: np.random.Generator,
    ):
        self.arena = arena
        self.rng = rng
        self.body_length = plan.length_px
        self.step = plan.length_px / 100.0
        self.kappa_sd = wander / plan.length_px  # curvature s.d. in 1/px
        self.kappa_tau = 0.6 * plan.length_px  # correlation length of the curvature
        self.points = np.asarray(start, dtype=np.float64)[None, :]
        self.arc = np.zeros(1)
        self.heading_front = heading
        self.heading_back = heading + np.pi
        self.kappa = 0.0

    def _walk(self, origin: np.ndarray, heading: float, length: float, wander: bool):
        n = max(1, int(np.ceil(length / self.step)))
        center = np.asarray(self.arena.center)
        pts = np.empty((n, 2))
        p = origin.copy()
        for i in range(n):
            if wander:
                self.kappa += (
                    -self.kappa * self.step / self.kappa_tau
                    + self.kappa_sd
                    * np.sqrt(2 * self.step / self.kappa_tau)
                    * self.rng.standard_normal()
                )
                heading += self.kappa * self.step
            rel = p - center
            dist = np.linalg.norm(rel)
            # Near the wall, turn the heading away from the outward direction (wall following).
            # (at most 1.5 rad per body length, so the body is never folded by the wall).
            if dist > self.arena.radius - 0.5 * self.body_length:
                outward = rel / max(dist, 1e-9)
                direction = np.array([np.cos(heading), np.sin(heading)])
                if direction @ outward > -0.2:
                    side = np.sign(outward[0] * direction[1] - outward[1] * direction[0]) or 1.0
                    heading += side * 1.5 * self.step / self.body_length
            p = p + self.step * np.array([np.cos(heading), np.sin(heading)])
            rel = p - center
            dist = np.linalg.norm(rel)
            if dist > self.arena.radius:  # hard wall: slide along it
                p = center + rel * (self.arena.radius / dist)
            pts[i] = p
        return pts, heading

    def ensure(self, lo: float, hi: float) -> None:
        """Make the trail cover arc positions [lo, hi] (plus a margin)."""
        if hi > self.arc[-1]:
            pts, self.heading_front = self._walk(
                self.points[-1], self.heading_front, hi - self.arc[-1] + 10 * self.step, True
            )
            self._append(pts)
        if lo < self.arc[0]:
            pts, self.heading_back = self._walk(
                self.points[0], self.heading_back, self.arc[0] - lo + 10 * self.step, False
            )
            self._prepend(pts)

    def _append(self, pts: np.ndarray) -> None:
        seg = np.linalg.norm(np.diff(np.vstack([self.points[-1:], pts]), axis=0), axis=1)
        self.arc = np.concatenate([self.arc, self.arc[-1] + np.cumsum(seg)])
        self.points = np.vstack([self.points, pts])

    def _prepend(self, pts: np.ndarray) -> None:
        seg = np.linalg.norm(np.diff(np.vstack([self.points[:1], pts]), axis=0), axis=1)
        self.arc = np.concatenate([(self.arc[0] - np.cumsum(seg))[::-1], self.arc])
        self.points = np.vstack([pts[::-1], self.points])

    def at(self, sigma: np.ndarray) -> np.ndarray:
        """Points (..., 2) at arc positions sigma (...)."""
        x = np.interp(sigma, self.arc, self.points[:, 0])
        y = np.interp(sigma, self.arc, self.points[:, 1])
        return np.stack([x, y], axis=-1)

    def redraw_body(self, nodes: np.ndarray, arc_nodes: np.ndarray) -> None:
        """Replace the trail up to the head by the polyline through `nodes` (12, 2), tail to
        head, placed at the arc positions `arc_nodes` the body had (its segment spacing). The
        chords of a bent body are a little shorter than that spacing; keeping the spacing stops
        the body from shrinking run after run."""
        head_sigma = arc_nodes[-1]
        ahead = self.arc > head_sigma
        self.points = np.vstack([nodes, self.points[ahead]])
        self.arc = np.concatenate([arc_nodes, self.arc[ahead]])
        back = nodes[0] - nodes[1]
        self.heading_back = float(np.arctan2(back[1], back[0]))

    def shift(self, offset: np.ndarray, lo: float, hi: float) -> None:
        """Move the trail under the body (arc positions lo..hi) by `offset` (a roll) and drop
        the rest: ahead of the head and behind the tail it is drawn again from the new place."""
        # From the last point at or behind lo to the first at or ahead of hi: the body's ends
        # stay on the trail (at() would clamp them to its ends otherwise).
        first = max(int(np.searchsorted(self.arc, lo, side="right")) - 1, 0)
        last = int(np.searchsorted(self.arc, hi, side="left")) + 1
        self.points, self.arc = self.points[first:last] + offset, self.arc[first:last]
        front, back = self.points[-1] - self.points[-2], self.points[0] - self.points[1]
        self.heading_front = float(np.arctan2(front[1], front[0]))
        self.heading_back = float(np.arctan2(back[1], back[0]))
        self.kappa = 0.0

    def redraw_front(self, points: np.ndarray, arc_points: np.ndarray) -> None:
        """Replace the trail from arc position arc_points[0] on by the polyline `points` placed
        at `arc_points` (its first point is the trail's point there). The heading ahead
        continues from the polyline's last piece."""
        keep = self.arc < arc_points[0]
        self.points = np.vstack([self.points[keep], points])
        self.arc = np.concatenate([self.arc[keep], arc_points])
        last = points[-1] - points[-2]
        self.heading_front = float(np.arctan2(last[1], last[0]))
        self.kappa = 0.0


def _straightened(nodes: np.ndarray, amount: float) -> np.ndarray:
    """The centerline (12, 2) with its joint angles scaled by (1 - amount), head kept in place
    and pointing the same way; segment lengths unchanged."""
    seg = np.diff(nodes, axis=0)
    length = np.linalg.norm(seg, axis=1)
    angle = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    new_angle = angle[-1] - (1.0 - amount) * (angle[-1] - angle)
    steps = length[:, None] * np.stack([np.cos(new_angle), np.sin(new_angle)], axis=1)
    return nodes[-1] - np.concatenate([np.cumsum(steps[::-1], axis=0)[::-1], [[0.0, 0.0]]])


def _rotate_front(nodes: np.ndarray, bend: np.ndarray) -> np.ndarray:
    """Bend the front joints: nodes (n, 12, 2), bend (n,) radians at the head (split over joints
    by _CAST_WEIGHTS)."""
    return _rotate_joints(nodes, bend, _CAST_WEIGHTS)


def _rotate_joints(nodes: np.ndarray, bend: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Joint j (0..9) turns by bend (n,) x weights[j], rotating every node ahead of node j + 1
    about node j + 1."""
    out = nodes.copy()
    for joint in np.nonzero(weights)[0]:
        angle = bend * weights[joint]
        c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
        pivot = out[:, joint + 1 : joint + 2, :]
        rel = out[:, joint + 2 :, :] - pivot
        out[:, joint + 2 :, 0] = pivot[..., 0] + c * rel[..., 0] - s * rel[..., 1]
        out[:, joint + 2 :, 1] = pivot[..., 1] + s * rel[..., 0] + c * rel[..., 1]
    return out


def _bend_about_middle(nodes: np.ndarray, bend: np.ndarray) -> np.ndarray:
    """Curl the whole body: nodes (n, 12, 2), bend (n,) radians from tail to head, shared evenly
    by the 10 joints. The middle node stays put: the joints ahead of it turn the nodes ahead of
    them, the joints behind it (the body read head to tail) the nodes behind them, so the body
    curls into a C about its middle. Segment lengths are kept."""
    joints = N_CENTERLINE - 2
    ahead = np.arange(joints) + 1 >= N_CENTERLINE // 2  # joint j is at node j + 1
    share = np.full(joints, 1.0 / joints)
    out = _rotate_joints(nodes, bend, np.where(ahead, share, 0.0))
    behind = np.where(ahead, 0.0, share)[::-1]
    return _rotate_joints(out[:, ::-1], -bend, behind)[:, ::-1]


def _out_hold_back(n_out: int, n_hold: int, n_back: int, wobble: float) -> np.ndarray:
    """A bout's profile in [0, 1]: a smooth rise over n_out frames, a hold with a slow wobble of
    relative size `wobble` (a held pose is never exactly still: a still > 2 s would be cut as a
    pause), a smooth fall over n_back frames ending at exactly 0."""
    rise = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, n_out + 1) / n_out)
    hold = 1.0 - wobble * np.sin(np.pi * np.arange(1, n_hold + 1) / n_hold) ** 2
    fall = 0.5 + 0.5 * np.cos(np.pi * np.arange(1, n_back + 1) / n_back)
    fall[-1] = 0.0
    return np.concatenate([rise, hold, fall])


#: The front lifted in a rear: the nodes ahead of this one (T2, T1 + head: 0.29 of the body).
REAR_PIVOT = 8


class ProceduralLarva:
    """Generates a larva's motion bout by bout; `simulate(n_frames)` returns the Motion."""

    def __init__(
        self,
        plan: BodyPlan,
        arena: Arena,
        fps: float,
        rng: np.random.Generator,
        rare: RareBouts = RareBouts(),
    ):
        self.plan, self.arena, self.fps, self.rng, self.rare = plan, arena, fps, rng, rare
        self.behaviour = draw_behaviour(rng)
        # Start somewhere in the inner half of the dish, in a random direction, lying straight.
        r = arena.radius * 0.5 * np.sqrt(rng.uniform())
        a = rng.uniform(0, 2 * np.pi)
        tail = np.asarray(arena.center) + r * np.array([np.cos(a), np.sin(a)])
        heading = rng.uniform(0, 2 * np.pi)
        self.trail = Trail(tail, heading, plan, arena, self.behaviour.wander, rng)
        self.sigma = np.concatenate([[0.0], np.cumsum(plan.rest_lengths)])  # node arc positions
        self.trail.ensure(self.sigma[0], self.sigma[-1])
        self.chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    # --- bouts -------------------------------------------------------------------------------
    def _frames(self, seconds: float) -> int:
        return max(2, round(seconds * self.fps))

    def _waves(self, n_waves: int, backward: bool) -> None:
        b = self.behaviour
        hz = b.stride_hz * (0.8 if backward else 1.0) * self.rng.uniform(0.92, 1.08)
        stride = (b.back_stride_fraction if backward else b.stride_fraction) * self.plan.length_px
        onset = BACK_NODE_ONSET if backward else NODE_ONSET
        span = n_waves - 1 + onset.max() + RAMP - onset.min()
        n = self._frames(span / hz)
        phase = onset.min() + span * np.arange(1, n + 1) / n  # (n,) cycles since the bout began
        waves = np.arange(n_waves)
        moved = _ramp((phase[:, None, None] - waves[None, None, :] - onset[None, :, None]) / RAMP)
        shift = stride * moved.sum(axis=-1)  # (n, 12) how far each node has moved
        sigma = self.sigma + (-shift if backward else shift)
        self.trail.ensure(sigma.min(), sigma.max())
        nodes = self.trail.at(sigma)
        lengths = np.diff(sigma, axis=1)
        shortening = np.clip(1.0 - lengths / self.plan.rest_lengths, 0.0, 1.0)
        if not backward:
            # Pure follow-the-leader keeps a turn's bend in the body for a whole body length of
            # crawling (6 strides); real larvae straighten sooner, their rear slipping sideways.
            # So over a run the body sheds STRAIGHTEN of its bend (head path untouched) and the
            # trail under it is redrawn through the straightened body.
            target = _straightened(nodes[-1], STRAIGHTEN)
            blend = _ramp(np.arange(1, n + 1) / n)[:, None, None]
            nodes = nodes + blend * (target - nodes[-1])
            self.trail.redraw_body(nodes[-1], sigma[-1])
        self._emit(nodes, shortening, BACK if backward else RUN)
        self.sigma = sigma[-1]

    def _cast(self, amplitude: float, seconds: float, turn: bool) -> None:
        """A head cast of `amplitude` radians; a turn keeps the bend and crawls on."""
        n = self._frames(seconds)
        u = np.arange(1, n + 1) / n
        # A sweep goes out and back (half a sine); a turn goes out and stays (a smooth step).
        # A sweep swings out a little faster than it comes back (u ** 0.8: no two frames alike).
        profile = 0.5 - 0.5 * np.cos(np.pi * u) if turn else np.sin(np.pi * u**0.8)
        if not turn:
            profile[-1] = 0.0  # exactly straight again (sin(pi) is 1e-16)
        nodes = _rotate_front(self._lying(n), amplitude * profile)
        # Casting bends the front; the segments keep their length along the midline (the
        # one-sided muscle activity of a cast is not modelled in the calcium signal).
        self._emit(nodes, np.zeros((n, N_SEGMENTS)), TURN if turn else SWEEP)
        if turn:  # redraw the trail through the bent front; the body then follows it
            first = int(np.nonzero(_CAST_WEIGHTS)[0][0]) + 1
            front = nodes[-1, first:]
            self.trail.redraw_front(front, self.sigma[first:])

    def _pause(self, seconds: float) -> None:
        n = self._frames(seconds)
        self._emit(self._lying(n), np.zeros((n, N_SEGMENTS)), PAUSE)

    def _c_bend(self) -> None:
        """Curl into a C of 120-220 degrees from tail to head (the head comes within 0.4-0.65
        body lengths of the tail), hold 0.5-1.5 s, uncurl."""
        rng = self.rng
        n_out, n_hold, n_back = (self._frames(rng.uniform(*s)) for s in CURL_SECONDS)
        amplitude = rng.choice([-1.0, 1.0]) * np.deg2rad(rng.uniform(120.0, 220.0))
        profile = _out_hold_back(n_out, n_hold, n_back, wobble=0.08)
        nodes = _bend_about_middle(self._lying(len(profile)), amplitude * profile)
        self._emit(nodes, np.zeros((len(profile), N_SEGMENTS)), C_BEND)

    def _rear(self) -> None:
        """Lift the front 45-75 degrees off the agar, its head waving +-10 degrees, hold
        0.5-1.5 s, lower it: in the image the front's segments shorten by cos(elevation)."""
        rng = self.rng
        n_out, n_hold, n_back = (self._frames(rng.uniform(*s)) for s in CURL_SECONDS)
        elevation = np.deg2rad(rng.uniform(45.0, 75.0))
        profile = _out_hold_back(n_out, n_hold, n_back, wobble=0.1)
        n = len(profile)
        nodes = np.array(self._lying(n))
        pivot = nodes[:, REAR_PIVOT : REAR_PIVOT + 1]
        shrink = np.cos(elevation * profile)[:, None, None]
        nodes[:, REAR_PIVOT + 1 :] = pivot + (nodes[:, REAR_PIVOT + 1 :] - pivot) * shrink
        wave = np.deg2rad(10.0) * np.sin(2 * np.pi * np.arange(n) / max(n_hold, 2)) * profile
        weights = np.zeros(N_CENTERLINE - 2)
        weights[REAR_PIVOT - 1] = 1.0  # the whole raised front turns about the pivot
        self._emit(_rotate_joints(nodes, wave, weights), np.zeros((n, N_SEGMENTS)), REAR)

    def _roll(self) -> None:
        """Curl into a C of 60-120 degrees and roll sideways 0.5-1.2 body lengths (towards the
        dish's middle, less where the wall is nearer) over 1-2.5 s, then uncurl where it ends."""
        rng = self.rng
        seconds = rng.uniform(1.0, 2.5)
        n = self._frames(seconds)
        quarter = max(1, n // 4)
        profile = _out_hold_back(quarter, n - 2 * quarter, quarter, wobble=0.05)
        amplitude = rng.choice([-1.0, 1.0]) * np.deg2rad(rng.uniform(60.0, 120.0))
        start = self.trail.at(self.sigma)
        axis = start[-1] - start[0]
        across = np.array([-axis[1], axis[0]]) / max(np.linalg.norm(axis), 1e-9)
        if across @ (np.asarray(self.arena.center) - start.mean(axis=0)) < 0:
            across = -across
        offset = across * rng.uniform(0.5, 1.2) * self.plan.length_px
        center, radius = np.asarray(self.arena.center), self.arena.radius
        for fraction in np.linspace(1.0, 0.0, 11):  # the most of it that stays in the arena
            if (np.linalg.norm(start + fraction * offset - center, axis=1) <= radius).all():
                offset = fraction * offset
                break
        moved = _ramp(np.arange(1, len(profile) + 1) / len(profile))[:, None, None]
        curled = _bend_about_middle(self._lying(len(profile)), amplitude * profile)
        self._emit(curled + moved * offset, np.zeros((len(profile), N_SEGMENTS)), ROLL)
        self.trail.shift(offset, self.sigma[0], self.sigma[-1])

    def _lying(self, n: int) -> np.ndarray:
        """The body as it lies on the trail now, n times over: (n, 12, 2), read-only."""
        return np.broadcast_to(self.trail.at(self.sigma), (n, N_CENTERLINE, 2))

    def _emit(self, nodes: np.ndarray, shortening: np.ndarray, state: int) -> None:
        self.chunks.append((np.array(nodes), shortening, np.full(len(nodes), state, np.int8)))

    # --- the state machine ------------------------------------------------------------------
    def _near_wall(self) -> bool:
        return self._room_ahead() < 0.3 * self.plan.length_px

    def _room_ahead(self) -> float:
        """Distance from the head to the wall along the head's direction (px)."""
        head, neck = self.trail.at(self.sigma[-1]), self.trail.at(self.sigma[-3])
        direction = (head - neck) / max(np.linalg.norm(head - neck), 1e-9)
        rel = head - np.asarray(self.arena.center)
        # Solve |rel + d * direction| = radius for d >= 0.
        b = rel @ direction
        c = rel @ rel - self.arena.radius**2
        return float(-b + np.sqrt(max(b * b - c, 0.0)))

    def _inward_side(self) -> float:
        """+1 or -1: the bend direction that turns the head away from the wall."""
        head, neck = self.trail.at(self.sigma[-1]), self.trail.at(self.sigma[-4])
        direction, outward = head - neck, head - np.asarray(self.arena.center)
        cross = direction[0] * outward[1] - direction[1] * outward[0]
        return -1.0 if cross > 0 else 1.0

    def _cast_amplitude(self, towards_inside: bool) -> float:
        # Casts > 20 deg, amplitude median 33 deg, IQR 25-50: lognormal, sigma = ln(50/25)/1.35.
        # At the wall the larva turns further, to head back into the dish.
        median = 55.0 if towards_inside else 33.0
        amp = np.deg2rad(float(np.clip(self.rng.lognormal(np.log(median), 0.4), 15.0, 80.0)))
        side = self._inward_side() if towards_inside else self.rng.choice([-1.0, 1.0])
        return side * amp

    def _next(self, previous: int) -> int:
        if self._near_wall():  # larvae back up or turn away when the head meets the wall
            return int(self.rng.choice([BACK, TURN, SWEEP], p=[0.06, 0.76, 0.18]))
        shares = self.rare.shares
        # One draw decides whether this bout is a rare one, and which; a turn crawls on in
        # its new direction first.
        if shares.any() and previous != TURN:
            u = self.rng.uniform()
            if u < shares.sum():
                return RARE_STATES[int(np.searchsorted(np.cumsum(shares), u, side="right"))]
        if previous in RARE_STATES:  # the larva goes on as after a head sweep
            previous = SWEEP
        table = {  # transition probabilities after each bout: run, pause, sweep, turn, back
            RUN: [0.08, 0.33, 0.28, 0.29, 0.02],
            PAUSE: [0.60, 0.0, 0.20, 0.20, 0.0],
            SWEEP: [0.50, 0.10, 0.20, 0.20, 0.0],
            TURN: [1.0, 0.0, 0.0, 0.0, 0.0],
            BACK: [0.0, 0.3, 0.0, 0.7, 0.0],
        }
        return int(self.rng.choice(len(table[previous]), p=table[previous]))

    def _bout(self, state: int) -> None:
        rng = self.rng
        if state == RUN:
            # Run duration lognormal, median 3.2 s (larvaworld fit): a run of k waves lasts
            # about k + 1 cycles, so k is drawn from a median of 2.2 s. The run stops short of
            # the wall (the next bout then turns away from it).
            stride = self.behaviour.stride_fraction * self.plan.length_px
            seconds = float(np.clip(rng.lognormal(np.log(2.2), 0.9), 0.5, 40.0))
            waves = round(seconds * self.behaviour.stride_hz)
            room = int((self._room_ahead() - 0.25 * self.plan.length_px) // stride)
            self._waves(max(1, min(waves, room)), backward=False)
        elif state == BACK:  # short bouts of one or two waves
            self._waves(int(rng.integers(1, 3)), backward=True)
        elif state == PAUSE:  # exponential, mean 1.1 s; a third are stills > 2 s to cut at
            long = rng.uniform() < 0.35
            seconds = rng.uniform(2.3, 5.0) if long else max(0.3, rng.exponential(1.1))
            self._pause(float(seconds))
        elif state == C_BEND:
            self._c_bend()
        elif state == REAR:
            self._rear()
        elif state == ROLL:
            self._roll()
        else:  # a cast lasts about 1 s
            seconds = float(np.clip(rng.lognormal(np.log(1.0), 0.3), 0.5, 2.5))
            self._cast(self._cast_amplitude(self._near_wall()), seconds, turn=state == TURN)

    def simulate(self, n_frames: int) -> Motion:
        state, total = RUN, 0
        while total < n_frames:
            self._bout(state)
            total += len(self.chunks[-1][0])
            state = self._next(state)
        nodes = np.concatenate([c[0] for c in self.chunks])[:n_frames]
        shortening = np.concatenate([c[1] for c in self.chunks])[:n_frames]
        states = np.concatenate([c[2] for c in self.chunks])[:n_frames]
        return Motion(
            nodes=nodes,
            half_widths=bulged_half_widths(self.plan, shortening),
            shortening=shortening,
            state=states,
        )
