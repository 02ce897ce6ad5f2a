"""The paper's real-vs-synthetic classifier (2.3) and the figures it gives: accuracy, FP rate,
and the features FDD is computed on.

Topology: the Path2Pose discriminator's 3D CNN over the 2 x 11 skeleton grid (paper Fig. 2;
evaluated as the equal 2D CNN, see Classifier) with BatchNorm in place of spectral norm, the
pose channels only (no path channels), a `channels[-1]`-wide penultimate feature (256 in the
paper) and 2 outputs. Trained with cross-entropy (classes weighted by their counts, so a
pooled synthetic class does not swamp the real one) and Adam, for `epochs` (the paper: 500).

Cross-validation: samples are grouped (a real window, its synthesized counterpart and their
rotations share a group), and scikit-learn's GroupKFold keeps each group on one side of every
split: with 5 folds each split is the paper's 80/20, and the spread over folds is the figure's
error bar. Accuracy is over the held-out real and synthesized samples; the FP rate is the share
of held-out synthesized samples classified real (label 1).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from sklearn.model_selection import GroupKFold
from torch import nn

from stages.common.skeleton import GRID_INDEX

REAL, SYNTH = 1, 0


@dataclass(frozen=True)
class ClassifierConfig:
    channels: tuple[int, int, int, int, int] = (128, 256, 256, 256, 256)  # last: feature width
    epochs: int = 500  # paper
    batch_size: int = 64
    lr: float = 1e-4
    # At least this many updates whatever the epochs: a small training set (a long
    # sequence's pieces, say: one batch per epoch) is otherwise barely trained.
    min_steps: int = 0

    def __post_init__(self):
        if len(self.channels) != 5 or min(self.channels) < 1:
            raise ValueError(f"classifier channels must be 5 positive widths, got {self.channels}")
        if self.min_steps < 0:
            raise ValueError(f"classifier min_steps must be >= 0, got {self.min_steps}")
        for name in ("epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"classifier {name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"classifier lr must be > 0, got {self.lr}")


class Classifier(nn.Module):
    """(B, 40, 22, 2) pose windows -> 2 logits; `features` gives the penultimate layer.

    The 3D kernels over (time, column, row) of the grid: (2, 2, 2), then (3, 2, 1), (3, 3, 1),
    (3, 2, 1) with stride 2, then (4, 1, 1). The first one spans both rows of the 2-row grid and
    every later one is 1 wide on that axis, so the network is evaluated, exactly, as 2D
    convolutions over (time, column) with (xy, row) as the first layer's 4 input channels:
    oneDNN's Conv2d is several times faster than its Conv3d here, forward and backward.
    """

    def __init__(self, channels: tuple[int, int, int, int, int]):
        super().__init__()
        c1, c2, c3, c4, c5 = channels

        def block(a: int, b: int, kernel, stride=1) -> list[nn.Module]:
            return [nn.Conv2d(a, b, kernel, stride=stride), nn.BatchNorm2d(b), nn.LeakyReLU()]

        # (B, 2 xy x 2 rows, 40 frames, 11 columns) -> (B, c5, 1, 1).
        self.net = nn.Sequential(
            *block(4, c1, 2),
            *block(c1, c2, (3, 2), 2),
            *block(c2, c3, (3, 3), 2),
            *block(c3, c4, (3, 2), 2),
            nn.Conv2d(c4, c5, (4, 1)),
            nn.BatchNorm2d(c5),
            nn.Tanh(),
        )
        self.out = nn.Linear(c5, 2)
        # (row, column) -> keypoint, rows first so that (xy, row) flatten to channels.
        self.register_buffer("grid", torch.as_tensor(GRID_INDEX.copy()), persistent=False)

    def features(self, poses: torch.Tensor) -> torch.Tensor:
        if poses.ndim != 4 or poses.shape[1:] != (40, 22, 2):
            raise ValueError(f"classifier input must be (B, 40, 22, 2), got {tuple(poses.shape)}")
        b, t = poses.shape[:2]
        x = poses[:, :, self.grid]  # (B, 40, 2 rows, 11 columns, xy)
        x = x.permute(0, 4, 2, 1, 3).reshape(b, 4, t, -1)  # (B, xy x row, 40, 11)
        return self.net(x.contiguous()).flatten(1)

    def forward(self, poses: torch.Tensor) -> torch.Tensor:
        return self.out(self.features(poses))


def fit(
    x: np.ndarray, y: np.ndarray, cfg: ClassifierConfig, seed: int, device: str = "cpu"
) -> Classifier:
    """Train a classifier on windows x (n, 40, 22, 2) with labels y (1 real, 0 synthesized)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Classifier(cfg.channels).to(device)
    counts = np.bincount(y, minlength=2).astype(np.float64)
    weight = torch.as_tensor(len(y) / (2 * np.maximum(counts, 1)), dtype=torch.float32)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    xs, ys = torch.from_numpy(np.ascontiguousarray(x, np.float32)), torch.from_numpy(y)
    # A last batch of one sample cannot be batch-normalized: it joins the batch before it.
    n_batches = max(1, len(x) // cfg.batch_size)
    model.train()
    for _ in range(max(cfg.epochs, -(-cfg.min_steps // n_batches))):
        order = torch.randperm(len(x), generator=generator)
        for chunk in order.tensor_split(n_batches):
            logits = model(xs[chunk].to(device))
            loss = F.cross_entropy(logits, ys[chunk].to(device), weight=weight.to(device))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    return model.eval()


@torch.inference_mode()
def predict(model: Classifier, x: np.ndarray, batch: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """(predicted labels (n,), penultimate features (n, c5)) of windows x."""
    device = next(model.parameters()).device
    labels, feats = [], []
    for start in range(0, len(x), batch):
        chunk = torch.from_numpy(np.ascontiguousarray(x[start : start + batch], np.float32))
        f = model.features(chunk.to(device))
        labels.append(model.out(f).argmax(1).cpu().numpy())
        feats.append(f.float().cpu().numpy())
    return np.concatenate(labels), np.concatenate(feats)


def folds_of(groups: np.ndarray, n_folds: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(train, test) index pairs of GroupKFold over the sample groups."""
    n_groups = len(np.unique(groups))
    if n_groups < n_folds:
        raise ValueError(f"{n_groups} sample groups cannot be split into {n_folds} folds")
    return list(GroupKFold(n_splits=n_folds).split(np.zeros(len(groups)), groups=groups))


def cross_validate(
    real: np.ndarray,
    synth: np.ndarray,
    groups: np.ndarray,
    cfg: ClassifierConfig,
    n_folds: int,
    seed: int,
    device: str = "cpu",
    on_fold: Callable[[int, Classifier, np.ndarray], None] | None = None,
) -> list[dict[str, float]]:
    """Per fold: accuracy and FP rate of a classifier trained on real (label 1) vs synthesized
    (label 0) windows. real (n, ...) and synth (n * k, ...): synth row j belongs to group
    groups[j % n] (k synthesized sets of the same real windows, in order). `on_fold(fold,
    model, test_index)` sees each trained model and its held-out indices into [real; synth]."""
    n = len(real)
    if len(synth) % n:
        raise ValueError(f"{len(synth)} synthesized windows are not a multiple of {n} real ones")
    x = np.concatenate([real, synth])
    y = np.r_[np.full(n, REAL), np.full(len(synth), SYNTH)].astype(np.int64)
    sample_groups = np.tile(groups, 1 + len(synth) // n)
    rows = []
    for fold, (train_idx, test_idx) in enumerate(folds_of(sample_groups, n_folds)):
        model = fit(x[train_idx], y[train_idx], cfg, seed + fold, device)
        predicted, _ = predict(model, x[test_idx])
        truth = y[test_idx]
        synth_test = truth == SYNTH
        rows.append(
            {
                "fold": fold,
                "accuracy": float((predicted == truth).mean()),
                "fp_rate": float((predicted[synth_test] == REAL).mean()),
            }
        )
        if on_fold is not None:
            on_fold(fold, model, test_idx)
    return rows
