"""The nuisances of real recordings, added to the clean GCaMP frames of render.py.

A real dish under the fluorescence microscope is not a black field: the excitation light is
uneven, the agar glows a little and has a grain, the dish rim shows as a bright arc where the
view reaches it, food particles and dust fluoresce (some drift in the liquid film), bubbles sit
in the agar as dark discs with bright rims, the focus drifts, a fast larva smears during the
exposure, it can crawl partly out of the view, and its segments are dim while they rest.
Each nuisance is one field of `Nuisances`, in physical units where it has one; `LEVELS` names
the three settings `simulate.nuisance` chooses from, the one place their values live.

`make_scene` turns the settings into one video's scene, in pixels: a noise-free static layer
(illumination, agar, rim, static debris, bubbles) at a few focus levels, the excitation field
that also lights the larva, the focus (blur) of every frame, and the path of every drifting
particle. The renderer adds the larva and the drifting particles on top and the camera noise
over all. The scene is recorded in the truth (stages/formats/truth.py), so a test or a score can
tell every nuisance's place; the larva's truth (keypoints, mask) never depends on it.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter

#: Most of the view that debris may cover; more would bury the larva (a config error).
MAX_DEBRIS_COVER = 0.05
#: Focus levels the static layer is blurred at; a frame takes the nearest (the larva gets its
#: exact blur). Five keep the step between levels below a tenth of a pixel of sigma in `hard`.
FOCUS_LEVELS = 5


@dataclass(frozen=True)
class Nuisances:
    """What a real recording adds; every default is "absent" (today's clean frames)."""

    illumination: float = 0.0  # peak-to-peak unevenness of the excitation light (0.2 = +-10 %)
    background_field: float = 0.0  # smooth agar glow, peak, fraction of the larva's signal
    agar_texture: float = 0.0  # s.d. of the agar grain, fraction of the signal
    agar_grain_um: float = 30.0  # correlation length of the grain
    rim: float = 0.0  # brightness of the dish rim where the view reaches it, fraction of signal
    rim_width_um: float = 40.0
    debris_per_mm2: float = 0.0  # small fluorescent particles (food, dust) per mm^2 of view
    debris_radius_um: tuple[float, float] = (5.0, 20.0)  # their radii, uniform in this range
    debris_brightness: tuple[float, float] = (0.15, 0.6)  # fraction of the signal
    drifting_share: float = 0.0  # share of the particles that drift in the liquid film
    drift_um_per_s: float = 15.0  # their speed
    large_debris: int = 0  # larva-sized clumps (about half a body length), not larva-shaped
    large_debris_drifts: bool = False  # whether clumps drift too (at drifting_share), or stick
    # Whether each clump lies on the larva's own path (where its centroid passes at a random
    # moment, up to 0.3 body lengths off), so that the larva crosses it, as larvae crawl over
    # the food of a dish; else anywhere in the view, and most larvae never meet one.
    clumps_on_path: bool = False
    bubbles: int = 0  # air bubbles in the agar: dark discs with bright rims
    bubble_radius_um: tuple[float, float] = (60.0, 200.0)
    focus_drift_um: float = 0.0  # how much the blur sigma grows when the focus drifts
    focus_period_s: float = 40.0  # period of the focus drift
    exposure_ms: float = 0.0  # exposure time: a moving larva smears over it (motion blur)
    rest_brightness: float = 1.0  # a resting segment's brightness (1 = as bright as today)
    leave_view_bl: float = 0.0  # how far past the view edge the larva may go, in body lengths

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if any(v < 0 for v in values):
                raise ValueError(f"simulate.{f.name} = {value!r}: must not be negative")
        for name in ("debris_radius_um", "debris_brightness", "bubble_radius_um"):
            low, high = getattr(self, name)
            if low > high:
                raise ValueError(f"simulate.{name} = {(low, high)!r}: expected (low, high)")
        if self.drifting_share > 1:
            raise ValueError(f"simulate.drifting_share = {self.drifting_share}: at most 1")
        if not 0 < self.rest_brightness <= 1:
            raise ValueError(f"simulate.rest_brightness = {self.rest_brightness}: in (0, 1]")
        if self.agar_grain_um <= 0 or self.rim_width_um <= 0 or self.focus_period_s <= 0:
            raise ValueError("simulate.agar_grain_um, rim_width_um, focus_period_s: positive")

    @property
    def is_none(self) -> bool:
        return self == Nuisances()


#: The levels of `simulate.nuisance`. `mild` is what a careful lab records (the demo);
#: `hard` is a bad day: strong vignetting, a grainy agar, much debris, bubbles, a focus that
#: wanders, a larva that leaves the view.
LEVELS: dict[str, Nuisances] = {
    "none": Nuisances(),
    "mild": Nuisances(
        illumination=0.2,
        background_field=0.03,
        agar_texture=0.01,
        rim=0.3,
        debris_per_mm2=1.0,
        drifting_share=0.25,
        large_debris=1,
        bubbles=1,
        focus_drift_um=1.0,
        exposure_ms=5.0,
        rest_brightness=0.8,
    ),
    "hard": Nuisances(
        illumination=0.6,
        background_field=0.15,
        agar_texture=0.04,
        rim=0.8,
        debris_per_mm2=4.0,
        debris_radius_um=(5.0, 30.0),
        debris_brightness=(0.2, 1.0),
        drifting_share=0.4,
        drift_um_per_s=30.0,
        large_debris=2,
        large_debris_drifts=True,
        bubbles=3,
        focus_drift_um=4.0,
        exposure_ms=10.0,
        rest_brightness=0.45,
        leave_view_bl=0.3,
    ),
}


def resolve(level: str, overrides: dict[str, object]) -> Nuisances:
    """The settings of `level` with single fields overridden (None = keep the level's)."""
    if level not in LEVELS:
        raise ValueError(f"simulate.nuisance = {level!r}: expected one of {', '.join(LEVELS)}")
    return replace(LEVELS[level], **{k: v for k, v in overrides.items() if v is not None})


@dataclass(frozen=True)
class Scene:
    """One video's nuisances in pixels and gray levels (see the module docstring)."""

    static: tuple[np.ndarray, ...]  # noise-free background, one (H, W) float32 per focus level
    excitation: np.ndarray  # (H, W) float32 around 1: lights the larva and the agar alike
    blur_sigma: np.ndarray  # (T,) px, the optics' blur at every frame
    level: np.ndarray  # (T,) index into `static` of every frame
    debris: np.ndarray  # (n, 5): x, y (start), reach px, brightness (gray levels), drifting 0/1
    debris_parts: np.ndarray  # (p, 4): debris index, dx, dy, radius: the discs of each clump
    debris_xy: np.ndarray  # (T, n_drifting, 2): where each drifting item is at each frame
    bubbles: np.ndarray  # (m, 3): x, y, radius px
    rim: np.ndarray  # (3,): centre x, y and radius of the dish wall, px
    exposure_frames: float  # exposure time in frame intervals

    @property
    def drifting(self) -> np.ndarray:
        """Indices (into `debris`) of the drifting items, in the order of `debris_xy`."""
        return np.flatnonzero(self.debris[:, 4] > 0)

    def parts_of(self, index: int) -> np.ndarray:
        """The discs (dx, dy, radius) debris item `index` is made of."""
        return self.debris_parts[self.debris_parts[:, 0] == index, 1:]


def _smooth_field(rng: np.random.Generator, width: int, height: int, cells: int = 4) -> np.ndarray:
    """A smooth random field in [-0.5, 0.5]: a few cells of noise, upscaled bicubically."""
    grid = rng.uniform(-0.5, 0.5, (cells + 1, cells + 1)).astype(np.float32)
    field = cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
    return np.clip(field, -0.5, 0.5)


def _disc(xx: np.ndarray, yy: np.ndarray, x: float, y: float, r: float) -> np.ndarray:
    """A disc of radius r with a one-pixel soft edge, in [0, 1]."""
    d = np.sqrt((xx - x) ** 2 + (yy - y) ** 2)
    return np.clip(r + 0.5 - d, 0.0, 1.0)


def debris_signal(
    parts: np.ndarray, brightness: float, x: float, y: float, box: tuple[int, int, int, int]
) -> np.ndarray:
    """Unblurred brightness, inside `box`, of one debris item (its discs `parts`, rows of
    dx, dy, radius) placed at (x, y)."""
    x0, y0, x1, y1 = box
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    cover = np.zeros(xx.shape, np.float32)
    for dx, dy, r in parts:
        cover = np.maximum(cover, _disc(xx, yy, x + dx, y + dy, r))
    return cover * brightness


def item_box(
    x: float, y: float, reach: float, width: int, height: int
) -> tuple[int, int, int, int]:
    """Integer box x0, y0, x1, y1 (exclusive) around a point, `reach` px each way, in the view."""
    r = int(np.ceil(reach))
    x0, y0 = max(int(np.floor(x)) - r, 0), max(int(np.floor(y)) - r, 0)
    return (
        x0,
        y0,
        max(min(int(np.floor(x)) + r + 2, width), x0),
        max(min(int(np.floor(y)) + r + 2, height), y0),
    )


def make_scene(
    nuisances: Nuisances,
    width: int,
    height: int,
    px_per_mm: float,
    body_length_px: float,
    signal: float,
    background: np.ndarray,
    blur_sigma: float,
    fps: float,
    n_frames: int,
    dish_radius_px: float,
    rng: np.random.Generator,
    path: np.ndarray | None = None,
) -> Scene:
    """Draw one video's nuisances. `background` is the clean renderer's (H, W) background;
    `path` (T, 2), the larva's centroid at every frame, where clumps lie on it
    (`clumps_on_path`; without a path they lie anywhere)."""
    n = nuisances
    um = px_per_mm / 1000.0  # px per micrometre
    excitation = 1.0 + n.illumination * _smooth_field(rng, width, height)
    layer = background.astype(np.float32).copy()
    layer += n.background_field * signal * (_smooth_field(rng, width, height) + 0.5)
    if n.agar_texture > 0:
        grain = gaussian_filter(rng.standard_normal((height, width)), n.agar_grain_um * um)
        layer += (n.agar_texture * signal / max(grain.std(), 1e-9)) * grain.astype(np.float32)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    rim = np.array([width / 2, height / 2, dish_radius_px], np.float32)
    from_centre = np.hypot(xx - rim[0], yy - rim[1])
    if n.rim > 0:
        # Beyond the wall there is no agar to glow; the wall itself catches light.
        layer *= np.where(from_centre > rim[2], 0.25, 1.0).astype(np.float32)
        ring = np.exp(-(((from_centre - rim[2]) / (n.rim_width_um * um)) ** 2))
        layer += n.rim * signal * ring.astype(np.float32)

    # Debris: small discs, and larva-sized clumps of overlapping discs.
    view_mm2 = width * height / px_per_mm**2
    n_small = int(rng.poisson(n.debris_per_mm2 * view_mm2))
    rows, parts = [], []
    for i in range(n_small + n.large_debris):
        x, y = rng.uniform(0, width), rng.uniform(0, height)
        brightness = rng.uniform(*n.debris_brightness) * signal
        drifting = float(rng.uniform() < n.drifting_share)
        if i >= n_small and not n.large_debris_drifts:
            drifting = 0.0
        if i >= n_small and n.clumps_on_path and path is not None:
            passed = path[int(rng.integers(len(path)))]
            x, y = passed + rng.uniform(-0.3, 0.3, 2) * body_length_px
        if i >= n_small:  # a clump about half a body length across
            discs = []
            for _ in range(int(rng.integers(3, 7))):
                angle, dist = rng.uniform(0, 2 * np.pi), rng.uniform(0, 0.2) * body_length_px
                r = rng.uniform(0.08, 0.16) * body_length_px
                discs.append((dist * np.cos(angle), dist * np.sin(angle), r))
        else:
            discs = [(0.0, 0.0, rng.uniform(*n.debris_radius_um) * um)]
        reach = max(np.hypot(dx, dy) + r for dx, dy, r in discs)
        parts += [(i, *disc) for disc in discs]
        rows.append((x, y, reach, brightness, drifting))
    debris = np.array(rows, np.float32).reshape(-1, 5)
    debris_parts = np.array(parts, np.float32).reshape(-1, 4)
    cover = float(np.sum(np.pi * debris_parts[:, 3] ** 2)) / (width * height)
    if cover > MAX_DEBRIS_COVER:
        raise ValueError(
            f"simulate.debris_per_mm2 = {n.debris_per_mm2:g} with large_debris = "
            f"{n.large_debris}: the debris covers {100 * cover:.0f} % of the view, burying the "
            f"larva; at most {100 * MAX_DEBRIS_COVER:.0f} %"
        )
    for i in np.flatnonzero(debris[:, 4] == 0):
        x, y, reach, brightness, _ = debris[i]
        box = item_box(x, y, reach + 1, width, height)
        mine = debris_parts[debris_parts[:, 0] == i, 1:]
        layer[box[1] : box[3], box[0] : box[2]] += debris_signal(mine, brightness, x, y, box)

    # Bubbles: the agar around them is pushed away (dark), their rim refracts light (bright).
    bubbles = []
    for _ in range(n.bubbles):
        r = rng.uniform(*n.bubble_radius_um) * um
        x, y = rng.uniform(r, width - r), rng.uniform(r, height - r)
        d = np.hypot(xx - x, yy - y)
        layer *= np.where(d < r, 0.3, 1.0).astype(np.float32)
        layer += (0.25 * signal * np.exp(-(((d - r) / max(1.0, 0.08 * r)) ** 2))).astype(np.float32)
        bubbles.append((x, y, r))

    layer *= excitation  # the agar glows where the excitation light is

    # Focus: the blur sigma wanders smoothly between its value and value + focus_drift.
    t = np.arange(n_frames) / fps
    phase = rng.uniform(0, 2 * np.pi)
    drift_px = n.focus_drift_um * um
    wander = 0.5 * (1.0 - np.cos(2 * np.pi * t / n.focus_period_s + phase))
    sigmas = (blur_sigma + drift_px * wander).astype(np.float32)
    levels = blur_sigma + drift_px * np.linspace(0.0, 1.0, FOCUS_LEVELS if drift_px > 0 else 1)
    level = np.rint(wander * (len(levels) - 1)).astype(np.int64)
    static = tuple(cv2.GaussianBlur(layer, (0, 0), float(s)) for s in levels)

    # Drifting items move straight at their speed, turning slowly, bouncing off the view edge.
    drifting = np.flatnonzero(debris[:, 4] > 0)
    xy = np.empty((n_frames, len(drifting), 2), np.float32)
    if len(drifting):
        pos = debris[drifting, :2].astype(np.float64)
        heading = rng.uniform(0, 2 * np.pi, len(drifting))
        speed = n.drift_um_per_s * um / fps
        turn = rng.normal(0, 0.02, (n_frames, len(drifting)))
        for f in range(n_frames):
            xy[f] = pos
            heading += turn[f]
            pos += speed * np.stack([np.cos(heading), np.sin(heading)], axis=1)
            for axis, size in ((0, width), (1, height)):
                out = (pos[:, axis] < 0) | (pos[:, axis] > size)
                pos[out, axis] = np.clip(pos[out, axis], 0, size)
                heading[out] = np.pi - heading[out] if axis == 0 else -heading[out]
    return Scene(
        static=static,
        excitation=excitation.astype(np.float32),
        blur_sigma=sigmas,
        level=level,
        debris=debris,
        debris_parts=debris_parts,
        debris_xy=xy,
        bubbles=np.array(bubbles, np.float32).reshape(-1, 3),
        rim=rim,
        exposure_frames=n.exposure_ms / 1000.0 * fps,
    )
