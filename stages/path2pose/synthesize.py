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
draw the larva as stages/common/drawing.py does (real and synthesized side by side where a real
sequence exists), in the dataset's units.
"""

from __future__ import annotations

import argparse
import io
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
from stages.common import drawing
from stages.common.skeleton import HEAD, body_length, centerline
from stages.path2pose.inference import inference_model
from stages.path2pose.long_sequences import extend_path, long_test_sequences, synthesize_long
from stages.path2pose.metrics import path_cc, path_nmpjpe
from stages.path2pose.model import Generator
from stages.path2pose.trainer import (
    CHECKPOINT,
    generator_of,
    load_checkpoint,
    load_windows,
    model_of,
)

Units = Literal["body_lengths", "px"]
Precision = Literal["fp32", "bf16"]
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


@dataclass(frozen=True)
class Params:
    n_pieces: int = 4  # the paper's example: 4 pieces, 145 frames
    n_sequences: int = 10  # long test sequences synthesized in mode (a)
    n_animations: int = 3  # of which this many are also drawn as GIFs
    path_file: str | None = None  # mode (b): a polyline CSV / JSON
    # A built-in drawn meander of this many pieces (0: none): its per-piece body length over
    # the real initial poses' shows whether long recursions hold the larva's shape.
    test_path_pieces: int = 10
    path_units: Units = "body_lengths"
    path_smoothing: float = 1.5  # Gaussian sigma (frames) applied to the walked path
    fps: float = 3.0  # GIF frame rate when the dataset card gives none (DLPose: 3 FPS)
    # "fp32": the trained generator's function (folded into InferenceGenerator); "bf16": its
    # matmuls in bfloat16, faster on AMX CPUs but ~1e-2 off (see stages/bench/path2pose.py for both
    # figures).
    precision: Precision = "fp32"

    def __post_init__(self):
        for name in ("n_pieces", "n_sequences"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.test_path_pieces < 0:
            raise ValueError(f"test_path_pieces must be >= 0, got {self.test_path_pieces}")
        if self.n_animations < 0:
            raise ValueError(f"n_animations must be >= 0, got {self.n_animations}")
        if self.path_smoothing < 0:
            raise ValueError(f"path_smoothing must be >= 0, got {self.path_smoothing}")
        if not self.fps > 0:
            raise ValueError(f"fps must be > 0, got {self.fps}")
        if self.precision not in DTYPES:
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {self.precision!r}")


# ------------------------------------------------------------------- scores of the pieces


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


# ----------------------------------------------------------------------- hand-drawn paths


@dataclass(frozen=True)
class Polyline:
    """A hand-drawn path: points (P, 2) and, when the drawing gives them, their times (P,) in
    seconds (column t); without times the path is walked at the data's speeds."""

    points: np.ndarray
    times: np.ndarray | None = None
    name: str = "path"


def read_polyline(path: str | Path) -> Polyline:
    """A polyline from a CSV with columns x, y and optionally t (seconds), or two or three
    unnamed columns, or JSON (a list of [x, y] or [x, y, t], or {"points": [...]})."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "path file not found")
    try:
        text = path.read_text()
        rows = rows_of_json(text) if path.suffix.lower() == ".json" else rows_of_csv(text)
        return polyline_of(rows, path.stem)
    except ValueError as exc:
        raise InputError(path, str(exc)) from None


def rows_of_csv(text: str) -> np.ndarray:
    """The rows (P, 2 or 3) of a polyline CSV: columns x, y[, t], or two or three unnamed."""
    try:
        table = pd.read_csv(io.StringIO(text))
        if not {"x", "y"} <= set(table.columns):
            table = pd.read_csv(io.StringIO(text), header=None)
            table.columns = ["x", "y", "t", *table.columns[3:]][: len(table.columns)]
        columns = ["x", "y", "t"] if "t" in table.columns else ["x", "y"]
        return table[columns].to_numpy(dtype=np.float64)
    except (ValueError, KeyError, TypeError, pd.errors.ParserError) as exc:
        raise ValueError(f"not a polyline (CSV x,y[,t] or JSON list of [x, y]): {exc}") from None


def rows_of_json(text: str) -> np.ndarray:
    """The rows of a polyline JSON: a list of [x, y] or [x, y, t], or {"points": [...]}."""
    try:
        doc = json.loads(text)
        return np.asarray(doc["points"] if isinstance(doc, dict) else doc, dtype=np.float64)
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"not a polyline (CSV x,y[,t] or JSON list of [x, y]): {exc}") from None


def polyline_of(rows: np.ndarray, name: str) -> Polyline:
    """A checked Polyline of rows (P, 2) x, y or (P, 3) x, y, t; ValueError saying what is
    wrong. Without times a repeated point is dropped; with times it is a pause."""
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] not in (2, 3) or len(rows) < 2:
        raise ValueError(f"a polyline needs at least 2 points (x, y), got {rows.shape}")
    if not np.isfinite(rows).all():
        raise ValueError("polyline holds NaN or infinite coordinates")
    points, times = rows[:, :2], rows[:, 2] if rows.shape[1] == 3 else None
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if steps.sum() == 0:
        raise ValueError(f"polyline has zero length (all {len(points)} points are equal)")
    if times is None:
        keep = np.r_[True, steps > 0]
        return Polyline(points[keep], None, name)
    if np.any(np.diff(times) <= 0):
        bad = int(np.flatnonzero(np.diff(times) <= 0)[0]) + 1
        raise ValueError(
            f"times (column t) must increase; point {bad} has t = "
            f"{times[bad]:g} after {times[bad - 1]:g}"
        )
    return Polyline(points, times - times[0], name)


def walk_polyline(
    points: np.ndarray, speed_series: np.ndarray, rng: np.random.Generator, smoothing: float
) -> np.ndarray:
    """Head positions (N, 2) walking the polyline from points[0] at a real speed profile.

    Real per-frame progress-speed series (n, T) are drawn at random and joined until they
    cover the polyline's length; the positions at the cumulative distances are interpolated
    along it, then smoothed with a Gaussian of `smoothing` frames. Position i is frame i + 1
    after the start (the start is the last initial frame's head).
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
    return _positions(points, arc, distance, smoothing)


def walk_timed(
    points: np.ndarray, times: np.ndarray, fps: float, max_speed: float, smoothing: float
) -> tuple[np.ndarray, int]:
    """Head positions (N, 2) at frames 1/fps apart following a polyline drawn with times, and
    the number of frames whose speed was clipped to max_speed (per frame): a drawn speed above
    any the data hold is walked at that speed instead, so the walk ends later."""
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]
    frame_times = np.arange(1, int(np.ceil(times[-1] * fps)) + 1) / fps
    wanted = np.diff(np.r_[0.0, np.interp(frame_times, times, arc)])
    clipped = int((wanted > max_speed).sum())
    steps = list(np.minimum(wanted, max_speed))
    distance = np.cumsum(steps)
    if distance[-1] < arc[-1]:  # clipping left a rest of the path: walk it at max_speed
        extra = int(np.ceil((arc[-1] - distance[-1]) / max_speed))
        distance = np.r_[distance, distance[-1] + max_speed * np.arange(1, extra + 1)]
    return _positions(points, arc, distance.clip(max=arc[-1]), smoothing), clipped


def _positions(points, arc, distance, smoothing: float) -> np.ndarray:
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


def speeds_of(data: dict, warn=lambda message: None) -> np.ndarray:
    """The checkpoint's per-frame path-speed series; an older checkpoint holds the raw head
    speeds instead, about twice the larva's progress: used, with a warning."""
    if "path_speeds" in data:
        return data["path_speeds"].numpy().astype(np.float64)
    warn(
        "checkpoint from an older dlpose: it holds raw head speeds (about twice a larva's "
        "progress along its path); a drawn path is walked too fast. Retrain to fix."
    )
    return data["head_speeds"].numpy().astype(np.float64)


def drawn_path_inputs(
    line: Polyline,
    units: Units,
    data: dict,
    rng: np.random.Generator,
    smoothing: float,
    fps: float,
    warn=lambda message: None,
    init_index: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(init (5, 22, 2), guide (N, 2)) in model units for a polyline in body lengths or px;
    the initial poses are the checkpoint's `init_index`-th, or drawn at random (None)."""
    unit = data["body_length"] if units == "body_lengths" else 1 / data["scale"]
    points = line.points * unit
    speeds = speeds_of(data, warn)
    if line.times is None:
        guide = walk_polyline(points, speeds, rng, smoothing)
    else:
        fastest = float(data.get("max_path_speed", np.quantile(speeds, 0.995)))
        guide, clipped = walk_timed(points, line.times, fps, fastest, smoothing)
        if clipped:
            per_s = fastest * fps / data["body_length"]
            warn(
                f"{line.name}: {clipped} of its frames are drawn faster than any larva of the "
                f"data crawls ({per_s:.3g} body lengths/s); walked at that speed instead, so "
                f"the walk lasts {len(guide) / fps:.1f} s, not {line.times[-1]:.1f} s"
            )
    init_poses = data["init_poses"].numpy()
    drawn = int(rng.integers(len(init_poses)))  # drawn even when chosen: the same rng after
    check_init_index(data, init_index)
    init = init_poses[drawn if init_index is None else init_index]
    direction = points[1] - points[0]
    return face_path(init, points[0], direction), guide.astype(np.float32)


def check_init_index(data: dict, index: int | None) -> None:
    """ValueError unless `index` is None or one of the checkpoint's initial poses."""
    count = len(data["init_poses"])
    if index is not None and not 0 <= index < count:
        raise ValueError(
            f"initial pose {index} does not exist: the checkpoint holds {count} (0 to {count - 1})"
        )


def test_polyline(pieces: int, data: dict, n_synth: int) -> Polyline:
    """A built-in drawn path for the morphology check: a meander in body lengths (turns of
    about 60 degrees every 3 body lengths), long enough for `pieces` pieces at the data's
    typical progress speed."""
    speed = float(np.median(speeds_of(data).mean(axis=1))) / data["body_length"]
    length = 1.5 * pieces * n_synth * speed  # body lengths; the walk is cut to `pieces`
    x = np.linspace(0, length, 200)
    return Polyline(np.stack([x, 1.2 * np.sin(2 * np.pi * x / 6)], axis=1), None, "test_path")


# ----------------------------------------------------------------------------- outputs


def write_gif(
    path: Path, poses: np.ndarray, guide: np.ndarray, fps: float, real: np.ndarray | None = None
) -> None:
    """An animation of a synthesized sequence (T, 22, 2) along its guide (the larva drawn as in
    stages/common/drawing.py: contour, segment lines, head, guide, head trace, time, scale bar);
    with `real`, its real counterpart on the left, side by side on one scale."""
    n_given = len(poses) - len(guide)
    panels = [drawing.Panel("synthesized", poses, guide, n_given)]
    if real is not None:
        panels.insert(0, drawing.Panel("real", real, guide, n_given))
    drawing.write_animation(path, panels, fps)


def load_generator(
    checkpoint: str | Path,
    device: str = "cpu",
    precision: Precision = "fp32",
    warn=lambda message: None,
) -> tuple[nn.Module, dict]:
    """The trained generator of a checkpoint (its own config) as its fastest eval function in
    the given precision (inference_model), and the checkpoint's data facts."""
    ckpt = load_checkpoint(checkpoint)
    G = generator_of(ckpt, checkpoint, warn)
    if not isinstance(G, Generator):
        raise InputError(
            checkpoint, f"holds a {model_of(ckpt)} baseline; synthesis needs a Path2Pose generator"
        )
    return inference_model(G.to(device), DTYPES[precision]), ckpt["data"]


def pad_guides(guides: list[np.ndarray], start: np.ndarray) -> np.ndarray:
    """Guides of several lengths (N_i, 2) as one batch (B, max N, 2): each shorter one is
    extended along its own last direction (extend_path), to be cut again after synthesis."""
    longest = max(len(g) for g in guides)
    out = []
    for guide, first in zip(guides, start, strict=True):
        path = torch.from_numpy(guide.astype(np.float32))[None]
        out.append(extend_path(path, torch.from_numpy(first)[None], longest - len(guide))[0])
    return torch.stack(out).numpy()


def synthesize_drawn(
    G: nn.Module,
    data: dict,
    lines: list[Polyline],
    units: Units,
    rng: np.random.Generator,
    smoothing: float,
    fps: float,
    warn=lambda message: None,
    init_index: int | None = None,
    on_piece=None,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(poses (5 + N, 22, 2), guide (N, 2))] in model units for hand-drawn polylines, all in
    one batched recursion: every frame of each walked path is synthesized (see
    synthesize_long for a partial last piece; paths shorter than the longest are extended
    and cut the same way). `init_index`: every path starts from that initial pose of the
    checkpoint (None: each from one drawn at random); `on_piece(done, of)` after each piece."""
    inputs = [
        drawn_path_inputs(line, units, data, rng, smoothing, fps, warn, init_index)
        for line in lines
    ]
    n_synth = G.cfg.n_synth
    for line, (_, guide) in zip(lines, inputs, strict=True):
        whole, rest = divmod(len(guide), n_synth)
        if rest:
            warn(
                f"{line.name}: {len(guide)} frames = {whole} whole {n_synth}-frame piece(s) + "
                f"{rest}; the last piece's guide is extended by {n_synth - rest} frames along "
                "the path's last direction and its output cut where the path ends"
            )
    device = next(G.parameters()).device
    init = np.stack([i for i, _ in inputs])
    guides = pad_guides([g for _, g in inputs], init[:, -1, HEAD])
    init_t, guides_t = torch.from_numpy(init).to(device), torch.from_numpy(guides).to(device)
    poses = synthesize_long(G, init_t, guides_t, on_piece).cpu().numpy()
    return [(poses[i, : G.cfg.n_init + len(g)], g) for i, (_, g) in enumerate(inputs)]


def drawn_length_ratios(poses: np.ndarray, n_init: int, n_synth: int) -> np.ndarray:
    """Per piece: the synthesized body length over the initial poses' (the real larva's)."""
    reference = float(body_length(poses[:n_init]).mean())
    n_pieces = -(-(len(poses) - n_init) // n_synth)
    pieces = [poses[n_init + k * n_synth : n_init + (k + 1) * n_synth] for k in range(n_pieces)]
    return np.array([body_length(piece).mean() / reference for piece in pieces])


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
    # (b) the built-in test path (morphology over many pieces) and a hand-drawn path.
    if p.test_path_pieces:
        line = test_polyline(p.test_path_pieces, data, cfg.n_synth)
        [(poses, drawn)] = synthesize_drawn(
            G, data, [line], "body_lengths", ctx.rng, p.path_smoothing, fps
        )
        frames = cfg.n_init + p.test_path_pieces * cfg.n_synth
        if len(poses) < frames:
            raise InputError(
                table_file,
                f"the built-in test path came out shorter than {p.test_path_pieces} pieces",
            )
        poses, drawn = poses[:frames], drawn[: frames - cfg.n_init]
        ratios = drawn_length_ratios(poses, cfg.n_init, cfg.n_synth)
        np.save(out / "test_path_synth.npy", poses[None] * scale)
        np.save(out / "test_path_guide.npy", drawn[None] * scale)
        write_gif(out / "test_path.gif", poses * scale, drawn * scale, fps)
        k = p.test_path_pieces
        ctx.metric(f"synthesize.drawn{k}_body_length_ratio_min", ratios.min())
        ctx.metric(f"synthesize.drawn{k}_body_length_ratio_max", ratios.max())
    if p.path_file:
        line = read_polyline(p.path_file)
        try:
            [(poses, drawn)] = synthesize_drawn(
                G, data, [line], p.path_units, ctx.rng, p.path_smoothing, fps, ctx.warn
            )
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
    doc="long Path2Pose sequences along real test paths and an optional hand-drawn path",
)


# ------------------------------------------------------------------------------ command


def _configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, required=True, help="a path2pose checkpoint.pt")
    parser.add_argument(
        "--path",
        type=Path,
        required=True,
        action="append",
        help="polyline CSV (x,y[,t]) or JSON; repeat it to synthesize several paths in one batch",
    )
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--units", choices=["body_lengths", "px"], default="body_lengths")
    parser.add_argument("--smoothing", type=float, default=Params.path_smoothing)
    parser.add_argument("--fps", type=float, default=None, help="frame rate (default: the data's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--init",
        type=int,
        default=None,
        metavar="N",
        help="start every path from the checkpoint's N-th real initial pose (default: at random)",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", choices=sorted(DTYPES), default=Params.precision)


def _run_command(args: argparse.Namespace) -> int:
    G, data = load_generator(args.checkpoint, args.device, args.precision, warn=print)
    # Seeded after the model is built (which draws random numbers): the seed alone decides the
    # synthesis' noise, as in `dlpose app`'s, which loads its model once.
    torch.manual_seed(args.seed)
    lines = [read_polyline(path) for path in args.path]
    names = [line.name for line in lines]
    if len(set(names)) < len(names):
        raise InputError(
            args.path[0],
            f"two path files share the name {sorted(n for n in names if names.count(n) > 1)[0]!r}",
        )
    fps = args.fps or data.get("fps") or Params.fps
    try:
        check_init_index(data, args.init)
    except ValueError as exc:
        raise InputError(args.checkpoint, str(exc)) from None
    try:
        results = synthesize_drawn(
            G,
            data,
            lines,
            args.units,
            np.random.default_rng(args.seed),
            args.smoothing,
            fps,
            print,
            init_index=args.init,
        )
    except ValueError as exc:
        raise InputError(args.path[0], str(exc)) from None
    scale = data["scale"]
    for line, (poses, guide) in zip(lines, results, strict=True):
        # One path: its files in --out; several: one folder per path, named after its file.
        out = args.out if len(lines) == 1 else args.out / line.name
        out.mkdir(parents=True, exist_ok=True)
        np.save(out / "poses.npy", poses * scale)
        np.save(out / "guide.npy", guide * scale)
        write_gif(out / "animation.gif", poses * scale, guide * scale, fps)
        print(f"wrote {len(poses)} frames ({data['units']}) to {out}")
    return 0


COMMAND = Command(
    name="synthesize",
    help="synthesize larva motion along a hand-drawn path (polyline CSV/JSON) from a checkpoint",
    configure=_configure,
    run=_run_command,
)
