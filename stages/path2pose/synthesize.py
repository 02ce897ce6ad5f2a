"""synthesize: arbitrarily long Path2Pose motion along a real or a hand-drawn head path.

Long sequences (paper 2.5): the guiding path is cut into non-overlapping 35-frame pieces. For
each piece the current 5 initial poses and the piece's path are shifted so that the head of
the first initial frame is at the origin (the frame the windows were trained in), the piece
is synthesized and shifted back, and its last 5 frames become the next initial poses. The
result is the 5 initial frames followed by 35 x k synthesized ones (4 pieces: 145 frames).
A path that is not a whole number of pieces is still walked to its end: its last piece's
guide is extended along the path's last direction, and the output is cut where the path ends
(said in a warning for a drawn path).

Two sources of paths:
(a) the dataset's test set: consecutive test windows of one clip are stitched back into long
    real sequences; their first 5 frames and real head path drive the model, and the real
    sequence is kept as the counterpart (per-piece path NMPJPE and CC);
(b) a hand-drawn polyline (the paper's future work): a CSV (columns x, y) or JSON (a list of
    [x, y], or {"points": [...]}) in body lengths or pixels, walked at a real speed profile
    (real per-frame head-speed series from the training windows, kept in the checkpoint)
    and smoothed, started from a real initial pose turned to face the path.

Output artifact `synthesis` (all coordinates in the dataset's units, scale.json, i.e. px):
`dataset_synth.npy` / `dataset_real.npy` (n, 5 + 35 k, 22, 2), `dataset_guide.npy`
(n, 35 k, 2), `dataset_sequences.csv` (sequence, video, clip, first_frame), `pieces.csv`
(sequence, piece, path_nmpjpe, path_cc), `dataset_NNN.gif`; with a drawn path also
`drawn_synth.npy` (1, 5 + N, 22, 2), `drawn_guide.npy` (1, N, 2), `drawn.gif`. The GIFs
draw the larva as stages/drawing.py does (real and synthesized side by side where a real
sequence exists), in the dataset's units.
"""

from __future__ import annotations

import argparse
import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
import torch
from scipy.ndimage import gaussian_filter1d
from torch import nn

from pipeline.command import Command
from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages import drawing
from stages.path2pose.inference import InferenceGenerator
from stages.path2pose.metrics import path_cc, path_nmpjpe
from stages.path2pose.model import Generator, check_shape
from stages.path2pose.train import CHECKPOINT, config_of, load_checkpoint, load_windows
from stages.skeleton import HEAD, body_length, centerline

Units = Literal["body_lengths", "px"]
Precision = Literal["fp32", "bf16"]
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


@dataclass(frozen=True)
class Params:
    n_pieces: int = 4  # the paper's example: 4 pieces, 145 frames
    n_sequences: int = 10  # long test sequences synthesized in mode (a)
    n_animations: int = 3  # of which this many are also drawn as GIFs
    path_file: str | None = None  # mode (b): a polyline CSV / JSON
    path_units: Units = "body_lengths"
    path_smoothing: float = 1.5  # Gaussian sigma (frames) applied to the walked path
    fps: float = 3.0  # GIF frame rate when the dataset card gives none (DLPose: 3 FPS)
    # "fp32": the trained generator's function (folded into InferenceGenerator); "bf16": its
    # matmuls in bfloat16, faster on AMX CPUs but ~1e-2 off (see bench.py for both figures).
    precision: Precision = "fp32"

    def __post_init__(self):
        for name in ("n_pieces", "n_sequences"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_animations < 0:
            raise ValueError(f"n_animations must be >= 0, got {self.n_animations}")
        if self.path_smoothing < 0:
            raise ValueError(f"path_smoothing must be >= 0, got {self.path_smoothing}")
        if not self.fps > 0:
            raise ValueError(f"fps must be > 0, got {self.fps}")
        if self.precision not in DTYPES:
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {self.precision!r}")


# ------------------------------------------------------------------------ the recursion


def extend_path(path: torch.Tensor, start: torch.Tensor, extra: int) -> torch.Tensor:
    """The path (B, N, 2) continued by `extra` frames along its last direction at its recent
    speed (the mean step of its last 5 frames; `start` (B, 2), the head before the path's first
    frame, stands in for a path of one frame), so a last, partial piece sees a guide that goes
    on as the drawn one went, not one that stops dead."""
    if extra == 0:
        return path
    before = torch.cat([start[:, None], path], dim=1)[:, -6:]
    step = (before[:, -1] - before[:, 0]) / (before.shape[1] - 1)
    ahead = torch.arange(1, extra + 1, device=path.device, dtype=path.dtype)
    return torch.cat([path, path[:, -1:] + ahead[None, :, None] * step[:, None]], dim=1)


@torch.inference_mode()
def synthesize_long(G: nn.Module, init: torch.Tensor, path: torch.Tensor) -> torch.Tensor:
    """Poses (B, 5 + N, 22, 2) for initial poses (B, 5, 22, 2) and a path (B, N, 2), N >= 1.

    G is a Generator or an InferenceGenerator (the same function, faster). The path is walked
    in ceil(N / 35) whole pieces; when N is not a multiple of 35 the last piece's guide is
    extended along the path's last direction (extend_path) and its output is cut where the
    path ends, so every path frame is synthesized. Each piece is synthesized in the frame of
    its first initial head; the initial frames of piece k + 1 are exactly the last 5 output
    frames of piece k.
    """
    cfg = G.cfg
    check_shape("init", init, (cfg.n_init, cfg.n_keypoints, 2))
    if path.ndim != 3 or path.shape[-1] != 2 or path.shape[0] != init.shape[0]:
        raise ValueError(f"path must have shape ({init.shape[0]}, N, 2), got {tuple(path.shape)}")
    n_frames = path.shape[1]
    if n_frames == 0:
        raise ValueError("path has 0 frames: nothing to synthesize")
    n_pieces = -(-n_frames // cfg.n_synth)
    path = extend_path(path, init[:, -1, HEAD], n_pieces * cfg.n_synth - n_frames)
    G.eval()
    frames = [init]
    for k in range(n_pieces):
        offset = init[:, 0, HEAD]  # (B, 2): the head of the first initial frame
        piece = path[:, k * cfg.n_synth : (k + 1) * cfg.n_synth]
        local = G(piece - offset[:, None], init - offset[:, None, None])
        frames.append(local + offset[:, None, None])
        init = frames[-1][:, -cfg.n_init :]
    return torch.cat(frames, dim=1)[:, : cfg.n_init + n_frames]


def piece_scores(synth: np.ndarray, real: np.ndarray, n_init: int, n_synth: int) -> pd.DataFrame:
    """Per sequence and piece: path NMPJPE and CC of the synthesized head against the real, and
    the synthesized body length over the real one (a recursion that drifts shrinks the body)."""
    rows = []
    n_pieces = (synth.shape[1] - n_init) // n_synth
    for k in range(n_pieces):
        frames = slice(n_init + k * n_synth, n_init + (k + 1) * n_synth)
        nmpjpe = path_nmpjpe(synth[:, frames, HEAD], real[:, frames])
        cc = path_cc(real[:, frames, HEAD], synth[:, frames, HEAD])
        length = body_length(synth[:, frames]).mean(axis=1) / body_length(real[:, frames]).mean(
            axis=1
        )
        rows += [
            {"sequence": i, "piece": k + 1, "path_nmpjpe": e, "path_cc": c, "body_length_ratio": r}
            for i, (e, c, r) in enumerate(zip(nmpjpe, cc, length, strict=True))
        ]
    return pd.DataFrame(rows)


# ------------------------------------------------------------ (a) long real test sequences


def stitch(windows: np.ndarray, step: int) -> np.ndarray:
    """Consecutive head-origin windows (m, W, 22, 2), `step` frames apart, as one sequence
    (W + (m - 1) step, 22, 2) in the first window's frame: window i + 1 starts at frame `step`
    of window i, whose head there is window i + 1's origin."""
    origin = np.zeros(2, dtype=np.float64)
    parts = [windows[0].astype(np.float64)]
    for previous, window in itertools.pairwise(windows):
        origin = origin + previous[step, HEAD]
        parts.append(window[len(window) - step :] + origin)
    return np.concatenate(parts).astype(np.float32)


def long_test_sequences(
    test: np.ndarray, table: pd.DataFrame, n_frames: int, stride: int | None = None
) -> tuple[np.ndarray, pd.DataFrame]:
    """Real sequences of n_frames frames stitched from consecutive test windows, starting every
    `stride` frames (rounded up to the windows' step; default n_frames: no overlap).

    Returns (n, n_frames, 22, 2) and their (video, clip, first_frame) rows; n may be 0.
    """
    window = test.shape[1]
    sequences, rows = [], []
    for (video, clip), group in table.reset_index(drop=True).groupby(["video", "clip"], sort=True):
        group = group.sort_values("first_frame")
        first = group["first_frame"].to_numpy()
        steps = np.diff(first)
        if len(steps) == 0:
            continue
        step = int(np.median(steps))
        if not 0 < step < window:
            continue
        # Runs of windows exactly `step` apart.
        breaks = np.flatnonzero(steps != step) + 1
        for run in np.split(np.arange(len(first)), breaks):
            need = 1 + max(0, -(-(n_frames - window) // step))  # windows covering n_frames
            hop = -(-(stride or n_frames) // step)  # windows from one sequence to the next
            for start in range(0, len(run) - need + 1, hop):
                idx = group.index.to_numpy()[run[start : start + need]]
                sequences.append(stitch(test[idx], step)[:n_frames])
                rows.append({"video": video, "clip": clip, "first_frame": int(first[run[start]])})
    shape = (0, n_frames, *test.shape[2:])
    return (np.stack(sequences) if sequences else np.zeros(shape, np.float32)), pd.DataFrame(rows)


# ----------------------------------------------------------------- (b) hand-drawn paths


def read_polyline(path: str | Path) -> np.ndarray:
    """Points (P, 2) of a polyline: CSV with columns x, y (or two unnamed columns), or JSON."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "path file not found")
    try:
        if path.suffix.lower() == ".json":
            doc = json.loads(path.read_text())
            points = np.asarray(doc["points"] if isinstance(doc, dict) else doc, dtype=np.float64)
        else:
            table = pd.read_csv(path)
            if not {"x", "y"} <= set(table.columns):
                table = pd.read_csv(path, header=None)
                table.columns = ["x", "y", *table.columns[2:]]
            points = table[["x", "y"]].to_numpy(dtype=np.float64)
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(path, f"not a polyline (CSV x,y or JSON list of [x, y]): {exc}") from None
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 2:
        raise InputError(path, f"a polyline needs at least 2 points (x, y), got {points.shape}")
    if not np.isfinite(points).all():
        raise InputError(path, "polyline holds NaN or infinite coordinates")
    keep = np.r_[True, np.linalg.norm(np.diff(points, axis=0), axis=1) > 0]
    if keep.sum() < 2:
        raise InputError(path, "polyline has zero length")
    return points[keep]


def walk_polyline(
    points: np.ndarray, speed_series: np.ndarray, rng: np.random.Generator, smoothing: float
) -> np.ndarray:
    """Head positions (N, 2) walking the polyline from points[0] at a real speed profile.

    Real per-frame head-speed series (n, T) are drawn at random and joined until they cover
    the polyline's length; the positions at the cumulative distances are interpolated along
    it, then smoothed with a Gaussian of `smoothing` frames. Position i is frame i + 1 after
    the start (the start is the last initial frame's head).
    """
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]
    series = speed_series[speed_series.sum(axis=1) > 0]
    if len(series) == 0:
        raise ValueError("the training data hold no moving head (all speeds are 0)")
    speeds: list[np.ndarray] = []
    covered = 0.0
    while covered < arc[-1]:
        chosen = series[rng.integers(len(series))]
        speeds.append(chosen)
        covered += float(chosen.sum())
    distance = np.cumsum(np.concatenate(speeds))
    distance = distance[: int(np.searchsorted(distance, arc[-1])) + 1].clip(max=arc[-1])
    walked = np.stack([np.interp(distance, arc, points[:, i]) for i in range(2)], axis=1)
    if smoothing > 0:
        # Smooth with the start point in front, so that the path leaves it continuously.
        padded = np.concatenate([points[:1], walked])
        walked = gaussian_filter1d(padded, smoothing, axis=0, mode="nearest")[1:]
    return walked


def face_path(init: np.ndarray, start: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Initial poses (5, 22, 2) turned and moved so the last frame's head is at `start` and its
    body axis (mid-body -> head) points along `direction`."""
    nodes = centerline(init[-1])
    axis = nodes[-1] - nodes[len(nodes) // 2]
    turn = np.arctan2(direction[1], direction[0]) - np.arctan2(axis[1], axis[0])
    c, s = np.cos(turn), np.sin(turn)
    rotation = np.array([[c, -s], [s, c]])
    pivot = init[-1, HEAD]
    return ((init - pivot) @ rotation.T + start).astype(np.float32)


def drawn_path_inputs(
    points: np.ndarray, units: Units, data: dict, rng: np.random.Generator, smoothing: float
) -> tuple[np.ndarray, np.ndarray]:
    """(init (5, 22, 2), guide (N, 2)) in model units for a polyline in body lengths or px."""
    points = points * data["body_length"] if units == "body_lengths" else points / data["scale"]
    guide = walk_polyline(points, data["head_speeds"].numpy().astype(np.float64), rng, smoothing)
    init_poses = data["init_poses"].numpy()
    init = init_poses[rng.integers(len(init_poses))]
    direction = points[1] - points[0]
    return face_path(init, points[0], direction), guide.astype(np.float32)


# ----------------------------------------------------------------------------- outputs


def write_gif(path: Path, poses: np.ndarray, guide: np.ndarray, fps: float,
              real: np.ndarray | None = None) -> None:  # fmt: skip
    """An animation of a synthesized sequence (T, 22, 2) along its guide (the larva drawn as in
    stages/drawing.py: contour, segment lines, head, guide, head trace, time, scale bar); with
    `real`, its real counterpart on the left, side by side on one scale."""
    n_given = len(poses) - len(guide)
    panels = [drawing.Panel("synthesized", poses, guide, n_given)]
    if real is not None:
        panels.insert(0, drawing.Panel("real", real, guide, n_given))
    drawing.write_animation(path, panels, fps)


def load_generator(
    checkpoint: str | Path, device: str = "cpu", precision: Precision = "fp32"
) -> tuple[InferenceGenerator, dict]:
    """The trained generator of a checkpoint (its own config) as an InferenceGenerator in the
    given precision, and the checkpoint's data facts."""
    ckpt = load_checkpoint(checkpoint)
    G = Generator(config_of(ckpt))
    G.load_state_dict(ckpt["generator"])
    return InferenceGenerator(G.to(device).eval(), DTYPES[precision]), ckpt["data"]


def synthesize_drawn(
    G: nn.Module, data: dict, points: np.ndarray, units: Units, rng: np.random.Generator,
    smoothing: float, warn=lambda message: None,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(poses (5 + N, 22, 2), guide (N, 2)) in model units for a hand-drawn polyline: every
    frame of the walked path is synthesized (see synthesize_long for a partial last piece)."""
    init, guide = drawn_path_inputs(points, units, data, rng, smoothing)
    n_synth = G.cfg.n_synth
    whole, rest = divmod(len(guide), n_synth)
    if rest:
        warn(f"drawn path: {len(guide)} frames = {whole} whole {n_synth}-frame piece(s) + "
             f"{rest}; the last piece's guide is extended by {n_synth - rest} frames along the "
             "path's last direction and its output cut where the path ends")  # fmt: skip
    device = next(G.parameters()).device
    poses = synthesize_long(
        G, torch.from_numpy(init)[None].to(device), torch.from_numpy(guide)[None].to(device)
    )
    return poses[0].cpu().numpy(), guide


def run(ctx: Context) -> None:
    p: Params = ctx.params
    torch.manual_seed(ctx.seed)
    G, data = load_generator(Path(ctx.inputs["path2pose"]) / CHECKPOINT, ctx.device, p.precision)
    cfg, out, scale = G.cfg, ctx.out, data["scale"]
    _, test, facts = load_windows(ctx.inputs["dataset"])
    fps = facts.get("fps") or p.fps
    table_file = Path(ctx.inputs["dataset"]) / "test_windows.csv"
    if not table_file.is_file():
        raise InputError(table_file, "missing (one row per test window: video, clip, first_frame)")
    table = pd.read_csv(table_file)
    if len(table) != len(test):
        raise InputError(table_file, f"has {len(table)} rows for {len(test)} test windows")
    # (a) long real test sequences, with fewer pieces when no clip is long enough.
    for n_pieces in range(p.n_pieces, 0, -1):
        real, rows = long_test_sequences(test, table, cfg.n_init + n_pieces * cfg.n_synth)
        if len(real):
            break
    if n_pieces < p.n_pieces:
        ctx.warn(f"no test clip is long enough for {p.n_pieces} pieces; using {n_pieces}")
    real, rows = real[: p.n_sequences], rows.iloc[: p.n_sequences]
    init = torch.from_numpy(real[:, : cfg.n_init]).to(ctx.device)
    guide = torch.from_numpy(real[:, cfg.n_init :, HEAD]).to(ctx.device)
    synth = synthesize_long(G, init, guide).cpu().numpy()
    scores = piece_scores(synth, real, cfg.n_init, cfg.n_synth)
    np.save(out / "dataset_synth.npy", synth * scale)
    np.save(out / "dataset_real.npy", real * scale)
    np.save(out / "dataset_guide.npy", real[:, cfg.n_init :, HEAD] * scale)
    rows.rename_axis("sequence").to_csv(out / "dataset_sequences.csv")
    scores.to_csv(out / "pieces.csv", index=False)
    for i in range(min(p.n_animations, len(synth))):
        guide_i = real[i, cfg.n_init :, HEAD] * scale
        write_gif(out / f"dataset_{i:03d}.gif", synth[i] * scale, guide_i, fps, real[i] * scale)
    ctx.metric("synthesize.long_path_nmpjpe", scores["path_nmpjpe"].mean())
    ctx.metric("synthesize.long_path_cc", scores["path_cc"].mean())
    for piece, group in scores.groupby("piece"):
        ctx.metric(f"synthesize.piece{piece}_path_nmpjpe", group["path_nmpjpe"].mean())
        ctx.metric(f"synthesize.piece{piece}_body_length_ratio", group["body_length_ratio"].mean())
    # (b) a hand-drawn path.
    if p.path_file:
        points = read_polyline(p.path_file)
        try:
            poses, drawn = synthesize_drawn(G, data, points, p.path_units, ctx.rng,
                                            p.path_smoothing, ctx.warn)  # fmt: skip
        except ValueError as exc:
            raise InputError(p.path_file, str(exc)) from None
        np.save(out / "drawn_synth.npy", poses[None] * scale)
        np.save(out / "drawn_guide.npy", drawn[None] * scale)
        write_gif(out / "drawn.gif", poses * scale, drawn * scale, fps)


STAGE = Stage(
    name="synthesize",
    run=run,
    inputs=("path2pose", "dataset"),
    outputs=("synthesis",),
    params=Params,
    scope="once",
    code=(
        "stages.path2pose.model",
        "stages.path2pose.inference",
        "stages.path2pose.metrics",
        "stages.path2pose.train",
    ),
    doc="long Path2Pose sequences along real test paths and an optional hand-drawn path",
)


# ------------------------------------------------------------------------------ command


def _configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, required=True, help="a path2pose checkpoint.pt")
    parser.add_argument("--path", type=Path, required=True, help="polyline CSV (x,y) or JSON")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--units", choices=["body_lengths", "px"], default="body_lengths")
    parser.add_argument("--smoothing", type=float, default=Params.path_smoothing)
    parser.add_argument("--fps", type=float, default=None, help="GIF rate (default: the data's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", choices=sorted(DTYPES), default=Params.precision)


def _run_command(args: argparse.Namespace) -> int:
    torch.manual_seed(args.seed)
    G, data = load_generator(args.checkpoint, args.device, args.precision)
    points = read_polyline(args.path)
    try:
        poses, guide = synthesize_drawn(G, data, points, args.units,
                                        np.random.default_rng(args.seed), args.smoothing,
                                        print)  # fmt: skip
    except ValueError as exc:
        raise InputError(args.path, str(exc)) from None
    args.out.mkdir(parents=True, exist_ok=True)
    scale = data["scale"]
    np.save(args.out / "poses.npy", poses * scale)
    np.save(args.out / "guide.npy", guide * scale)
    fps = args.fps or data.get("fps") or Params.fps
    write_gif(args.out / "animation.gif", poses * scale, guide * scale, fps)
    print(f"wrote {len(poses)} frames ({data['units']}) to {args.out}")
    return 0


COMMAND = Command(
    name="synthesize",
    help="synthesize larva motion along a hand-drawn path (polyline CSV/JSON) from a checkpoint",
    configure=_configure,
    run=_run_command,
)
