"""Demo-only scoring of the smoothing stage against the simulator's truth.

Reads, per video, the estimated poses (`poses`, with their source frames), the smoothed poses
and the truth, and records how much the smoothing helped: NMPJPE against the truth before and
after, the jitter measure before and after, and the peristaltic wave kept (segment-length
oscillation amplitude, smoothed / truth). The smooth stage itself never sees the truth.
"""

from __future__ import annotations

import json
from fractions import Fraction

import numpy as np
import pandas as pd
from scipy.signal import butter, resample_poly, sosfiltfilt

from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages.common.larvaworld import TRACK_FPS, load_tracks
from stages.common.skeleton import body_length, nmpjpe, segment_lengths
from stages.dataset.filters import Params as SmoothParams
from stages.dataset.filters import jitter_measure, smooth_table, true_runs, wave_amplitude
from stages.formats import posetable
from stages.formats.truth import truth_at

SCORES_FILE = "scores.json"


def add_jitter(kp: np.ndarray, jitter: float, rng: np.random.Generator) -> np.ndarray:
    """kp (T, 22, 2) plus independent Gaussian error whose expected NMPJPE is `jitter`: the
    error of independent per-frame estimates, to measure smoothing on known poses.

    For an isotropic 2-D Gaussian of per-coordinate sigma, E||e|| = sigma * sqrt(pi / 2), so
    sigma = jitter * L / sqrt(pi / 2) with L each frame's true body length.
    """
    kp = np.asarray(kp, dtype=np.float64)
    sigma = jitter * body_length(kp) / np.sqrt(np.pi / 2)
    noise = rng.standard_normal(kp.shape) * sigma[..., None, None]
    return (kp + noise).astype(np.float32)


def wave_gain(estimates: list[np.ndarray], truths: list[np.ndarray]) -> float:
    """Share of the true segment-length oscillation that the estimates reproduce: the
    regression slope of estimated on true segment lengths (per clip, mean removed). Unlike the
    amplitude ratio it is not raised by leftover independent error."""
    num = den = 0.0
    for est, true in zip(estimates, truths, strict=True):
        e, t = segment_lengths(est), segment_lengths(true)
        ok = np.isfinite(e).all(axis=-1) & np.isfinite(t).all(axis=-1)
        e, t = e[ok] - e[ok].mean(axis=0), t[ok] - t[ok].mean(axis=0)
        num += float((e * t).sum())
        den += float((t * t).sum())
    return num / den if den else float("nan")


def score(
    truths: list[np.ndarray], jittered: list[np.ndarray], smoothed: list[np.ndarray]
) -> dict[str, float]:
    """The smoothing figures over clips given as aligned (T, 22, 2) arrays (consecutive frames)."""

    def mean_nmpjpe(estimates):
        values = np.concatenate([nmpjpe(e, t) for e, t in zip(estimates, truths, strict=True)])
        return float(np.nanmean(values))

    true_amplitude = wave_amplitude(truths)
    return {
        "smooth.nmpjpe_before": mean_nmpjpe(jittered),
        "smooth.nmpjpe_after": mean_nmpjpe(smoothed),
        "smooth.jitter_truth": jitter_measure(truths),
        "smooth.jitter_before": jitter_measure(jittered),
        "smooth.jitter_after": jitter_measure(smoothed),
        "smooth.wave_amplitude_ratio_before": wave_amplitude(jittered) / true_amplitude,
        "smooth.wave_amplitude_ratio": wave_amplitude(smoothed) / true_amplitude,
        "smooth.wave_gain": wave_gain(smoothed, truths),
    }


def _aligned_clips(jittered: pd.DataFrame, truth: pd.DataFrame, smoothed: pd.DataFrame, path):
    """Per clip, the truth, jittered and smoothed poses on the truth's frames."""
    keys = ["clip", "frame"]
    coords = list(posetable.COORD_COLUMNS)
    merged = truth[keys + coords].merge(
        jittered[keys + coords], on=keys, how="left", suffixes=("", "_j"), validate="1:1"
    )
    merged = merged.merge(
        smoothed[keys + coords].rename(columns={c: f"{c}_s" for c in coords}),
        on=keys,
        how="left",
        validate="1:1",
    )
    if merged[[f"{c}_s" for c in coords]].isna().all(axis=1).all() and len(merged):
        raise InputError(path, "the smoothed poses share no frame with the truth")
    out = []
    for _, rows in merged.sort_values(keys).groupby("clip", sort=True):
        arrays = [rows[[f"{c}{s}" for c in coords]].to_numpy(np.float64) for s in ("", "_j", "_s")]
        out.append([a.reshape(len(rows), -1, 2) for a in arrays])
    return out


def run(ctx: Context) -> None:
    poses_root, smoothed_root = ctx.inputs["poses"], ctx.inputs["smoothed"]
    folders = [f for f in poses_root.iterdir() if f.is_dir() and not f.name.startswith(".")]
    videos = sorted(f.name for f in folders)
    if not videos:
        raise InputError(poses_root, "no per-video pose folders")
    clips, per_video = [], []
    for video in videos:
        path = poses_root / video / posetable.FILE_NAME
        jittered = posetable.read(path)
        truth = truth_at(jittered, ctx.inputs["truth"] / video, path)
        smoothed_path = smoothed_root / video / posetable.FILE_NAME
        aligned = _aligned_clips(jittered, truth, posetable.read(smoothed_path), smoothed_path)
        clips += aligned
        per_video.append({"video": video, **score(*map(list, zip(*aligned, strict=True)))})
    totals = score(*map(list, zip(*clips, strict=True)))
    for name, value in totals.items():
        ctx.metric(name, value)
    (ctx.out / SCORES_FILE).write_text(json.dumps(totals, indent=1))
    pd.DataFrame(per_video).to_csv(ctx.out / "scores_per_video.csv", index=False)


STAGE = Stage(
    name="score-smooth",
    run=run,
    inputs=("poses", "smoothed", "truth"),
    outputs=("smooth_scores",),
    params=None,
    scope="once",
    doc="demo only: NMPJPE, jitter and wave amplitude of the smoothing against the truth",
)


def larvaworld_truth(
    fps: float = 3.0, stride_hz: float = 0.5, cutoff_hz: float = 3.0, px_per_mm: float = 100.0
) -> list[np.ndarray]:
    """Truth-like pose clips (pixels) from the dish01 tracks, slowed to a first-instar stride.

    The tracks carry their own tracking noise (a flat floor in the segment-length spectrum
    above ~2 Hz), so they are first low-passed at `cutoff_hz` (Butterworth, zero phase; twice
    the 1.42 Hz L3 stride). Slowing the 1.42 Hz stride to `stride_hz` and sampling at `fps`
    is sampling the original at fps * 1.42 / stride_hz.
    """
    rate = Fraction(fps * 1.42 / stride_hz / TRACK_FPS).limit_denominator(64)
    lowpass = butter(4, cutoff_hz, fs=TRACK_FPS, output="sos")
    clips = []
    for track in load_tracks("dish01"):
        kp = track.keypoints.astype(np.float64) * px_per_mm
        complete = np.isfinite(kp).all(axis=(1, 2))
        for start, stop in true_runs(complete):
            if stop - start < 64:  # too short for the zero-phase filter's padding
                continue
            clean = sosfiltfilt(lowpass, kp[start:stop], axis=0)
            clips.append(
                resample_poly(clean, rate.numerator, rate.denominator, axis=0, padtype="line")
            )
    return clips


def benchmark() -> dict[str, float]:
    """The smoothing figures on larvaworld dish01 poses at 3 FPS (0.5 Hz stride) with the
    default 1%-of-body-length jitter, through the smooth stage's default params."""
    truths = larvaworld_truth()
    rng = np.random.default_rng(0)
    jittered = [add_jitter(t, 0.01, rng).astype(np.float64) for t in truths]
    smoothed = []
    for k, kp in enumerate(jittered):
        table = posetable.make_table("v", f"c{k}", np.arange(len(kp)), np.arange(len(kp)) / 3, kp)
        out, _ = smooth_table(table, SmoothParams())
        smoothed.append(posetable.keypoints(out).astype(np.float64))
    return score(truths, jittered, smoothed)


if __name__ == "__main__":
    for key, value in benchmark().items():
        print(f"{key} = {value:.5g}")
