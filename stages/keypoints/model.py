"""The keypoint model: an HRNet backbone (timm, random weights) with a heatmap head, and the
sub-pixel decoding of its heatmaps.

The backbone's four branches (strides 4 to 32) are brought to stride 4 and concatenated, as
HRNetV2 does for dense prediction; a 1 x 1 convolution fuses them. With `heatmap_stride` 2 the
fused map is upsampled once more and joined with the stem's stride-2 features before the output
layer: a larva's edge points sit a few pixels apart, and finer heatmaps halve the quantization
that decoding has to undo. One heatmap per keypoint, read as a distribution over its cells
(softmax) and trained towards a Gaussian target (sigma in heatmap cells) by cross-entropy
(stages/keypoints/trainer.py).

Coordinates: heatmap cell (u, v) stands for the crop pixel (s u + (s - 1) / 2, s v + (s - 1) / 2)
with s the stride (cell centres on the pixels they cover); `heatmap_targets` and `decode` use the
same mapping, so decoding a rendered target returns its point.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy.ndimage import gaussian_filter
from torch import nn

from pipeline.errors import InputError
from stages.common import training
from stages.common.skeleton import MIRROR, N_KEYPOINTS


@dataclass(frozen=True)
class KeypointConfig:
    backbone: str = "hrnet_w32"  # the paper preset; the demo: hrnet_w18_small
    crop_size: tuple[int, int] = (256, 128)  # (height, width) of the crops it reads
    heatmap_stride: int = 2  # 2 or 4
    head_channels: int = 64
    sigma: float = 1.5  # target Gaussian, in heatmap cells

    def __post_init__(self):
        if self.heatmap_stride not in (2, 4):
            raise ValueError(f"heatmap_stride must be 2 or 4, got {self.heatmap_stride}")
        h, w = self.crop_size
        if h % 32 or w % 32:
            raise ValueError(
                f"crop_size must be multiples of 32 (HRNet's stride), got {self.crop_size}"
            )

    @property
    def heatmap_size(self) -> tuple[int, int]:
        return self.crop_size[0] // self.heatmap_stride, self.crop_size[1] // self.heatmap_stride


class HeatmapNet(nn.Module):
    def __init__(self, cfg: KeypointConfig):
        super().__init__()
        import timm

        self.cfg = cfg
        self.backbone = timm.create_model(
            cfg.backbone, pretrained=False, features_only=True, feature_location="", in_chans=1
        )
        channels = self.backbone.feature_info.channels()  # stem (stride 2), then the branches
        c = cfg.head_channels
        self.fuse = nn.Sequential(
            nn.Conv2d(sum(channels[1:]), c, 1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True)
        )
        self.refine = None
        if cfg.heatmap_stride == 2:
            self.refine = nn.Sequential(
                nn.Conv2d(c + channels[0], c, 3, padding=1, bias=False),
                nn.BatchNorm2d(c),
                nn.ReLU(inplace=True),
            )
        self.out = nn.Conv2d(c, N_KEYPOINTS, 1)
        # Channels-last weights: each convolution then reads and writes oneDNN's native layout
        # instead of reordering around every call. Measured on the demo's HRNet-W18-small on
        # this 2-core CPU, batch 32 at 128 x 64: a bf16 training step 0.28 -> 0.20 s, fp32
        # 0.41 -> 0.34 s; inference of 64 crops 0.125 -> 0.070 s (bf16). Not measured on a GPU.
        self.to(memory_format=torch.channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Crops (B, 1, H, W) in [0, 1] -> heatmaps (B, 22, H / s, W / s)."""
        stem, *branches = self.backbone(x)
        size = branches[0].shape[-2:]
        ups = [
            F.interpolate(b, size=size, mode="bilinear", align_corners=False) for b in branches[1:]
        ]
        y = self.fuse(torch.cat([branches[0], *ups], dim=1))
        if self.refine is not None:
            y = F.interpolate(y, size=stem.shape[-2:], mode="bilinear", align_corners=False)
            y = self.refine(torch.cat([y, stem], dim=1))
        return self.out(y)


def to_cells(points: np.ndarray, stride: int) -> np.ndarray:
    """Crop pixel coordinates -> heatmap cell coordinates."""
    return (np.asarray(points, np.float64) - (stride - 1) / 2) / stride


def to_pixels(cells: np.ndarray, stride: int) -> np.ndarray:
    """Heatmap cell coordinates -> crop pixel coordinates."""
    return np.asarray(cells, np.float64) * stride + (stride - 1) / 2


def heatmap_targets(points: np.ndarray, cfg: KeypointConfig) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian targets (22, h, w) for crop points (22, 2), and weights (22,): 0 for a keypoint
    not annotated (NaN) or outside the crop, so it teaches nothing."""
    h, w = cfg.heatmap_size
    cells = to_cells(points, cfg.heatmap_stride)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    out = np.zeros((N_KEYPOINTS, h, w), np.float32)
    weight = np.zeros(N_KEYPOINTS, np.float32)
    for k, (u, v) in enumerate(cells):
        if not (np.isfinite(u) and np.isfinite(v)) or not (-1 <= u <= w and -1 <= v <= h):
            continue
        out[k] = np.exp(-((xs - u) ** 2 + (ys - v) ** 2) / (2 * cfg.sigma**2))
        weight[k] = 1.0
    return out, weight


def probabilities(logits: torch.Tensor) -> torch.Tensor:
    """The model's heatmaps as distributions over the cells (softmax per keypoint)."""
    b, k, h, w = logits.shape
    return torch.softmax(logits.reshape(b, k, -1), dim=-1).reshape(b, k, h, w)


def decode(heatmaps: np.ndarray, stride: int, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel keypoints (B, 22, 2) in crop pixels and confidences (B, 22) from heatmaps
    (distributions over the cells, see `probabilities`).

    The peak is refined by one Newton step on the log of the heatmap smoothed by the target's
    Gaussian (the distribution-aware decoding of Zhang et al., DARK, CVPR 2020): about twice
    as precise as the argmax cell. The confidence is the probability within one cell of the
    peak: near 1 for one sharp peak, low when the model is unsure where the point is.
    """
    hm = np.asarray(heatmaps, np.float64)
    b, k, _, w = hm.shape
    flat = hm.reshape(b, k, -1)
    index = flat.argmax(axis=-1)
    v, u = np.divmod(index, w)
    around = np.pad(hm, ((0, 0), (0, 0), (1, 1), (1, 1)))
    bi0, ki0 = np.meshgrid(np.arange(b), np.arange(k), indexing="ij")
    conf = sum(around[bi0, ki0, v + 1 + dy, u + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1))
    conf = np.clip(conf, 0.0, 1.0)
    smooth = gaussian_filter(hm, sigma=(0, 0, sigma, sigma), mode="nearest")
    log = np.log(np.maximum(smooth, 1e-10))
    pad = np.pad(log, ((0, 0), (0, 0), (1, 1), (1, 1)), mode="edge")
    bi, ki = np.meshgrid(np.arange(b), np.arange(k), indexing="ij")
    yc, xc = v + 1, u + 1

    def at(dy, dx):
        return pad[bi, ki, yc + dy, xc + dx]

    dx = 0.5 * (at(0, 1) - at(0, -1))
    dy = 0.5 * (at(1, 0) - at(-1, 0))
    dxx = at(0, 1) - 2 * at(0, 0) + at(0, -1)
    dyy = at(1, 0) - 2 * at(0, 0) + at(-1, 0)
    dxy = 0.25 * (at(1, 1) - at(1, -1) - at(-1, 1) + at(-1, -1))
    det = dxx * dyy - dxy**2
    ok = det > 1e-12  # a proper maximum; else keep the cell
    safe = np.where(ok, det, 1.0)
    off_x = np.where(ok, -(dyy * dx - dxy * dy) / safe, 0.0)
    off_y = np.where(ok, -(dxx * dy - dxy * dx) / safe, 0.0)
    cells = np.stack([u + np.clip(off_x, -1, 1), v + np.clip(off_y, -1, 1)], axis=-1)
    return to_pixels(cells, stride).astype(np.float32), conf.astype(np.float32)


FORMAT = "dlpose.keypoints/1"


def is_validation(video: str, source_frame: int, fraction: float) -> bool:
    digest = hashlib.sha256(f"{video}/{int(source_frame)}".encode()).digest()
    return int.from_bytes(digest[4:8], "little") / 2**32 < fraction


def load_weights(model: HeatmapNet, path) -> list[str]:
    """A local weights file: a keypoint checkpoint or state dict, or an HRNet backbone's."""
    path = Path(path)
    state = training.read_torch_file(path, "weights")
    state = state.get("model", state) if isinstance(state, dict) else state
    own = model.state_dict()
    if not any(k in own for k in state):
        state = {f"backbone.{k}": v for k, v in state.items()}
    matched = {k: v for k, v in state.items() if k in own and v.shape == own[k].shape}
    if len(matched) < 0.5 * len(own):
        raise InputError(path, "weights of another architecture (few tensors match this model)")
    model.load_state_dict(matched, strict=False)
    return sorted(set(own) - set(matched))


#: The crop's own symmetries, as (the axes a view flips, whether it swaps the two sides): the
#: mirror (flip_test), the 180-degree turn (turn_test), and with both their composition, the
#: upside-down mirror. A view's heatmaps are flipped back over the same axes.
MIRROR_VIEW, TURN_VIEW, UPSIDE_DOWN_MIRROR_VIEW = ((-1,), True), ((-2, -1), False), ((-2,), True)


#: The views the pose path averages in, `estimate`'s defaults (and so score-real's, and the
#: demo's scores of models that made no poses): both, for the measured reasons in estimate.Params.
FLIP_TEST, TURN_TEST = True, True


def averaged_views(flip_test: bool, turn_test: bool) -> list[tuple[tuple[int, ...], bool]]:
    """The views predict averages in besides the crop itself."""
    views = [MIRROR_VIEW] if flip_test else []
    if turn_test:
        views += [TURN_VIEW, UPSIDE_DOWN_MIRROR_VIEW] if flip_test else [TURN_VIEW]
    return views


@torch.inference_mode()
def predict(
    model: HeatmapNet,
    crops: np.ndarray,
    cfg: KeypointConfig,
    device,
    batch: int = 64,
    flip_test: bool = False,
    cpu_precision: str = "fp32",
    turn_test: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (n, 22, 2) in crop px and confidences (n, 22) of crops (n, h, w) in [0, 1].

    With `flip_test`, the mirrored crop's heatmaps (sides swapped back) are averaged in; with
    `turn_test`, the crop turned 180 degrees (heatmaps turned back; with both, the upside-down
    mirror too). The crop stage leaves which end is up undecided, so a model should read the
    head from the larva and not from where it sits in the crop; the turn test makes the poses
    exactly independent of that choice: a crop and its turn give the same pose. The network
    runs at `cpu_precision` on the CPU (training.cpu_autocast); the heatmaps are decoded in
    float32."""
    model.eval()
    points, conf = [], []
    precision = training.cpu_autocast(device, cpu_precision)
    views = averaged_views(flip_test, turn_test)
    swap = torch.from_numpy(MIRROR).to(device)  # the side-swapping channel order
    for start in range(0, len(crops), batch):
        x = torch.from_numpy(np.ascontiguousarray(crops[start : start + batch])[:, None]).to(device)
        with precision:
            logits = [model(x)] + [model(torch.flip(x, dims=axes)) for axes, _ in views]
        heat = probabilities(logits[0].float())
        for (axes, swaps), view_logits in zip(views, logits[1:], strict=True):
            # A flipped view's heatmap cell u stands for crop pixel (w - 1) - pixel(u) along each
            # flipped axis: flip back, and swap the two sides' channels where the view mirrors.
            view = torch.flip(probabilities(view_logits.float()), dims=axes)
            heat = heat + (view[:, swap] if swaps else view)
        heat = heat / (1 + len(views))
        p, c = decode(heat.cpu().numpy(), cfg.heatmap_stride, cfg.sigma)
        points.append(p)
        conf.append(c)
    return np.concatenate(points), np.concatenate(conf)


def load_model(folder: Path, device: str, round_: int | None = None):
    """The trained keypoint model of a `keypoint_model` folder (its last round's, or round
    `round_`'s), in eval mode, and its config."""
    name = training.CHECKPOINT if round_ is None else training.round_file(round_)
    return load_checkpoint_model(Path(folder) / name, device)


def load_checkpoint_model(path: Path, device: str):
    """The keypoint model of one checkpoint file (a round's, or the pretrained one), in eval
    mode, and its config."""
    ckpt = training.load_checkpoint(path, FORMAT, "keypoint")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in ckpt["config"].items()}
    cfg = KeypointConfig(**values)
    model = HeatmapNet(cfg)
    heads = ckpt["model"].get("out.weight")
    if heads is not None and heads.shape[0] != N_KEYPOINTS:
        raise InputError(
            path, f"a model of {heads.shape[0]} keypoints; dlpose's skeleton has {N_KEYPOINTS}"
        )
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError:  # torch's message lists every tensor: say what it means in one line
        raise InputError(
            path, f"its weights do not fit the model its config describes: {cfg}"
        ) from None
    return model.to(device).eval(), cfg
