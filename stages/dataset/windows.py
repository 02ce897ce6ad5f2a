"""The DLPose dataset: smoothed pose clips cut into the 40-frame windows Path2Pose trains on.

Per clip (never across clips): windows of `window` consecutive frames every `step` frames
(paper 2.2.3: 5 initial + 35 synthesized frames, step 10). A window that still holds a missing
coordinate is dropped (counted in the card); a clip shorter than one window is skipped
(counted). Each window is shifted so that the head (keypoint 11) of its first frame is at the
origin; the split puts whole larvae (videos), or whole clips, on one side, so that no frame is
in both train and test; the train windows are augmented by quarter turns; one global scale
(max |coordinate| x 1.02 over all windows) brings every value into [-1, 1].

The same code builds the dataset from real larvaworld tracks: `dlpose dataset larvaworld`.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from fractions import Fraction
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
from scipy.signal import resample_poly

from pipeline.command import Command
from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages.common.larvaworld import TRACK_FPS, load_tracks
from stages.common.skeleton import HEAD, QUARTER_TURNS, rotate
from stages.dataset import filters
from stages.formats import posetable

#: Margin on the global scale (paper 2.2.3 and the public code): values stay inside (-1, 1).
SCALE_MARGIN = 1.02
#: The public Path2Pose code's data file: an .npz with `full_dict` = {"train", "test"} arrays
#: (n, 40, 22, 2) and `rate` = the scale; its loader unpickles it (np.load with pickling allowed)
#: and `full_dict.item()`. A dict inside an .npz is necessarily pickled, so dlpose writes this
#: file for people who run the authors' code, and never reads it (it reads train.npy/test.npy).
PATH2POSE_EXPORT = "path2pose_full_dict.npz"
WINDOW_COLUMNS = ["video", "clip", "first_frame", "rotation_deg"]


@dataclass(frozen=True)
class Params:
    window: int = 40  # 5 initial + 35 synthesized frames (paper 2.2.3)
    step: int = 10  # paper 2.2.3
    # Share of the split units (larvae, or clips) put in the test set, drawn with the stage's
    # seeded generator; ignored when test_videos names the test larvae explicitly.
    test_fraction: float = 0.2
    test_videos: tuple[str, ...] = ()
    # "video": a larva is wholly train or test (no larva seen in training is tested);
    # "clip": whole clips, for a dataset of one or two larvae.
    split_unit: Literal["video", "clip"] = "video"
    rotations: tuple[int, ...] = (0, 90, 180, 270)  # train augmentation (paper 2.2.3)

    def __post_init__(self):
        if self.window < 2:
            raise ValueError(f"window must be >= 2 frames, got {self.window}")
        if self.step < 1:
            raise ValueError(f"step must be >= 1 frame, got {self.step}")
        if not 0 <= self.test_fraction < 1:
            raise ValueError(f"test_fraction must be in [0, 1), got {self.test_fraction}")
        if not self.rotations or any(r not in QUARTER_TURNS for r in self.rotations):
            raise ValueError(f"rotations must be among 0, 90, 180, 270, got {self.rotations}")
        if len(set(self.rotations)) != len(self.rotations):
            raise ValueError(f"rotations must not repeat, got {self.rotations}")


def window_count(n_frames: int, window: int, step: int) -> int:
    """Windows of `window` frames every `step` frames in a clip of n_frames frames."""
    return (n_frames - window) // step + 1 if n_frames >= window else 0


def cut_windows(
    table: pd.DataFrame, window: int, step: int
) -> tuple[np.ndarray, pd.DataFrame, dict]:
    """All complete windows of every clip of a pose table.

    Returns (poses (n, window, 22, 2) float64 in the table's units, one row per window
    (video, clip, first_frame), counts). A clip is put on its regular frame grid first, so a
    window is always `window` consecutive frames; windows with a missing value are dropped.
    """
    arrays, rows = [], []
    short, dropped, candidates = [], 0, 0
    for clip_id, clip in posetable.clips(table):
        frames = np.arange(int(clip["frame"].iloc[0]), int(clip["frame"].iloc[-1]) + 1)
        grid = clip.set_index("frame").reindex(frames)
        kp = grid[list(posetable.COORD_COLUMNS)].to_numpy(np.float64).reshape(len(frames), -1, 2)
        n = window_count(len(frames), window, step)
        if n == 0:
            short.append(clip_id)
            continue
        candidates += n
        starts = np.arange(n) * step
        cut = kp[starts[:, None] + np.arange(window)[None, :]]
        complete = np.isfinite(cut).all(axis=(1, 2, 3))
        dropped += int((~complete).sum())
        arrays.append(cut[complete])
        video = str(clip["video"].iloc[0])
        rows += [(video, clip_id, int(frames[s])) for s in starts[complete]]
    poses = np.concatenate(arrays) if arrays else np.zeros((0, window, 22, 2))
    index = pd.DataFrame(rows, columns=["video", "clip", "first_frame"])
    counts = {
        "candidate_windows": candidates,
        "dropped_nan_windows": dropped,
        "skipped_short_clips": short,
    }
    return poses, index, counts


def choose_test(
    index: pd.DataFrame, p: Params, rng: np.random.Generator, source: Path | str
) -> np.ndarray:
    """Boolean mask of the test windows: whole videos (or clips) on the test side."""
    videos = sorted(set(index["video"]))
    if p.test_videos:
        unknown = sorted(set(p.test_videos) - set(videos))
        if unknown:
            raise InputError(
                source,
                f"the split leaves the test set empty: windows.test_videos names {unknown}, "
                f"which have no complete window here (the videos with windows: "
                f"{', '.join(videos)})",
            )
        test = index["video"].isin(p.test_videos).to_numpy()
    else:
        unit = "video" if p.split_unit == "video" else "clip"
        units = videos if unit == "video" else sorted(set(index["clip"]))
        n_test = round(p.test_fraction * len(units))
        if p.test_fraction > 0:
            n_test = max(n_test, 1)
        if n_test >= len(units):
            raise InputError(
                source,
                f"the split leaves no training data: {len(units)} {unit}(s) with windows and "
                f"{n_test} for testing; lower windows.test_fraction"
                + (" or set windows.split_unit=clip" if unit == "video" else ""),
            )
        chosen = set(np.asarray(units)[rng.permutation(len(units))[:n_test]])
        test = index[unit].isin(chosen).to_numpy()
    if not test.any():
        raise InputError(
            source,
            "the split leaves the test set empty: raise windows.test_fraction or name "
            "windows.test_videos (larvae that have at least one complete window)",
        )
    if test.all():
        raise InputError(
            source, "the split leaves no training data: name fewer windows.test_videos"
        )
    return test


def _card_markdown(card: dict) -> str:
    split = card["split"]
    lines = [
        f"# Dataset card: {card['name']}",
        "",
        f"Source: {card['source']}",
        "",
        "| | |",
        "|---|---|",
        f"| videos (larvae) | {card['videos']} |",
        f"| clips | {card['clips']} |",
        f"| frames in clips | {card['frames_in_clips']} |",
        f"| frames in windows | {card['frames']} |",
        f"| duration in windows | {card['duration_s'] / 60:.1f} min |",
        f"| frame rate | {card['fps']:.3g} FPS |",
        f"| window / step | {card['window']} / {card['step']} frames |",
        f"| scale | {card['scale']:.6g} {card['units']} |",
        f"| train windows | {split['train_windows']} ({split['train_windows_unrotated']} x "
        f"{len(split['rotations'])} rotations) |",
        f"| test windows | {split['test_windows']} |",
        f"| split by | {split['unit']} |",
        f"| test videos | {', '.join(split['test_videos'])} |",
        f"| annotated frames per round | {card['annotated_frames_per_round']} |",
        f"| NMPJPE | {card['nmpjpe']} |",
        f"| behaviour mix | {card['behaviour_mix']} |",
        f"| clips skipped (shorter than one window) | {len(card['skipped_short_clips'])} |",
        f"| windows dropped (missing values) | {card['dropped_nan_windows']} |",
        "",
        "Files: train.npy, test.npy (float32, (n, window, 22, 2), head of the first frame at the "
        "origin, divided by the scale); scale.json; train_windows.csv, test_windows.csv (one row "
        "per array row); poses.csv (the pose table of all frames in windows, in the source "
        f"units); {PATH2POSE_EXPORT} (for the public Path2Pose code).",
        "",
    ]
    return "\n".join(lines)


def build_dataset(
    table: pd.DataFrame,
    p: Params,
    rng: np.random.Generator,
    out: Path,
    *,
    name: str = "dlpose",
    source: str = "smoothed pose tables",
    units: str = "px",
    nmpjpe: float | None = None,
    annotated_frames_per_round: dict[str, int] | None = None,
    behaviour_mix: dict[str, float] | None = None,
    input_path: Path | str = "smoothed",
    notes: dict | None = None,
) -> dict:
    """Cut, split, normalize and write the dataset into `out`; returns the card (a dict)."""
    kp, index, counts = cut_windows(table, p.window, p.step)
    if len(index) == 0:
        raise InputError(
            input_path,
            f"no complete window of {p.window} frames in any clip "
            f"({len(counts['skipped_short_clips'])} clips shorter than one window, "
            f"{counts['dropped_nan_windows']} windows with missing values); lower windows.window",
        )
    test = choose_test(index, p, rng, input_path)
    shifted = kp - kp[:, :1, HEAD : HEAD + 1, :]
    # Quarter turns about the origin keep max |coordinate|, so the scale is that of the
    # unrotated windows; every value / scale is then within 1 / 1.02 of zero.
    scale = float(np.abs(shifted).max() * SCALE_MARGIN)
    train_rows, test_rows = index[~test], index[test]
    train = np.concatenate([rotate(shifted[~test], r) for r in p.rotations]) / scale
    train_index = pd.concat(
        [train_rows.assign(rotation_deg=r) for r in p.rotations], ignore_index=True
    )
    test_arr = shifted[test] / scale
    test_index = test_rows.assign(rotation_deg=0).reset_index(drop=True)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "train.npy", train.astype(np.float32))
    np.save(out / "test.npy", test_arr.astype(np.float32))
    (out / "scale.json").write_text(json.dumps({"scale": scale, "units": units}, indent=1))
    train_index[WINDOW_COLUMNS].to_csv(out / "train_windows.csv", index=False)
    test_index[WINDOW_COLUMNS].to_csv(out / "test_windows.csv", index=False)
    np.savez(
        out / PATH2POSE_EXPORT,
        full_dict={"train": train.astype(np.float32), "test": test_arr.astype(np.float32)},
        rate=scale,
    )

    used = set()
    for row in index.itertuples(index=False):
        used.update((row.clip, f) for f in range(row.first_frame, row.first_frame + p.window))
    keys = list(zip(table["clip"], table["frame"], strict=True))
    frames_used = table[[k in used for k in keys]].reset_index(drop=True)
    posetable.write(frames_used, out / posetable.FILE_NAME)

    # Seconds per frame, from the frame numbers and times of each clip.
    steps = [
        np.diff(c["time_s"].to_numpy()) / np.diff(c["frame"].to_numpy())
        for _, c in posetable.clips(frames_used)
        if len(c) > 1
    ]
    frame_time = float(np.median(np.concatenate(steps)))
    card = {
        "name": name,
        "source": source,
        "videos": int(table["video"].nunique()),
        "video_ids": sorted(set(table["video"])),
        "clips": int(table["clip"].nunique()),
        "frames_in_clips": len(table),
        "frames": len(frames_used),
        "duration_s": len(frames_used) * frame_time,
        "fps": 1.0 / frame_time,
        "window": p.window,
        "step": p.step,
        "scale": scale,
        "units": units,
        "annotated_frames_per_round": annotated_frames_per_round or "not yet",
        "nmpjpe": nmpjpe if nmpjpe is not None else "not known",
        "behaviour_mix": behaviour_mix or "not known",
        "split": {
            "unit": "video" if p.test_videos else p.split_unit,
            "test_fraction": None if p.test_videos else p.test_fraction,
            "train_videos": sorted(set(train_rows["video"])),
            "test_videos": sorted(set(test_rows["video"])),
            "train_clips": int(train_rows["clip"].nunique()),
            "test_clips": int(test_rows["clip"].nunique()),
            "rotations": list(p.rotations),
            "train_windows": len(train),
            "train_windows_unrotated": len(train_rows),
            "test_windows": len(test_arr),
        },
        "candidate_windows": counts["candidate_windows"],
        "skipped_short_clips": counts["skipped_short_clips"],
        "dropped_nan_windows": counts["dropped_nan_windows"],
        "params": asdict(p),
        **(notes or {}),
    }
    (out / "card.json").write_text(json.dumps(card, indent=1))
    (out / "card.md").write_text(_card_markdown(card))
    return card


def read_pose_tables(root: Path) -> pd.DataFrame:
    """All per-video pose tables under an artifact root (<root>/<video>/poses.csv)."""
    folders = sorted(f for f in root.iterdir() if f.is_dir() and not f.name.startswith("."))
    tables = [posetable.read(f / posetable.FILE_NAME) for f in folders]
    if not tables:
        raise InputError(root, "no per-video pose tables (<video>/poses.csv)")
    return pd.concat(tables, ignore_index=True)


def run(ctx: Context) -> None:
    root = ctx.inputs["smoothed"]
    table = read_pose_tables(root)
    card = build_dataset(table, ctx.params, ctx.rng, ctx.out, input_path=root)
    for clip in card["skipped_short_clips"]:
        ctx.warn(f"clip {clip} is shorter than one window: skipped")
    if card["dropped_nan_windows"]:
        ctx.warn(f"{card['dropped_nan_windows']} windows with missing values dropped")
    ctx.metric("dataset.windows_train", card["split"]["train_windows"])
    ctx.metric("dataset.windows_test", card["split"]["test_windows"])


STAGE = Stage(
    name="windows",
    run=run,
    inputs=("smoothed",),
    outputs=("dataset",),
    params=Params,
    scope="once",
    doc="40/10 windows, head origin, [-1, 1] scale, rotations, split by larva: the dataset",
)


# --- The same dataset from the real larvaworld tracks --------------------------------------

#: Default frame rate for the larvaworld dataset. The tracks are third-instar larvae striding
#: at ~1.4 Hz, about 3x faster than DLPose's first instars (~0.4-0.5 Hz) filmed at 3 FPS. 8 FPS
#: keeps DLPose's ~6 frames per stride, so a 40-frame window spans ~7 strides as it does in
#: DLPose (40 frames / 3 FPS x 0.5 Hz), and 16 Hz / 8 FPS is an exact 2:1 decimation.
LARVAWORLD_FPS = 8.0
#: Tracked runs shorter than this many 16-Hz frames (1 s) are too short to resample or cut.
MIN_RUN_FRAMES = 16


def track_table(track, fps: float) -> pd.DataFrame:
    """A larvaworld track as a pose table at `fps`: one clip per tracked (NaN-free) run.

    Resampled with scipy's polyphase filter (anti-aliased; `padtype="line"` so the clip ends
    do not droop towards zero). Frames are numbered at the new rate from the track's start.
    """
    ratio = Fraction(fps / track.fps).limit_denominator(100)
    video = track.name.replace("/", "_")
    complete = np.isfinite(track.keypoints).all(axis=(1, 2))
    parts = []
    for start, stop in filters.true_runs(complete):
        if stop - start < MIN_RUN_FRAMES:
            continue
        kp = resample_poly(
            track.keypoints[start:stop].astype(np.float64),
            ratio.numerator,
            ratio.denominator,
            axis=0,
            padtype="line",
        )
        first = int(np.ceil(start * fps / track.fps))
        frame = first + np.arange(len(kp))
        time_s = start / track.fps + np.arange(len(kp)) / fps
        parts.append(posetable.make_table(video, f"{video}_c{len(parts):02d}", frame, time_s, kp))
    if not parts:
        return posetable.make_table(video, "", np.zeros(0), np.zeros(0), np.zeros((0, 22, 2)))
    return pd.concat(parts, ignore_index=True)


def larvaworld_dataset(out: Path, fps: float = LARVAWORLD_FPS, seed: int = 0) -> dict:
    """The dataset from the 38 real tracks: dish01 for training, dish02 for testing."""
    if not 0 < fps <= TRACK_FPS:
        raise InputError("--fps", f"must be in (0, {TRACK_FPS:g}] (the tracks' rate), got {fps}")
    tracks = load_tracks()
    smoothed, summaries = [], []
    for track in tracks:
        table = track_table(track, fps)
        if table.empty:
            continue
        table, summary = filters.smooth_table(table, filters.Params())
        smoothed.append(table)
        summaries.append(summary)
    table = pd.concat(smoothed, ignore_index=True)
    test_videos = tuple(sorted({v for v in table["video"] if v.startswith("dish02")}))
    p = Params(test_videos=test_videos)
    frames = sum(s["frames_out"] for s in summaries)
    jitter = {
        key: sum(s[key] * s["frames_out"] for s in summaries) / frames
        for key in ("jitter_before", "jitter_after")
    }
    card = build_dataset(
        table,
        p,
        np.random.default_rng(seed),
        out,
        name="larvaworld",
        source=(
            f"38 real L3 tracks (Schleyer lab, larvaworld wheel), 16 Hz resampled to {fps:g} "
            "FPS, smoothed with the smooth stage's defaults; dish01 train, dish02 test"
        ),
        units="mm",
        input_path="larvaworld",
        notes={"smooth": {**asdict(filters.Params()), **jitter}},
    )
    return card


def _configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", choices=["larvaworld"], help="where the poses come from")
    parser.add_argument("--out", type=Path, required=True, help="dataset folder to write")
    parser.add_argument(
        "--fps", type=float, default=LARVAWORLD_FPS, help=f"frame rate (default {LARVAWORLD_FPS:g})"
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")


def _run_command(args: argparse.Namespace) -> int:
    card = larvaworld_dataset(args.out, fps=args.fps, seed=args.seed)
    split = card["split"]
    print(
        f"{args.out}: {split['train_windows']} train windows ({len(split['train_videos'])} "
        f"larvae), {split['test_windows']} test windows ({len(split['test_videos'])} larvae)"
    )
    return 0


COMMAND = Command(
    name="dataset",
    help="build a DLPose-style dataset from another pose source (larvaworld: real tracks)",
    configure=_configure,
    run=_run_command,
)
