"""The GCaMP renderer: one 8-bit grayscale frame per pose, with the look of the real DLPose crop.

A first-instar larva under the fluorescence microscope is a bright spindle on a dark background
(shared/reference/dlpose_real_crop.gif): GCaMP sits in the body-wall muscles, so the body seen
from above is brighter along its sides than along its midline (the projection of a hollow
cylinder), segment boundaries show as darker bands, muscle fibres as faint longitudinal streaks,
the edge is soft and the whole image a little blurred. Contracting segments get brighter through
the calcium signal. The head carries the dark mouth hooks and the cephalopharyngeal skeleton.

Every frame is drawn from the same 22 keypoints the ground truth holds: the filled area is
skeleton.body_outline(keypoints), and the body coordinates of each pixel (which segment, how far
from the midline) come from the centerline the keypoints define (stages.common.skeleton.centerline).
Only the larva's bounding box is drawn; the background is precomputed. Noise is
Poisson-Gaussian.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter

from stages.common.skeleton import N_SEGMENTS, body_outline, centerline, widths
from stages.simulation.body import dense_centerline
from stages.simulation.nuisance import Scene, debris_signal, item_box

#: Dense centerline samples per segment: the body coordinate of a pixel is read off its
#: nearest sample (then refined by projection), so this only needs to resolve the bending.
SAMPLES_PER_SEGMENT = 8
_TEXTURE_PER_SEGMENT = 24  # texture cells along one segment
_TEXTURE_ACROSS = 32  # texture cells across the body
_BANK_PAD = 16  # background noise frames are this much larger on every side


@dataclass(frozen=True)
class Look:
    """Optics, fluorescence and camera settings of one video (pixels and 8-bit gray levels)."""

    signal: float = 175.0  # resting gray level of the bright sides of the body
    dff: float = 0.5  # GCaMP dF/F at full contraction (> 100% in muscle; diluted by blur)
    background: float = 2.0  # dish autofluorescence, a few percent of the signal
    blur_sigma: float = 2.0  # px; the spec's 1-3 px at 2 um/px
    edge_px: float = 2.5  # width of the soft edge
    glow: float = 0.06  # out-of-focus halo around the body, fraction of the signal
    glow_sigma: float = 10.0  # px
    gain: float = 0.5  # gray levels per photo-electron (Poisson part of the noise)
    read_noise: float = 1.0  # gray levels (Gaussian part)
    offset: float = 0.5  # camera black level
    rest_brightness: float = 1.0  # a resting segment's brightness; activity brings it to 1 + dff

    def scaled(self, factor: float) -> Look:
        """The same look for a picture `factor` times the paper's 500 px/mm."""
        return Look(
            signal=self.signal,
            dff=self.dff,
            background=self.background,
            blur_sigma=max(0.5, self.blur_sigma * factor),
            edge_px=max(1.0, self.edge_px * factor),
            glow=self.glow,
            glow_sigma=max(1.5, self.glow_sigma * factor),
            gain=self.gain,
            read_noise=self.read_noise,
            offset=self.offset,
            rest_brightness=self.rest_brightness,
        )


def body_texture(rng: np.random.Generator) -> np.ndarray:
    """A larva's fixed muscle texture in body coordinates (along, across): values around 1.

    Smoothed much more along the body than across it, so it shows as longitudinal fibres.
    """
    shape = (N_SEGMENTS * _TEXTURE_PER_SEGMENT, _TEXTURE_ACROSS)
    noise = gaussian_filter(rng.standard_normal(shape), sigma=(4.0, 1.0), mode="wrap")
    blotches = gaussian_filter(rng.standard_normal(shape), sigma=(14.0, 5.0), mode="wrap")
    tex = 1.0 + 0.05 * noise / noise.std() + 0.15 * blotches / blotches.std()
    return np.clip(tex, 0.6, 1.4).astype(np.float32)


def cross_profile(x: np.ndarray) -> np.ndarray:
    """Brightness across the body at |x| = distance from the midline / half width (0..1).

    The fluorescent muscles form a shell: projected, a hollow cylinder (inner radius 0.8) is
    brightest near its sides; mixed with a solid part (gut, fat body autofluorescence) so the
    midline is darker but not dark (about half the sides, as in the real crop).
    """
    x2 = np.minimum(x * x, 1.0)
    solid = np.sqrt(1.0 - x2)
    shell = (solid - np.sqrt(np.maximum(0.64 - x2, 0.0))) / 0.6
    return 0.25 * solid + 0.75 * shell


def clean_background(width: int, height: int, look: Look) -> np.ndarray:
    """The dish without nuisances: a slightly uneven illumination, falling off by 30 % towards
    the corners (H, W) float32."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((xx - width / 2) ** 2 + (yy - height / 2) ** 2) / (0.5 * max(width, height)) ** 2
    return (look.background * (1.0 - 0.15 * r2)).astype(np.float32)


class Renderer:
    """Draws frames of one video: a fixed frame size, look, texture and noise stream, and
    optionally a scene of nuisances (stages/simulation/nuisance.py) under and around the larva.
    """

    def __init__(
        self,
        width: int,
        height: int,
        look: Look,
        texture: np.ndarray,
        noise_rng: np.random.Generator,
        scene: Scene | None = None,
    ):
        self.width, self.height, self.look = width, height, look
        self.texture = texture
        self.rng = noise_rng
        self.scene = scene
        self.background = clean_background(width, height, look)
        # Outside the larva the picture is background plus camera noise (a handful of photons
        # per pixel: a Gaussian approximation of its Poisson-Gaussian noise). Drawing that for
        # every pixel of every frame dominated the render time, so a bank of noise frames is drawn
        # once, slightly larger than the frame, and each frame takes a random window of a random
        # one: 16 x 33 x 33 different backgrounds, which no downstream stage can tell apart.
        # A scene's static layer has texture that a shifted window would tear at the edges of
        # the redrawn boxes, so there the bank holds unit noise, scaled and added to the
        # layer of the frame's focus level in place.
        n_bank = 16 if width * height <= 1_000_000 else 4
        pad = _BANK_PAD
        if scene is None:
            sd = np.sqrt(look.gain * self.background + look.read_noise**2)
            big = np.pad(self.background, pad, mode="reflect")
            big_sd = np.pad(sd, pad, mode="reflect")
            self.bank = [
                np.clip(
                    np.rint(
                        big
                        + look.offset
                        + big_sd * noise_rng.standard_normal(big.shape, np.float32)
                    ),
                    0,
                    255,
                ).astype(np.uint8)
                for _ in range(n_bank)
            ]
        else:
            shape = (height + 2 * pad, width + 2 * pad)
            self.bank = [noise_rng.standard_normal(shape, np.float32) for _ in range(n_bank)]
            self.static_sd = [
                np.sqrt(look.gain * np.maximum(layer, 0.0) + look.read_noise**2)
                for layer in scene.static
            ]
            self.static_dark = [layer + np.float32(look.offset) for layer in scene.static]
        blur = look.blur_sigma if scene is None else float(scene.blur_sigma.max(initial=0.0))
        self.margin = int(np.ceil(3 * max(blur, look.glow_sigma) + look.edge_px + 2))

    def box(self, keypoints: np.ndarray) -> tuple[int, int, int, int]:
        """Integer pixel box x0, y0, x1, y1 (exclusive) drawn around the body, in the frame."""
        poly = body_outline(keypoints)
        x0, y0 = np.floor(poly.min(axis=0)).astype(int) - self.margin
        x1, y1 = np.ceil(poly.max(axis=0)).astype(int) + self.margin + 1
        return max(x0, 0), max(y0, 0), min(x1, self.width), min(y1, self.height)

    def coverage(self, keypoints: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
        """Soft body coverage in [0, 1] inside `box`; 0.5 exactly on the outline."""
        x0, y0, x1, y1 = box
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        shift = 4  # sub-pixel vertex precision of fillPoly: 1/16 px
        # Pixel centres sit at integer coordinates, as in OpenCV: the box corner is (x0, y0).
        poly = np.round((body_outline(keypoints) - [x0, y0]) * (1 << shift))
        cv2.fillPoly(mask, [poly.astype(np.int32)], 1, lineType=cv2.LINE_8, shift=shift)
        inside = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        outside = cv2.distanceTransform(1 - mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        signed = np.where(mask > 0, inside - 0.5, 0.5 - outside)
        return np.clip(0.5 + signed / self.look.edge_px, 0.0, 1.0).astype(np.float32)

    def signal(
        self,
        keypoints: np.ndarray,
        calcium: np.ndarray,
        bleach: float,
        box: tuple[int, int, int, int],
        blur_sigma: float | None = None,
    ) -> np.ndarray:
        """The noise-free fluorescence (gray levels above background) inside `box`, blurred
        (by the look's blur, or by `blur_sigma` where the focus drifts)."""
        look = self.look
        x0, y0 = box[:2]
        alpha = self.coverage(keypoints, box)
        nodes = centerline(keypoints)
        half = 0.5 * widths(keypoints)
        # Dense centerline and its half width; the tips get a small width so the profile is
        # defined in the caps (the outline there is the rounded tail / pointed head).
        spine = dense_centerline(nodes, SAMPLES_PER_SEGMENT) - [x0, y0]
        node_half = np.concatenate([[0.6 * half[0]], half, [0.35 * half[-1]]])
        s_samples = np.arange(len(spine)) / SAMPLES_PER_SEGMENT  # in segments, 0..11
        spine_half = np.interp(s_samples, np.arange(len(node_half)), node_half)
        tangent = np.gradient(spine, axis=0)
        step = np.linalg.norm(tangent, axis=1)
        tangent = tangent / np.maximum(step, 1e-9)[:, None]

        # Nearest centerline sample of every pixel, by a labelled distance transform (OpenCV).
        seeds = np.ones(alpha.shape, np.uint8)
        ij = np.round(spine).astype(int)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < alpha.shape[1]) & (ij[:, 1] >= 0)
        inside &= ij[:, 1] < alpha.shape[0]
        seeds[ij[inside, 1], ij[inside, 0]] = 0
        _, labels = cv2.distanceTransformWithLabels(
            seeds, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
        )
        lut = np.zeros(labels.max() + 1, np.intp)
        lut[labels[ij[inside, 1], ij[inside, 0]]] = np.nonzero(inside)[0]
        nearest = lut[labels]

        yy, xx = np.mgrid[0 : alpha.shape[0], 0 : alpha.shape[1]].astype(np.float32)
        dx, dy = xx - spine[nearest, 0], yy - spine[nearest, 1]
        tx, ty = tangent[nearest, 0], tangent[nearest, 1]
        along = (dx * tx + dy * ty) / np.maximum(step[nearest], 1e-9)
        s = np.clip(s_samples[nearest] + along / SAMPLES_PER_SEGMENT, 0.0, N_SEGMENTS - 1e-6)
        lateral = (tx * dy - ty * dx) / spine_half[nearest]  # signed, +-1 at the sides

        # Segment bands: darker at the boundaries between segments.
        frac = s - np.floor(s)
        boundary = np.minimum(frac, 1.0 - frac)
        bands = 1.0 - 0.16 * np.exp(-((boundary / 0.15) ** 2))
        # Muscle texture, fixed to the body.
        ti = np.minimum((s * _TEXTURE_PER_SEGMENT).astype(np.intp), self.texture.shape[0] - 1)
        tj = np.clip(
            ((lateral + 1.0) * 0.5 * (_TEXTURE_ACROSS - 1)).astype(np.intp), 0, _TEXTURE_ACROSS - 1
        )
        texture = self.texture[ti, tj]
        # Mouth hooks: a dark V just behind the head tip, and the dark rod behind it.
        from_tip = N_SEGMENTS - s  # segments from the head tip
        hooks = np.exp(-(((np.abs(lateral) - 0.3 * from_tip) / 0.1) ** 2)) * (from_tip < 0.45)
        rod = np.exp(-((lateral / 0.1) ** 2) - ((from_tip - 0.75) / 0.3) ** 2)
        head_marks = 1.0 - 0.7 * np.maximum(hooks * (from_tip > 0.08), 0.8 * rod)
        # Calcium: each segment brightens with its own contraction signal.
        centers = np.arange(N_SEGMENTS) + 0.5
        calcium = np.asarray(calcium)
        if look.rest_brightness == 1.0:
            level = 1.0 + look.dff * calcium
        else:  # dim at rest (a nuisance): activity brings a segment up to the same peak
            level = look.rest_brightness + (1.0 - look.rest_brightness + look.dff) * calcium
        brightness = np.interp(s, centers, level)

        body = cross_profile(np.abs(lateral)) * bands * texture * head_marks * brightness
        fluor = (look.signal * bleach) * alpha * body
        glow = cv2.GaussianBlur(alpha, (0, 0), look.glow_sigma) * (look.glow * look.signal * bleach)
        sigma = look.blur_sigma if blur_sigma is None else blur_sigma
        return cv2.GaussianBlur(fluor.astype(np.float32), (0, 0), sigma) + glow

    def _noisy(self, expected: np.ndarray) -> np.ndarray:
        """Exact Poisson photon counts plus Gaussian read noise, as 8-bit gray levels."""
        look = self.look
        photons = self.rng.poisson(np.maximum(expected, 0.0) / look.gain)
        read = look.read_noise * self.rng.standard_normal(photons.shape, np.float32)
        return np.clip(np.rint(look.gain * photons + read + look.offset), 0, 255).astype(np.uint8)

    def render(
        self,
        keypoints: np.ndarray,
        calcium: np.ndarray,
        bleach: float,
        t: int = 0,
        previous: np.ndarray | None = None,
    ) -> np.ndarray:
        """One noisy 8-bit frame (height, width) of the larva at `keypoints`.

        With a scene: `t` is the frame index (the scene's focus and drifting debris at that
        time) and `previous` the pose one frame earlier, over which the larva smears during the
        exposure.
        """
        if self.scene is not None:
            return self._render_scene(keypoints, calcium, bleach, t, previous)
        box = self.box(keypoints)
        x0, y0, x1, y1 = box
        k = self.rng.integers(len(self.bank))
        dy, dx = self.rng.integers(0, 2 * _BANK_PAD + 1, size=2)
        frame = self.bank[k][dy : dy + self.height, dx : dx + self.width].copy()
        expected = self.background[y0:y1, x0:x1] + self.signal(keypoints, calcium, bleach, box)
        frame[y0:y1, x0:x1] = self._noisy(expected)
        return frame

    def _render_scene(
        self,
        keypoints: np.ndarray,
        calcium: np.ndarray,
        bleach: float,
        t: int,
        previous: np.ndarray | None,
    ) -> np.ndarray:
        scene = self.scene
        level, sigma = int(scene.level[t]), float(scene.blur_sigma[t])
        k = self.rng.integers(len(self.bank))
        dy, dx = self.rng.integers(0, 2 * _BANK_PAD + 1, size=2)
        noise = self.bank[k][dy : dy + self.height, dx : dx + self.width]
        # OpenCV's add rounds and saturates into 8 bits in one pass (numpy takes four).
        frame = cv2.add(
            self.static_dark[level], cv2.multiply(self.static_sd[level], noise), dtype=cv2.CV_8U
        )

        # The poses the larva passes through during the exposure (one when it hardly moves).
        poses = [keypoints]
        if previous is not None and scene.exposure_frames > 0:
            share = min(scene.exposure_frames, 1.0)
            smear = share * float(np.abs(keypoints - previous).max())
            # A pose every pixel of travel: finer smears vanish in the optics' blur.
            n_sub = int(np.clip(np.ceil(smear), 1, 6))
            if n_sub > 1:
                poses = [previous + (keypoints - previous) * (1 - share * j / (n_sub - 1))
                         for j in range(n_sub)]  # fmt: skip
        boxes = [self.box(p) for p in poses]
        box = (min(b[0] for b in boxes), min(b[1] for b in boxes),
               max(b[2] for b in boxes), max(b[3] for b in boxes))  # fmt: skip

        # Drifting debris: drawn on its own, or with the larva where their boxes meet.
        reach = 3 * sigma + 2
        with_larva = []
        for j, index in enumerate(scene.drifting):
            x, y = scene.debris_xy[t, j]
            ibox = item_box(x, y, scene.debris[index, 2] + reach, self.width, self.height)
            if ibox[0] >= ibox[2] or ibox[1] >= ibox[3]:
                continue
            if ibox[0] < box[2] and box[0] < ibox[2] and ibox[1] < box[3] and box[1] < ibox[3]:
                box = (min(box[0], ibox[0]), min(box[1], ibox[1]),
                       max(box[2], ibox[2]), max(box[3], ibox[3]))  # fmt: skip
                with_larva.append((index, x, y))
                continue
            self._add_light(frame, ibox, self._debris(index, x, y, ibox, sigma))

        x0, y0, x1, y1 = box
        larva = sum(self.signal(p, calcium, bleach, box, sigma) for p in poses) / len(poses)
        light = scene.excitation[y0:y1, x0:x1] * larva
        for index, x, y in with_larva:
            light += self._debris(index, x, y, box, sigma)
        self._add_light(frame, box, light)
        return frame

    def _add_light(self, frame: np.ndarray, box, light: np.ndarray) -> None:
        """Add `light` (expected gray levels) inside `box` of a frame that already holds the
        noisy background there, with the light's own Poisson shot noise: a sum of Poisson
        counts is a Poisson count, so this is the noise of the whole."""
        patch = frame[box[1] : box[3], box[0] : box[2]]
        gain = self.look.gain
        counts = gain * self.rng.poisson(np.maximum(light, 0.0) / gain).astype(np.float32)
        patch[...] = cv2.add(patch, counts, dtype=cv2.CV_8U)

    def _debris(self, index: int, x: float, y: float, box, sigma: float) -> np.ndarray:
        """A drifting debris item's light inside `box`, lit, blurred."""
        scene = self.scene
        light = debris_signal(scene.parts_of(index), float(scene.debris[index, 3]), x, y, box)
        light = cv2.GaussianBlur(light, (0, 0), sigma)
        return light * scene.excitation[box[1] : box[3], box[0] : box[2]]


def calcium_trace(
    shortening: np.ndarray,
    fps: float,
    peak_shortening: float = 0.5,
    rise_s: float = 0.06,
    decay_s: float = 0.35,
) -> np.ndarray:
    """GCaMP signal (T, 11) in [0, 1] from segment shortening (T, 11), one row per frame.

    Muscle activity is taken as the shortening relative to a full contraction; the indicator
    follows it with first-order kinetics, fast up (rise 50-75 ms) and slow down (decay 1-5 /s:
    0.35 s), as GCaMP6 does (Chen 2013). A recursive filter: each frame depends on the last.
    """
    drive = np.clip(np.asarray(shortening, dtype=np.float64) / peak_shortening, 0.0, 1.0)
    up, down = 1.0 - np.exp(-1.0 / (fps * rise_s)), 1.0 - np.exp(-1.0 / (fps * decay_s))
    out = np.empty_like(drive)
    level = np.zeros(drive.shape[1])
    for t, target in enumerate(drive):
        rate = np.where(target > level, up, down)
        level = level + rate * (target - level)
        out[t] = level
    return out.astype(np.float32)
