"""Arbitrarily long motion (paper 2.5): the recursion that feeds each piece's last poses to the
next, and the long test sequences cut from the test windows."""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd
import torch
from torch import nn

from stages.common.skeleton import HEAD
from stages.path2pose.model import body_lengths, check_shape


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


def keep_length(init: torch.Tensor, length: torch.Tensor) -> torch.Tensor:
    """Initial poses (B, K, 22, 2) scaled about their last head so that their mean body length
    is `length` (B,): the next piece of a recursion in body units starts from the larva's own
    length.

    Why: a body-unit model is trained with each window's own initial poses as its unit, so
    every initial pose it ever saw has mean length exactly 1 unit; fed back at another length
    (its last frames shrank or grew a little), it is asked something it never saw, and it
    carried the difference on, piece after piece. The last head is the pivot
    because the piece's path goes on from it. The cost is a step in body length between two
    pieces, as large as the drift it removes (a few per cent)."""
    own = body_lengths(init).mean(dim=1).clamp_min(1e-6)
    pivot = init[:, -1:, HEAD : HEAD + 1]
    return pivot + (init - pivot) * (length / own).view(-1, 1, 1, 1)


@torch.inference_mode()
def synthesize_long(
    G: nn.Module, init: torch.Tensor, path: torch.Tensor, on_piece=None
) -> torch.Tensor:
    """Poses (B, 5 + N, 22, 2) for initial poses (B, 5, 22, 2) and a path (B, N, 2), N >= 1.

    G is a Generator or an InferenceGenerator (the same function, faster). The path is walked
    in ceil(N / 35) whole pieces; when N is not a multiple of 35 the last piece's guide is
    extended along the path's last direction (extend_path) and its output is cut where the
    path ends, so every path frame is synthesized. Each piece is synthesized in the frame of
    its first initial head; the initial frames of piece k + 1 are the last 5 output frames of
    piece k, for a model in body units scaled to the first initial poses' length
    (keep_length). `on_piece(done, of)` is called after each piece (a progress display).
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
    # A model in body units keeps the first initial poses' body length as its unit for every
    # piece: the animal's length, not that of the last synthesized frames.
    length = body_lengths(init).mean(dim=1)
    unit = {"unit": length} if cfg.body_units else {}
    frames = [init]
    for k in range(n_pieces):
        offset = init[:, 0, HEAD]  # (B, 2): the head of the first initial frame
        piece = path[:, k * cfg.n_synth : (k + 1) * cfg.n_synth]
        local = G(piece - offset[:, None], init - offset[:, None, None], **unit)
        frames.append(local + offset[:, None, None])
        init = frames[-1][:, -cfg.n_init :]
        if cfg.body_units:
            init = keep_length(init, length)
        if on_piece is not None:
            on_piece(k + 1, n_pieces)
    return torch.cat(frames, dim=1)[:, : cfg.n_init + n_frames]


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
