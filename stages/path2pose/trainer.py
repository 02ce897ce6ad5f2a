"""The Path2Pose GAN trainer (paper 2.2, the public code's recipe): the dataset windows, both
networks with their optimizers, schedulers and AMP scalers, one training step, and the
checkpoints that hold them all."""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterable
from contextlib import nullcontext
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
from scipy.ndimage import gaussian_filter1d

from pipeline.errors import InputError
from stages.common.skeleton import HEAD, N_KEYPOINTS, body_length
from stages.path2pose import baselines
from stages.path2pose.baselines import BaselineConfig
from stages.path2pose.inference import inference_model
from stages.path2pose.metrics import path_cc, path_nmpjpe
from stages.path2pose.model import Discriminator, Generator, Path2PoseConfig, body_lengths

CHECKPOINT = "checkpoint.pt"


HISTORY = "history.csv"


CHECKPOINT_FORMAT = "dlpose.path2pose/1"


#: Real path-speed series and initial pose sequences kept in the checkpoint for synthesis.
N_SPEED_SERIES = 2048


N_INIT_POSES = 64


#: Smoothing of the head path before its speed is taken as the larva's progress (seconds;
#: at DLPose's 3 FPS 3 frames, about half a stride: the head's sideways sweeps average out).
PROGRESS_SMOOTHING_S = 1.0


DEFAULT_FPS = 3.0  # DLPose's rate, for a dataset whose card gives none


@dataclass(frozen=True)
class Params(Path2PoseConfig):
    """Training settings on top of the model's sizes (Path2PoseConfig's fields, the paper's
    values), so the config section sets both: `train-path2pose.dec_widths`, say."""

    batch_size: int = 256  # paper (the public code's default is 128)
    epochs: int = 20000  # paper: up to 20,000 epochs on a V100
    lr_g: float = 1e-4
    lr_d: float = 5e-4
    adam_betas: tuple[float, float] = (0.5, 0.999)  # public code; the paper writes (0.5, 0.99)
    lr_decay: float = 0.0005  # per-epoch factor exp(-lr_decay * epoch) * (1 - lr_floor) + lr_floor
    lr_floor: float = 0.5
    # alpha, the weight of the path reconstruction loss: the synthesized head's mean distance
    # from its guide in body lengths (path_loss), so a weight means the same in any dataset's
    # units. The paper's alpha 0.1 weighs an MSE in its [-1, 1] units: 0.1 x L^2 / 2 x the
    # mean squared distance in body lengths, L a body's length in those units (0.25 in the
    # demo's data, built the same way). Its pull on a head d body lengths off its guide is
    # that of a weight of 0.1 d L^2 here: 2e-5 at the paper's own path error (d = 0.0037),
    # next to nothing beside the adversarial loss; the paper's heads kept to their paths by
    # 20,000 epochs of training. 1 is the weight a sweep chose on validation clips of the
    # demo's data (0, 0.03, 0.3, 1, 3; two seeds; `dlpose path2pose-train --validation`):
    # path NMPJPE 0.052 / 0.024 / 0.0037 / 0.0024 / 0.0025, the drawn meander's body over
    # 10 pieces within 0.96-1.09 of the real one at 1, up to 1.12-1.13 at 0, 0.03 and 3.
    path_weight: float = 1.0
    real_target: float = 0.9  # LSGAN targets of the public code (paper: 1 and 0)
    fake_target: float = 0.1
    checkpoint_every: int = 100  # epochs between checkpoint writes (and always the last)
    val_windows: int = 1000  # test windows scored after every epoch (all: 0)
    amp: bool = True  # mixed precision (bfloat16, else float16 with loss scaling) on CUDA only
    # On the CPU: "bf16" runs forward and backward under bfloat16 autocast (AMX / AVX512-BF16
    # matmuls; master weights, optimizer and losses stay float32); "fp32" is plain float32.
    cpu_precision: Literal["fp32", "bf16"] = "fp32"
    resume: str | None = None  # a checkpoint.pt to continue from (same model config)

    def __post_init__(self):
        for name in ("batch_size", "epochs", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr_g", "lr_d"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if len(self.adam_betas) != 2 or not all(0 <= b < 1 for b in self.adam_betas):
            raise ValueError(f"adam_betas must be two values in [0, 1), got {self.adam_betas}")
        if not 0 <= self.lr_floor <= 1:
            raise ValueError(f"lr_floor must be in [0, 1], got {self.lr_floor}")
        if not (math.isfinite(self.path_weight) and self.path_weight >= 0):
            raise ValueError(f"path_weight must be a number >= 0, got {self.path_weight}")
        if self.cpu_precision not in ("fp32", "bf16"):
            raise ValueError(f"cpu_precision must be 'fp32' or 'bf16', got {self.cpu_precision!r}")
        if self.val_windows < 0:
            raise ValueError(f"val_windows must be >= 0, got {self.val_windows}")
        super().__post_init__()  # the model sizes (ValueError naming the field)

    def model_config(self) -> Path2PoseConfig:
        """The model's sizes alone, as the networks and checkpoints take them."""
        return Path2PoseConfig(**{f.name: getattr(self, f.name) for f in fields(Path2PoseConfig)})


def load_windows(folder: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    """train (n, 40, 22, 2), test (m, 40, 22, 2) float32 and the dataset facts (scale, fps)."""
    folder = Path(folder)
    arrays = []
    for name in ("train.npy", "test.npy"):
        path = folder / name
        if not path.is_file():
            raise InputError(path, "missing (the `dataset` artifact holds train.npy and test.npy)")
        try:
            array = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise InputError(path, f"not a plain .npy array: {exc}") from None
        if array.ndim != 4 or array.shape[1:] != (40, N_KEYPOINTS, 2):
            raise InputError(path, f"expected windows (n, 40, 22, 2), got shape {array.shape}")
        if len(array) == 0:
            raise InputError(path, "holds no windows")
        if not np.isfinite(array).all():
            raise InputError(path, "holds NaN or infinite values (windows must be complete)")
        arrays.append(array.astype(np.float32, copy=False))
    facts = {"scale": 1.0, "units": "px", "fps": None}
    scale_file = folder / "scale.json"
    if scale_file.is_file():
        facts.update(json.loads(scale_file.read_text()))
    card = folder / "card.json"
    if card.is_file():
        facts["fps"] = json.loads(card.read_text()).get("fps")
    return arrays[0], arrays[1], facts


def path_speeds(windows: np.ndarray, fps: float | None) -> np.ndarray:
    """Per-frame speed (n, T - 1) at which a larva progresses along its path: the speed of its
    head path smoothed over PROGRESS_SMOOTHING_S, the path the head sweeps about.

    The raw head speed is about 1.7 times as high (0.027 against 0.016 per frame on the demo's
    data): most of the difference is the head's sideways sweeps and jitter, not progress, and a
    drawn path walked at it is crawled too fast; the model answers a too fast guide by
    shrinking the body. Why the smoothed path: the model treats a real guide and the
    same guide smoothed over 1 s alike (the bodies it gives differ by < 1 %), so a drawn
    path, already smooth, is a real guide when it is walked at the smoothed path's speed.
    (The step projected onto the smoothed path's direction and clipped at 0, the first
    version, counts the forward half of every sweep: 1.3 times too fast.)
    The window's ends are padded by point reflection (2 x_0 - x_k) before smoothing, which
    keeps the head's velocity there; a mirror or a held end would slow the path down at both
    ends. Hand-written: scipy's filters offer no point-symmetric boundary."""
    sigma = PROGRESS_SMOOTHING_S * (fps or DEFAULT_FPS)
    heads = windows[:, :, HEAD].astype(np.float64)
    pad = min(int(4 * sigma + 0.5), heads.shape[1] - 1)  # gaussian_filter1d's own reach
    before = 2 * heads[:, :1] - heads[:, pad:0:-1]
    after = 2 * heads[:, -1:] - heads[:, -2 : -pad - 2 : -1]
    padded = np.concatenate([before, heads, after], axis=1)
    smooth = gaussian_filter1d(padded, sigma, axis=1, mode="nearest")[:, pad : pad + heads.shape[1]]
    return np.linalg.norm(np.diff(smooth, axis=1), axis=-1)


def data_summary(train: np.ndarray, facts: dict, rng: np.random.Generator) -> dict:
    """What synthesis needs from the data, stored in the checkpoint so that it stands alone."""
    speeds = path_speeds(train, facts.get("fps"))
    pick = rng.choice(len(train), size=min(N_SPEED_SERIES, len(train)), replace=False)
    init_pick = rng.choice(len(train), size=min(N_INIT_POSES, len(train)), replace=False)
    return {
        "scale": float(facts["scale"]),
        "units": str(facts.get("units", "px")),
        "fps": None if facts.get("fps") is None else float(facts["fps"]),
        "body_length": float(np.median(body_length(train[:, ::8]))),
        "path_speeds": torch.from_numpy(speeds[np.sort(pick)].astype(np.float32)),
        # The fastest progress seen in the data (99.5th percentile of per-frame speeds): a
        # drawn path with its own timing is clipped to it.
        "max_path_speed": float(np.quantile(speeds, 0.995)),
        "init_poses": torch.from_numpy(train[np.sort(init_pick), :5].copy()),
    }


#: The path loss a checkpoint was trained with (checkpoints before it: an MSE in the dataset's
#: units, which a resumed run replaces, with a warning).
PATH_LOSS = "head distance in body lengths"


#: Keeps the path loss differentiable where a head sits exactly on its guide: sqrt(d^2 + e^2)
#: with e = 1e-4 body lengths, well below the paper's path error (0.0037).
PATH_LOSS_EPS = 1e-4


def path_loss(head: torch.Tensor, real: torch.Tensor) -> torch.Tensor:
    """The path NMPJPE (stages/path2pose/metrics.py's path_nmpjpe) as a loss: the mean distance
    of the synthesized heads (B, T, 2) from the real ones of poses (B, T, 22, 2), the guide, in
    the real body length of each frame. In body lengths its weight is the same for every
    dataset (an MSE in the dataset's units shrinks with the square of its scale); and not
    squared, its pull on a head stays the same as the head closes in on its guide, where an
    MSE's fades to nothing beside the adversarial loss."""
    lengths = body_lengths(real).clamp_min(1e-6)
    offset = (head - real[..., HEAD, :]) / lengths[..., None]
    return torch.sqrt((offset**2).sum(-1) + PATH_LOSS_EPS**2).mean()


def lr_factor(epoch: int, decay: float, floor: float) -> float:
    """The public code's per-epoch learning-rate factor (epoch counted from 0)."""
    return math.exp(-decay * epoch) * (1 - floor) + floor


class Trainer:
    """Both networks, their optimizers, schedulers and AMP scalers, and one training step.

    `generator` replaces the Path2Pose generator by another model of the same interface (a
    decoder variant or a baseline, stages/path2pose/baselines.py); `adversarial=False` trains it
    with the MSE pose loss alone (the paper's baselines), with no discriminator.
    """

    def __init__(
        self,
        params: Params,
        device: str,
        generator: torch.nn.Module | None = None,
        adversarial: bool = True,
    ):
        self.params, self.device = params, torch.device(device)
        self.cfg = params.model_config()
        self.G = (generator if generator is not None else Generator(self.cfg)).to(self.device)
        self.D = Discriminator(self.cfg).to(self.device) if adversarial else None
        betas = tuple(params.adam_betas)

        def factor(epoch: int) -> float:
            return lr_factor(epoch, params.lr_decay, params.lr_floor)

        self.opt_g = torch.optim.Adam(self.G.parameters(), lr=params.lr_g, betas=betas)
        self.sched_g = torch.optim.lr_scheduler.LambdaLR(self.opt_g, factor)
        self.opt_d = self.sched_d = None
        if self.D is not None:
            self.opt_d = torch.optim.Adam(self.D.parameters(), lr=params.lr_d, betas=betas)
            self.sched_d = torch.optim.lr_scheduler.LambdaLR(self.opt_d, factor)
        cuda = self.device.type == "cuda"
        self.amp_dtype = None
        if cuda and params.amp:
            bf16 = torch.cuda.is_bf16_supported()
            self.amp_dtype = torch.bfloat16 if bf16 else torch.float16
        elif self.device.type == "cpu" and params.cpu_precision == "bf16":
            self.amp_dtype = torch.bfloat16
        # Loss scaling is needed for float16 only; bfloat16 has float32's range.
        scaling = self.amp_dtype == torch.float16
        self.scaler_g = torch.amp.GradScaler("cuda", enabled=scaling)
        self.scaler_d = torch.amp.GradScaler("cuda", enabled=scaling)

    def autocast(self):
        if self.amp_dtype is None:
            return nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.amp_dtype)

    def step(self, real: torch.Tensor) -> tuple[float, float, float]:
        """One D update then one G update on a batch of real windows (B, 40, 22, 2); without a
        discriminator, one MSE pose-loss update. Returns (D loss, G adversarial loss, path loss);
        the MSE step returns its pose loss in place of the adversarial one, D loss NaN."""
        if self.D is None:
            return self.mse_step(real)
        p, k = self.params, self.cfg.n_init
        init, path = real[:, :k], real[:, :, HEAD]
        with self.autocast():
            fake = self.G(path[:, k:], init)
            fake_full = torch.cat([init, fake.to(real.dtype)], dim=1)
            score_real = self.D(real, path)
            score_fake = self.D(fake_full.detach(), path)
            loss_d = 0.5 * (
                F.mse_loss(score_real.float(), torch.full_like(score_real.float(), p.real_target))
                + F.mse_loss(score_fake.float(), torch.full_like(score_fake.float(), p.fake_target))
            )
        self.opt_d.zero_grad(set_to_none=True)
        self.scaler_d.scale(loss_d).backward()
        self.scaler_d.step(self.opt_d)
        self.scaler_d.update()

        # D's weights get no gradient from G's loss (it would be discarded anyway): skipping
        # it saves a third of the discriminator's backward pass.
        self.D.requires_grad_(False)
        with self.autocast():
            score = self.D(fake_full, path).float()
            loss_adv = F.mse_loss(score, torch.full_like(score, p.real_target))
            loss_path = path_loss(fake[:, :, HEAD].float(), real[:, k:])
            loss_g = loss_adv + p.path_weight * loss_path
        self.opt_g.zero_grad(set_to_none=True)
        self.scaler_g.scale(loss_g).backward()
        self.scaler_g.step(self.opt_g)
        self.scaler_g.update()
        self.D.requires_grad_(True)
        return loss_d.item(), loss_adv.item(), loss_path.item()

    def mse_step(self, real: torch.Tensor) -> tuple[float, float, float]:
        """The baselines' update: MSE between synthesized and real poses of the 35 frames."""
        k = self.cfg.n_init
        init, path = real[:, :k], real[:, :, HEAD]
        with self.autocast():
            fake = self.G(path[:, k:], init).float()
            loss = F.mse_loss(fake, real[:, k:])
        self.opt_g.zero_grad(set_to_none=True)
        self.scaler_g.scale(loss).backward()
        self.scaler_g.step(self.opt_g)
        self.scaler_g.update()
        with torch.no_grad():
            loss_path = path_loss(fake[:, :, HEAD], real[:, k:])
        return math.nan, loss.item(), loss_path.item()

    @torch.inference_mode()
    def synthesize(self, windows: np.ndarray, batch_size: int) -> np.ndarray:
        """Poses (m, 35, 22, 2) from the real first 5 frames and real head path of windows.

        Runs G's eval-mode function (an InferenceGenerator for Path2Pose, an eval-mode copy
        otherwise, built anew from the current weights), under the training precision."""
        G = inference_model(self.G)
        out = []
        for start in range(0, len(windows), batch_size):
            real = torch.from_numpy(windows[start : start + batch_size]).to(self.device)
            k = self.cfg.n_init
            with self.autocast():
                out.append(G(real[:, k:, HEAD], real[:, :k]).float().cpu().numpy())
        return np.concatenate(out)

    def _parts(self) -> dict:
        parts = {
            "generator": self.G,
            "opt_g": self.opt_g,
            "sched_g": self.sched_g,
            "scaler_g": self.scaler_g,
        }
        if self.D is not None:
            parts.update(
                discriminator=self.D, opt_d=self.opt_d, sched_d=self.sched_d, scaler_d=self.scaler_d
            )
        return parts

    def state(self) -> dict:
        return {name: part.state_dict() for name, part in self._parts().items()}

    def load_state(self, state: dict) -> None:
        for name, part in self._parts().items():
            part.load_state_dict(state[name])


def evaluate_windows(trainer: Trainer, windows: np.ndarray, batch_size: int) -> dict[str, float]:
    """Path MSE, path NMPJPE and path CC of the synthesized 35 frames of each window, and their
    bodies' mean length over the real ones' (a path held by stretching the body shows there)."""
    k = trainer.cfg.n_init
    poses = trainer.synthesize(windows, batch_size)
    synth, guide = poses[..., HEAD, :], windows[:, k:, HEAD]
    nmpjpe = path_nmpjpe(synth, windows[:, k:])
    cc = path_cc(guide, synth)
    return {
        "body_length_ratio": float(body_length(poses).mean() / body_length(windows[:, k:]).mean()),
        "path_mse": float(((synth - guide) ** 2).mean()),
        "path_nmpjpe": float(nmpjpe.mean()),
        "path_nmpjpe_std": float(nmpjpe.std()),
        "path_cc": float(np.nanmean(cc)),
        "path_cc_std": float(np.nanstd(cc)),
    }


def load_checkpoint(path: str | Path) -> dict:
    """A checkpoint dict, read without pickle; InputError when it is not ours."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint file not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a corrupt or foreign file
        raise InputError(path, f"not a readable checkpoint: {exc}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, f"not a dlpose Path2Pose checkpoint (format {CHECKPOINT_FORMAT})")
    return ckpt


def missing_fields(ckpt: dict, cls: type = Path2PoseConfig) -> dict:
    """Model fields an older checkpoint does not store, with the defaults they are taken as
    (the behaviour it was trained with: each new field's default is the old behaviour)."""
    known = {f.name: f.default for f in fields(cls)}
    return {name: value for name, value in known.items() if name not in ckpt["config"]}


def check_config(ckpt: dict, cfg: Path2PoseConfig, path: str | Path) -> None:
    """InputError naming every model field in which the checkpoint differs from cfg (a field
    an older checkpoint lacks counts as its default)."""
    stored = {**missing_fields(ckpt, type(cfg)), **ckpt["config"]}
    wanted = asdict(cfg)
    diffs = []
    for name in sorted(set(stored) | set(wanted)):
        a, b = stored.get(name), wanted.get(name)
        if isinstance(a, list | tuple) and isinstance(b, list | tuple):
            a, b = tuple(a), tuple(b)
        if a != b:
            diffs.append(f"{name} (checkpoint {a!r}, requested {b!r})")
    if diffs:
        raise InputError(path, "model config does not match the checkpoint: " + "; ".join(diffs))


def config_of(ckpt: dict, path: str | Path = "checkpoint") -> Path2PoseConfig:
    """The checkpoint's Path2Pose config; InputError for fields this dlpose does not know."""
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in ckpt["config"].items()}
    unknown = sorted(set(values) - {f.name for f in fields(Path2PoseConfig)})
    if unknown:
        raise InputError(
            path,
            f"model fields unknown to this dlpose: {', '.join(unknown)} (made by a newer version?)",
        )
    return Path2PoseConfig(**values)


def model_of(ckpt: dict) -> str:
    """The checkpoint's model name (checkpoints from before the comparison models: path2pose)."""
    return ckpt.get("model", "path2pose")


def generator_of(
    ckpt: dict, path: str | Path = "checkpoint", warn: Callable[[str], None] = lambda m: None
) -> torch.nn.Module:
    """The trained generator (Path2Pose, a variant or a baseline) of a checkpoint, eval mode;
    a checkpoint from an older dlpose is loaded with the fields it lacks named in a warning."""
    name = model_of(ckpt)
    cls = Path2PoseConfig if name in baselines.VARIANTS else BaselineConfig
    missing = missing_fields(ckpt, cls)
    if missing:
        taken = ", ".join(f"{k} = {v!r}" for k, v in missing.items())
        warn(f"{path}: a checkpoint from an older dlpose; its model lacks {taken} (taken so)")
    if name in baselines.VARIANTS:
        config_of(ckpt, path)  # unknown fields: a clear error
    try:
        G = baselines.build(name, ckpt["config"])
        G.load_state_dict(ckpt["generator"])
    except (ValueError, TypeError, RuntimeError, KeyError) as exc:
        raise InputError(path, f"cannot build its {name} model: {exc}") from None
    return G.eval()


def save_checkpoint(path: Path, ckpt: dict) -> None:
    """Write atomically: an interrupted write never leaves a truncated checkpoint behind."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, path)


def _rng_state(device: torch.device, shuffle: torch.Generator) -> dict:
    state = {"torch": torch.get_rng_state(), "shuffle": shuffle.get_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict, device: torch.device, shuffle: torch.Generator) -> None:
    torch.set_rng_state(state["torch"])
    shuffle.set_state(state["shuffle"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def train(
    train_windows: np.ndarray,
    test_windows: np.ndarray,
    params: Params,
    out: Path,
    *,
    device: str = "cpu",
    seed: int = 0,
    data: dict | None = None,
    progress: Callable[[Iterable, int, str], Iterable] | None = None,
    warn: Callable[[str], None] = lambda message: None,
    model: str = "path2pose",
    model_cfg: Path2PoseConfig | BaselineConfig | None = None,
    warm_start: dict | None = None,
) -> tuple[Trainer, list[dict]]:
    """Train (or resume) to params.epochs; write out/checkpoint.pt and out/history.csv.

    `model` names the model of the comparison (stages/path2pose/baselines.py) and `model_cfg`
    its sizes (default: Path2Pose at params' sizes); the baselines train with the MSE pose loss.
    `warm_start` (a Path2Pose checkpoint) starts a fresh run from its discriminator and from
    every generator weight outside the decoder (a decoder variant keeps Path2Pose's encoders).
    All randomness (weights, noise, dropout, batch order) comes from `seed` through torch
    generators whose states are checkpointed, so a resumed run continues bit-identically on
    the CPU. The caller's global torch RNG state is left as it was.
    """
    out = Path(out)
    dev = torch.device(device)
    cfg = model_cfg if model_cfg is not None else params.model_config()
    batch = params.batch_size
    if len(train_windows) < batch:
        warn(f"only {len(train_windows)} train windows: batch size {batch} -> {len(train_windows)}")
        batch = len(train_windows)
    val = test_windows[: params.val_windows or None]
    ckpt = None
    if params.resume:
        ckpt = load_checkpoint(params.resume)
        check_config(ckpt, cfg, params.resume)
        if ckpt.get("path_loss") != PATH_LOSS:
            warn(
                f"{params.resume}: trained with the path loss as an MSE in the dataset's units "
                "(an older dlpose); it goes on with the path loss in body lengths, weighed "
                f"path_weight = {params.path_weight}"
            )
    forked = [dev] if dev.type == "cuda" else []
    with torch.random.fork_rng(devices=forked):
        torch.manual_seed(seed)
        shuffle = torch.Generator().manual_seed(seed)
        generator = baselines.build(model, cfg)
        if hasattr(generator, "fit"):  # the MANN's gating features, from the training frames
            generator.fit(train_windows)
        trainer = Trainer(params, device, generator, baselines.is_adversarial(model))
        if warm_start is not None and ckpt is None:
            own = trainer.G.state_dict()
            shared = {
                k: v
                for k, v in warm_start["generator"].items()
                if not k.startswith("blocks.") and k in own and own[k].shape == v.shape
            }
            trainer.G.load_state_dict(shared, strict=False)
            if trainer.D is not None:
                trainer.D.load_state_dict(warm_start["discriminator"])
        history: list[dict] = []
        first_epoch = 1
        if ckpt is not None:
            trainer.load_state(ckpt)
            _set_rng_state(ckpt["rng"], dev, shuffle)
            history = list(ckpt["history"])
            first_epoch = ckpt["epoch"] + 1
            data = ckpt["data"]
        data = data if data is not None else {}
        epochs = range(first_epoch, params.epochs + 1)
        steps_per_epoch = len(train_windows) // batch
        iterator = progress(epochs, len(epochs), "epochs") if progress else epochs
        train_tensor = torch.from_numpy(train_windows)
        for epoch in iterator:
            started = time.perf_counter()
            order = torch.randperm(len(train_windows), generator=shuffle)
            losses = []
            for i in range(steps_per_epoch):
                real = train_tensor[order[i * batch : (i + 1) * batch]].to(dev)
                losses.append(trainer.step(real))
            lr_g = trainer.opt_g.param_groups[0]["lr"]
            lr_d = trainer.opt_d.param_groups[0]["lr"] if trainer.opt_d else math.nan
            trainer.sched_g.step()
            if trainer.sched_d:
                trainer.sched_d.step()
            d_loss, g_adv, g_path = np.mean(losses, axis=0)
            scores = evaluate_windows(trainer, val, batch)
            history.append(
                {
                    "epoch": epoch,
                    "d_loss": float(d_loss),
                    "g_loss_adv": float(g_adv),
                    "g_loss_path": float(g_path),
                    "val_path_mse": scores["path_mse"],
                    "val_path_nmpjpe": scores["path_nmpjpe"],
                    "val_path_cc": scores["path_cc"],
                    "val_body_length_ratio": scores["body_length_ratio"],
                    "lr_g": lr_g,
                    "lr_d": lr_d,
                    "seconds": time.perf_counter() - started,
                }
            )
            pd.DataFrame(history).to_csv(out / HISTORY, index=False)
            if epoch % params.checkpoint_every == 0 or epoch == params.epochs:
                ckpt = {
                    "format": CHECKPOINT_FORMAT,
                    "model": model,
                    "path_loss": PATH_LOSS,
                    "epoch": epoch,
                    "config": asdict(cfg),
                    "params": asdict(params),
                    **trainer.state(),
                    "rng": _rng_state(dev, shuffle),
                    "history": history,
                    "data": data,
                }
                save_checkpoint(out / CHECKPOINT, ckpt)
        if not history:
            raise InputError(params.resume or out, f"nothing to train: epochs = {params.epochs}")
    return trainer, history
