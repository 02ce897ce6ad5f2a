"""The models Path2Pose is compared with (paper 3.4, Tables 1 and 2), on its own interface.

Every model here is `G(path (B, 35, 2), init (B, 5, 22, 2)) -> poses (B, 35, 22, 2)` in the
window's frame, like the Path2Pose generator, so they share its data path, its trainer
(stages/path2pose/trainer.py) and its evaluation. Two kinds:
- the Path2Pose decoder variants (Table 2): the Generator itself with `decoder` "lstm" or
  "gcn" (model.py), trained exactly as Path2Pose is (LSGAN + path loss);
- the baselines (Table 1), trained with the MSE pose loss alone, as the paper trains them. The
  paper names them by their sources; what each one is here, in a few lines:
  CNN (after TrajectoryCNN, Liu XL 2021): the initial poses encoded by a vanilla RNN, then a
  stack of residual temporal convolutions over the 35 frames of [guiding path, pose code];
  RNN (after ERD, Fragkiadaki 2015): encoder MLP -> LSTM -> decoder MLP; the LSTM reads the
  5 encoded initial poses, then the 35 encoded path points;
  MANN (Zhang H 2018): a fully connected sequence-to-sequence network whose weights are blended
  per sample from `experts` sets by a gating network that reads eigenwave 1 and eigenbody 1 of
  the initial poses (PCA fitted on the training frames, kept as buffers).
The public Path2Pose code does not include these baselines, so their widths are ours
(BaselineConfig), chosen near the generator's size at the paper's settings.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stages.common.skeleton import HEAD, N_KEYPOINTS, PAIRS, TAIL
from stages.path2pose.metrics import ShapeSpace
from stages.path2pose.model import Generator, Path2PoseConfig, check_shape

#: Every model of the comparison: the paper's, its two decoder variants, the three baselines.
VARIANTS = {"path2pose": "attn", "variant_gcn": "gcn", "variant_lstm": "lstm"}
BASELINES = ("cnn", "rnn", "mann")
MODELS = (*VARIANTS, *BASELINES)


@dataclass(frozen=True)
class BaselineConfig:
    """Sizes of a baseline (CNN, RNN or MANN); the defaults give each about 1-2 M parameters."""

    n_init: int = 5
    n_synth: int = 35
    n_keypoints: int = N_KEYPOINTS
    hidden: int = 256  # width of every hidden layer
    layers: int = 2  # residual conv blocks (CNN), LSTM layers (RNN), hidden layers (MANN)
    kernel: int = 5  # CNN: temporal kernel (frames)
    experts: int = 4  # MANN: expert weight sets blended by the gating network
    gate_hidden: int = 32  # MANN: the gating network's width

    def __post_init__(self):
        for f in fields(BaselineConfig):  # not a subclass's extra fields
            if getattr(self, f.name) < 1:
                raise ValueError(
                    f"BaselineConfig.{f.name} must be >= 1, got {getattr(self, f.name)}"
                )
        if self.kernel % 2 == 0:
            raise ValueError(f"BaselineConfig.kernel must be odd, got {self.kernel}")


class _Baseline(nn.Module):
    def __init__(self, cfg: BaselineConfig):
        super().__init__()
        self.cfg = cfg
        self.d_pose = 2 * cfg.n_keypoints

    def check(self, path: torch.Tensor, init: torch.Tensor) -> None:
        check_shape("path", path, (self.cfg.n_synth, 2))
        check_shape("init", init, (self.cfg.n_init, self.cfg.n_keypoints, 2))

    def poses(self, flat: torch.Tensor) -> torch.Tensor:  # (B, T, 44) -> (B, T, 22, 2)
        return flat.view(flat.shape[0], flat.shape[1], self.cfg.n_keypoints, 2)


class CNNBaseline(_Baseline):
    """Vanilla-RNN pose code, then residual temporal convolutions over [path, code] per frame."""

    def __init__(self, cfg: BaselineConfig):
        super().__init__(cfg)
        h = cfg.hidden
        self.encoder = nn.RNN(self.d_pose, h, batch_first=True)
        self.embed = nn.Conv1d(2 + h, h, 1)
        pad = cfg.kernel // 2
        self.convs = nn.ModuleList(
            nn.Conv1d(h, h, cfg.kernel, padding=pad, padding_mode="replicate")
            for _ in range(2 * cfg.layers)
        )
        self.out = nn.Conv1d(h, self.d_pose, 1)

    def forward(self, path: torch.Tensor, init: torch.Tensor) -> torch.Tensor:
        self.check(path, init)
        b, t = path.shape[:2]
        _, code = self.encoder(init.reshape(b, self.cfg.n_init, -1))  # (1, B, h)
        x = torch.cat([path, code[0][:, None].expand(b, t, -1)], -1).transpose(1, 2)
        x = F.leaky_relu(self.embed(x))  # (B, h, T)
        for first, second in zip(self.convs[::2], self.convs[1::2], strict=True):
            x = F.leaky_relu(x + second(F.leaky_relu(first(x))))
        return self.poses(self.out(x).transpose(1, 2))


class RNNBaseline(_Baseline):
    """ERD: per-frame encoder MLP, an LSTM over the 5 initial poses then the 35 path points,
    per-frame decoder MLP."""

    def __init__(self, cfg: BaselineConfig):
        super().__init__(cfg)
        h = cfg.hidden
        self.pose_encoder = nn.Sequential(
            nn.Linear(self.d_pose, h), nn.LeakyReLU(), nn.Linear(h, h)
        )
        self.path_encoder = nn.Sequential(nn.Linear(2, h), nn.LeakyReLU(), nn.Linear(h, h))
        self.lstm = nn.LSTM(h, h, num_layers=cfg.layers, batch_first=True)
        self.decoder = nn.Sequential(nn.Linear(h, h), nn.LeakyReLU(), nn.Linear(h, self.d_pose))

    def forward(self, path: torch.Tensor, init: torch.Tensor) -> torch.Tensor:
        self.check(path, init)
        b = path.shape[0]
        _, state = self.lstm(self.pose_encoder(init.reshape(b, self.cfg.n_init, -1)))
        hidden, _ = self.lstm(self.path_encoder(path), state)
        return self.poses(self.decoder(hidden))


def shape_features(poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(normalized segment lengths (..., 11), angles between segments (..., 10)) of poses
    (..., 22, 2): stages.common.skeleton's wave and angle vectors, in torch (the MANN's gating
    input)."""
    pairs = torch.as_tensor(PAIRS, device=poses.device)
    mids = 0.5 * (poses[..., pairs[:, 0], :] + poses[..., pairs[:, 1], :])
    nodes = torch.cat([poses[..., TAIL : TAIL + 1, :], mids, poses[..., HEAD : HEAD + 1, :]], -2)
    v = nodes.diff(dim=-2)
    lengths = v.norm(dim=-1)
    a, b = v[..., :-1, :], v[..., 1:, :]
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    angles = torch.atan2(cross, (a * b).sum(-1))
    return lengths / lengths.sum(-1, keepdim=True).clamp_min(1e-12), angles


class MANNBaseline(_Baseline):
    """Mode-adaptive network: a gating MLP on eigenwave 1 and eigenbody 1 of the initial poses
    blends `experts` weight sets of a fully connected network [init poses, path] -> 35 poses."""

    def __init__(self, cfg: BaselineConfig):
        super().__init__(cfg)
        k, h = cfg.experts, cfg.hidden
        widths = [
            cfg.n_init * self.d_pose + 2 * cfg.n_synth,
            *[h] * cfg.layers,
            cfg.n_synth * self.d_pose,
        ]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in itertools.pairwise(widths):
            bound = 1 / np.sqrt(a)  # nn.Linear's initialization, per expert
            self.weights.append(nn.Parameter(torch.empty(k, a, b).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.zeros(k, b)))
        self.gate = nn.Sequential(
            nn.Linear(2 * cfg.n_init, cfg.gate_hidden),
            nn.ELU(),
            nn.Linear(cfg.gate_hidden, cfg.gate_hidden),
            nn.ELU(),
            nn.Linear(cfg.gate_hidden, k),
        )
        # Eigenwave 1 and eigenbody 1 (mean and first component), set by fit().
        self.register_buffer("wave_mean", torch.zeros(11))
        self.register_buffer("wave_axis", torch.zeros(11))
        self.register_buffer("body_mean", torch.zeros(10))
        self.register_buffer("body_axis", torch.zeros(10))

    def fit(self, train_windows: np.ndarray) -> None:
        """Fit the gating input's eigenwave 1 and eigenbody 1 on the training frames."""
        space = ShapeSpace(train_windows[:, :: max(1, train_windows.shape[1] // 8)], 1)
        for name, pca in (("wave", space.waves_pca), ("body", space.bodies_pca)):
            getattr(self, f"{name}_mean").copy_(torch.as_tensor(pca.mean_, dtype=torch.float32))
            axis = torch.as_tensor(pca.components_[0], dtype=torch.float32)
            getattr(self, f"{name}_axis").copy_(axis)

    def forward(self, path: torch.Tensor, init: torch.Tensor) -> torch.Tensor:
        self.check(path, init)
        b = path.shape[0]
        waves, angles = shape_features(init)  # (B, 5, 11), (B, 5, 10)
        gate_in = torch.cat(
            [(waves - self.wave_mean) @ self.wave_axis, (angles - self.body_mean) @ self.body_axis],
            -1,
        )
        blend = torch.softmax(self.gate(gate_in), -1)  # (B, experts)
        x = torch.cat([init.reshape(b, -1), path.reshape(b, -1)], -1)
        last = len(self.weights) - 1
        for i, (w, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.einsum("bi,bk,kio->bo", x, blend, w) + blend @ bias
            if i < last:
                x = F.elu(x)
        return self.poses(x.view(b, self.cfg.n_synth, -1))


_BASELINE_CLASSES = {"cnn": CNNBaseline, "rnn": RNNBaseline, "mann": MANNBaseline}


def is_adversarial(name: str) -> bool:
    """Path2Pose and its decoder variants train as GANs; the baselines with the MSE pose loss."""
    check_name(name)
    return name in VARIANTS


def check_name(name: str) -> None:
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; models: {', '.join(MODELS)}")


def model_config(name: str, path2pose: Path2PoseConfig, baseline: BaselineConfig):
    """The config a model of the comparison is built from: Path2Pose's own for it and its
    variants (decoder replaced, every other size kept), `baseline` for the baselines."""
    check_name(name)
    if name in VARIANTS:
        values = {**asdict(path2pose), "decoder": VARIANTS[name]}
        return Path2PoseConfig(**values)
    return baseline


def build(name: str, config: dict | Path2PoseConfig | BaselineConfig) -> nn.Module:
    """A fresh (untrained) model of the comparison from its config (a dict as checkpoints hold)."""
    check_name(name)
    if isinstance(config, dict):
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}
        config = (Path2PoseConfig if name in VARIANTS else BaselineConfig)(**values)
    if name in VARIANTS:
        return Generator(config)
    return _BASELINE_CLASSES[name](config)
