"""Tiny larva-like `dataset` artifacts and a tiny Path2Pose config for the path2pose tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from stages.common.skeleton import HEAD, contour_from_centerline
from stages.path2pose.model import Path2PoseConfig

#: Small widths everywhere (same topology): a CPU step takes milliseconds.
TINY = dict(
    pose_hidden=16, pose_out=16, mix_hidden=32, mix_out=16, enc_d_model=32, enc_d_k=8,
    enc_d_v=8, enc_d_inner=32, enc_heads=2, enc_layers=1, dec_embed=32, dec_widths=(16, 8),
    dec_d_model=16, dec_d_k=8, dec_d_v=8, dec_d_inner=16, dec_heads=2, dec_t_hidden=16,
    head_hidden=16, disc_channels=(8, 16, 16, 16, 32),
)  # fmt: skip
TINY_CONFIG = Path2PoseConfig(**TINY)


def crawl(n_frames: int, rng: np.random.Generator, body: float = 10.0) -> np.ndarray:
    """A larva-like sequence (n_frames, 22, 2): the body follows its head along a wandering path
    at a peristaltic (pulsing) speed; units of `body` per body length."""
    substeps = 8
    n = (n_frames + 40) * substeps
    heading = np.cumsum(rng.normal(0, 0.02, n)) + rng.uniform(0, 2 * np.pi)
    pulse = 0.5 + 0.5 * np.sin(np.arange(n) * 2 * np.pi / (substeps * 6) + rng.uniform(0, 6))
    speed = 0.05 * body / substeps * pulse
    head = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1) * speed[:, None], axis=0)
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(head, axis=0), axis=1))]
    frames = np.arange(40, 40 + n_frames) * substeps
    behind = arc[frames][:, None] - np.linspace(body, 0, 12)[None, :]
    nodes = np.stack([np.interp(behind, arc, head[:, i]) for i in range(2)], axis=-1)
    half = 0.06 * body * np.sin(np.linspace(0.3, np.pi - 0.3, 10))
    return contour_from_centerline(nodes, np.broadcast_to(half, (n_frames, 10)))


def windows_of(sequence: np.ndarray, step: int = 10) -> np.ndarray:
    starts = np.arange(0, len(sequence) - 40 + 1, step)
    cut = sequence[starts[:, None] + np.arange(40)]
    return cut - cut[:, :1, HEAD : HEAD + 1]


def make_dataset(folder: Path, n_train_clips: int = 2, n_test_clips: int = 1,
                 frames_per_clip: int = 180, seed: int = 0) -> Path:  # fmt: skip
    """A `dataset` artifact (contracts.md layout): train with 4 quarter turns, test without."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    parts = {"train": [], "test": []}
    rows = {"train": [], "test": []}
    for split, n_clips in (("train", n_train_clips), ("test", n_test_clips)):
        for c in range(n_clips):
            w = windows_of(crawl(frames_per_clip, rng))
            parts[split].append(w)
            rows[split] += [
                (f"larva_{split}", f"larva_{split}_c{c:02d}", 10 * i) for i in range(len(w))
            ]
    train, test = np.concatenate(parts["train"]), np.concatenate(parts["test"])
    scale = float(max(np.abs(train).max(), np.abs(test).max()) * 1.02)
    turns = [np.array([[1, 0], [0, 1]]), np.array([[0, -1], [1, 0]]),
             np.array([[-1, 0], [0, -1]]), np.array([[0, 1], [-1, 0]])]  # fmt: skip
    train = np.concatenate([train @ r.T for r in turns]) / scale
    np.save(folder / "train.npy", train.astype(np.float32))
    np.save(folder / "test.npy", (test / scale).astype(np.float32))
    (folder / "scale.json").write_text(json.dumps({"scale": scale, "units": "px"}))
    columns = ["video", "clip", "first_frame"]
    train_rows = pd.DataFrame(rows["train"], columns=columns)
    pd.concat([train_rows.assign(rotation_deg=r) for r in (0, 90, 180, 270)]).to_csv(
        folder / "train_windows.csv", index=False
    )
    pd.DataFrame(rows["test"], columns=columns).assign(rotation_deg=0).to_csv(
        folder / "test_windows.csv", index=False
    )
    (folder / "card.json").write_text(json.dumps({"fps": 3.0, "scale": scale, "units": "px"}))
    return folder


#: Evaluation params that run in about a second on the tiny fixtures.
FAST_EVALUATION = dict(
    folds=2, classifier_epochs=2, classifier_channels=(4, 8, 8, 8, 8), classifier_batch=16,
    classifier_lr=1e-3, n_pieces=2, long_stride=20,
)  # fmt: skip


def train_tiny(dataset: Path, out: Path, model: str = "path2pose") -> Path:
    """One epoch of a tiny model of the comparison on 16 train windows; its checkpoint path."""
    from stages.path2pose import trainer as tr
    from stages.path2pose.baselines import BaselineConfig

    train, test, facts = tr.load_windows(dataset)
    params = tr.Params(batch_size=8, epochs=1, val_windows=4, **TINY)
    out.mkdir(parents=True)
    cfg = None if model == "path2pose" else BaselineConfig(hidden=16, layers=1, experts=2,
                                                           gate_hidden=8)  # fmt: skip
    tr.train(train[:16], test, params, out, model=model, model_cfg=cfg,
             data=tr.data_summary(train, facts, np.random.default_rng(0)))  # fmt: skip
    return out / tr.CHECKPOINT
