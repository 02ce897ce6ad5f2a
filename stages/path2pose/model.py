"""Path2Pose: the generator (initial poses + guiding head path -> poses) and its 3D-CNN critic.

Architecture facts from shared/spec/path2pose.md (Chen et al. 2023 and their public code);
the code is ours. At the paper's sizes (the defaults of `Path2PoseConfig`) the generator has
1,998,290 parameters and the discriminator 1,709,953, as in the public implementation.

Layout: every per-(frame, keypoint) tensor is kept as (batch, frames, keypoints, channels), so
that the per-keypoint Linear and BatchNorm layers are single matmuls / channel reductions over
a flattened (rows, channels) view and the temporal convolutions run on a channels-last view
(a permute, no copy). Speed-ups that keep the spec's math exactly:
- the decoder's first Linear(302 -> 256) acts on [encoder output (200), c_pose (100)] repeated
  for each of the 22 keypoints joined with that keypoint's last initial coordinates (2); it is
  evaluated as (per-frame part) + (per-keypoint part), broadcast-added, instead of on the
  repeated 302-wide tensor (22x fewer multiply-adds for the largest layer, same parameters);
- query, key and value projections are one fused Linear (same parameter count as three);
- attention itself is torch's fused scaled_dot_product_attention.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

from stages.common.skeleton import GRID_INDEX, HEAD, N_KEYPOINTS, PAIRS

#: The decoder of the generator: the paper's AttnCnNet ("attn"), or one of its two variants
#: (paper Table 2): "gcn" (STGCN: a graph convolution over the skeleton instead of the spatial
#: attention) and "lstm" (an LSTM over time per keypoint instead of the whole AttnCnNet).
Decoder = Literal["attn", "gcn", "lstm"]


@dataclass(frozen=True)
class Path2PoseConfig:
    """Sizes of both networks; defaults are the paper's / public code's."""

    n_init: int = 5  # K initial poses
    n_synth: int = 35  # N synthesized poses per piece
    n_keypoints: int = N_KEYPOINTS
    # 1. pose encoder (Linear, LSTM, LSTM -> c_pose)
    pose_hidden: int = 100
    pose_out: int = 100
    # 2. noise: 2 Gaussian values per synthesized frame, times 0.1
    noise_dim: int = 2
    noise_scale: float = 0.1
    # 3. ResNet "Mix" block
    mix_hidden: int = 256
    mix_out: int = 100
    # 4. path encoder: post-norm transformer over time
    enc_d_model: int = 200
    enc_d_k: int = 64
    enc_d_v: int = 64
    enc_d_inner: int = 512
    enc_heads: int = 8
    enc_layers: int = 2
    enc_dropout: float = 0.1
    # 6. AttnCnNet decoder: embedding width, then one block per output width
    dec_embed: int = 256
    dec_widths: tuple[int, ...] = (64, 32)
    dec_d_model: int = 100
    dec_d_k: int = 64
    dec_d_v: int = 64
    dec_d_inner: int = 128
    dec_heads: int = 4
    dec_t_hidden: int = 64
    dec_t_kernel: int = 5
    dec_dropout: float = 0.0
    # Dropout on the attention probabilities: the path encoder's 0.1; the decoder's follows
    # dec_dropout (the spec gives the decoder no dropout; the public code's attention class
    # hard-wires 0.1 there). Zero lets the decoder use torch's fused CPU attention kernel,
    # which has no dropout, for its 35 x 22 x batch tiny attention problems.
    # 7. output head per keypoint
    head_hidden: int = 64
    # Discriminator: widths of its five hidden Conv3d layers.
    disc_channels: tuple[int, int, int, int, int] = (128, 256, 256, 256, 512)
    decoder: Decoder = "attn"  # the paper's AttnCnNet; "gcn" / "lstm": the Table 2 variants
    # The paper feeds windows in one global scale (larvae of every size at once). With
    # body_units the generator works in units of the larva's own body length: it divides its
    # inputs by the body length of the initial poses (or by the `unit` it is given: a long
    # sequence passes its first piece's, for every piece) and multiplies its output back. The
    # right body length is then the same constant, 1, in every training window, and a
    # recursion is pulled back to the animal's length instead of drifting.
    body_units: bool = False
    # With body_frame the generator also works in the larva's own heading: it turns its inputs
    # so that the initial poses' mean tail -> head axis points along +x and turns its output
    # back. The windows (and the quarter turns of the training data) then all look alike to
    # it, so it need not learn each heading anew from a few hundred windows; its output is
    # exactly rotation-equivariant (without it, the same drawn line walked to the right or
    # down the screen gave bodies that grew or shrank in opposite ways).
    body_frame: bool = False
    # With path_anchor the generator's output head gives each frame's keypoints relative to
    # that frame's guide point, the place the path gives the head (a residual connection from
    # the path input to the output): the path is an input, and the network then learns the
    # body about it instead of rebuilding the guide's coordinates through its ten layers
    # (without it, at demo length the heads stayed well off the very path they were given).
    path_anchor: bool = False

    def __post_init__(self):
        for name in ("n_init", "n_synth", "pose_hidden", "pose_out", "mix_hidden", "mix_out",
                     "enc_d_model", "enc_d_k", "enc_d_v", "enc_d_inner", "enc_heads",
                     "enc_layers", "dec_embed", "dec_d_model", "dec_d_k", "dec_d_v",
                     "dec_d_inner", "dec_heads", "dec_t_hidden", "head_hidden"):  # fmt: skip
            if getattr(self, name) < 1:
                raise ValueError(f"Path2PoseConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.dec_t_kernel < 1 or self.dec_t_kernel % 2 == 0:
            raise ValueError(f"Path2PoseConfig.dec_t_kernel must be odd, got {self.dec_t_kernel}")
        if not self.dec_widths or min(self.dec_widths) < 1:
            raise ValueError(f"Path2PoseConfig.dec_widths must be positive, got {self.dec_widths}")
        if len(self.disc_channels) != 5 or min(self.disc_channels) < 1:
            raise ValueError(
                f"Path2PoseConfig.disc_channels must be 5 positive widths, got {self.disc_channels}"
            )
        if self.decoder not in ("attn", "gcn", "lstm"):
            raise ValueError(
                f"Path2PoseConfig.decoder must be attn, gcn or lstm, got {self.decoder!r}"
            )
        if self.n_init + self.n_synth != 40:
            # The discriminator's kernel/stride stack reduces exactly 40 frames to one score.
            raise ValueError(
                f"Path2PoseConfig: n_init + n_synth must be 40 (the discriminator's window), got "
                f"{self.n_init} + {self.n_synth}"
            )

    @property
    def n_frames(self) -> int:
        return self.n_init + self.n_synth


def sinusoid_table(length: int, d_model: int) -> torch.Tensor:
    """The transformer's sinusoidal positional encoding, (length, d_model)."""
    position = torch.arange(length, dtype=torch.float32)[:, None]
    rate = torch.exp(torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(1e4) / d_model))
    table = torch.zeros(length, d_model)
    table[:, 0::2] = torch.sin(position * rate)
    table[:, 1::2] = torch.cos(position * rate[: d_model // 2])
    return table


def batch_norm_rows(norm: nn.BatchNorm1d, x: torch.Tensor) -> torch.Tensor:
    """BatchNorm over every leading axis of x (..., C): the same statistics as BatchNorm1d on
    (batch, C, time) or BatchNorm2d on (batch, C, time, keypoint), without the transposes."""
    return norm(x.reshape(-1, x.shape[-1])).view(x.shape)


class EncoderLayer(nn.Module):
    """Post-norm transformer layer with explicit per-head widths d_k / d_v.

    nn.TransformerEncoderLayer ties the head width to d_model / heads (200 / 8 = 25), but the
    paper's layers project to 8 x 64 (and 4 x 64 from d_model 100), so the projections are ours
    and the attention is torch's scaled_dot_product_attention.
    """

    def __init__(self, d_model, d_k, d_v, d_inner, heads, dropout, attn_dropout):
        super().__init__()
        self.heads, self.d_k, self.d_v = heads, d_k, d_v
        self.qkv = nn.Linear(d_model, heads * (2 * d_k + d_v))
        self.proj = nn.Linear(heads * d_v, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.ff1 = nn.Linear(d_model, d_inner)
        self.ff2 = nn.Linear(d_inner, d_model)
        self.norm2 = nn.LayerNorm(d_model)
        # p = 0 skips the module: nn.Dropout(0) would still cost a pass over the tensor.
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.attn_dropout = attn_dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (sequences, length, d_model)
        n, length, _ = x.shape
        h, dk, dv = self.heads, self.d_k, self.d_v
        # One fused parameter, three matmuls: the backward then needs no scatter of the three
        # gradients into one (rows, 3 x h x d) buffer, a full pass over the largest tensor.
        weights = self.qkv.weight.split([h * dk, h * dk, h * dv])
        biases = self.qkv.bias.split([h * dk, h * dk, h * dv])
        q, k, v = (
            F.linear(x, w, bias).view(n, length, h, -1).transpose(1, 2)
            for w, bias in zip(weights, biases, strict=True)
        )
        p = self.attn_dropout if self.training else 0.0
        att = F.scaled_dot_product_attention(q, k, v, dropout_p=p)
        att = att.transpose(1, 2).reshape(n, length, h * dv)
        x = self.norm1(x + self.dropout(self.proj(att)))
        return self.norm2(x + self.dropout(self.ff2(F.relu(self.ff1(x)))))


class Encoder(nn.Module):
    """Linear embedding + sinusoidal positions + `layers` post-norm transformer layers."""

    def __init__(self, length, d_in, d_model, d_k, d_v, d_inner, heads, layers, dropout,
                 attn_dropout):  # fmt: skip
        super().__init__()
        self.embed = nn.Linear(d_in, d_model)
        self.layers = nn.ModuleList(
            EncoderLayer(d_model, d_k, d_v, d_inner, heads, dropout, attn_dropout)
            for _ in range(layers)
        )
        self.register_buffer("positions", sinusoid_table(length, d_model), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (sequences, length, d_in)
        x = self.embed(x) + self.positions
        for layer in self.layers:
            x = layer(x)
        return x


class PoseEncoder(nn.Module):
    """Initial poses (B, K, 44) -> c_pose (B, pose_out)."""

    def __init__(self, cfg: Path2PoseConfig):
        super().__init__()
        d_pose, hidden = 2 * cfg.n_keypoints, cfg.pose_hidden
        self.embed = nn.Linear(d_pose, hidden)
        self.norm1 = nn.BatchNorm1d(hidden)
        self.lstm1 = nn.LSTM(hidden, hidden, batch_first=True)
        self.norm2 = nn.BatchNorm1d(hidden)
        self.lstm2 = nn.LSTM(hidden, hidden, batch_first=True)
        self.norm3 = nn.BatchNorm1d(hidden)
        self.out = nn.Linear(hidden, cfg.pose_out)

    def forward(self, init: torch.Tensor) -> torch.Tensor:
        x = F.leaky_relu(batch_norm_rows(self.norm1, self.embed(init)))
        x, state = self.lstm1(x)
        x, _ = self.lstm2(batch_norm_rows(self.norm2, x), state)  # started from lstm1's (h, c)
        return self.out(batch_norm_rows(self.norm3, x)[:, -1])


class Mix(nn.Module):
    """ResNet block on [path, c_pose, noise] per frame."""

    def __init__(self, d_in: int, hidden: int, d_out: int):
        super().__init__()
        self.fc1 = nn.Linear(d_in, hidden)
        self.norm1 = nn.BatchNorm1d(hidden)
        self.fc2 = nn.Linear(hidden, d_out)
        self.shortcut = nn.Linear(d_in, d_out) if d_in != d_out else nn.Identity()
        self.norm2 = nn.BatchNorm1d(d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.fc2(F.leaky_relu(batch_norm_rows(self.norm1, self.fc1(x))))
        return F.leaky_relu(batch_norm_rows(self.norm2, self.shortcut(x) + h))


class TemporalConv(nn.Conv2d):
    """Conv2d with a (kernel, 1) kernel over time and reflect padding, on (B, T, V, C) input.

    The reflect padding is one gather along time in the (B, T, V, C) layout; its result,
    permuted to (B, C, T, V), is a channels-last tensor that oneDNN convolves without a layout
    copy, and the output permutes back the same way (F.pad would make two copies instead).
    """

    def __init__(self, d_in: int, d_out: int, kernel: int):
        super().__init__(d_in, d_out, (kernel, 1))
        self.pad = (kernel - 1) // 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        t, pad = x.shape[1], self.pad
        inner = torch.arange(t, device=x.device)
        reflect = torch.cat([inner[1 : pad + 1].flip(0), inner, inner[t - pad - 1 : t - 1].flip(0)])
        padded = x.index_select(1, reflect).permute(0, 3, 1, 2)
        return super().forward(padded).permute(0, 2, 3, 1)


def skeleton_adjacency(n_keypoints: int) -> torch.Tensor:
    """D^-1/2 (A + I) D^-1/2 of the larva's keypoint graph: each contour point joined to its two
    contour neighbours (a ring, tail -> one side -> head -> other side -> tail) and to the point
    across the body (i, 22 - i). The symmetric normalization of Kipf & Welling's GCN, as STGCN."""
    a = torch.eye(n_keypoints)
    ring = torch.arange(n_keypoints)
    a[ring, (ring + 1) % n_keypoints] = a[(ring + 1) % n_keypoints, ring] = 1
    if n_keypoints == N_KEYPOINTS:
        pairs = torch.as_tensor(PAIRS)
        a[pairs[:, 0], pairs[:, 1]] = a[pairs[:, 1], pairs[:, 0]] = 1
    d = a.sum(1).rsqrt()
    return d[:, None] * a * d[None, :]


class GraphConv(nn.Module):
    """The GCN variant's spatial layer: X' = LeakyReLU(A_hat X W + b) over the keypoints of each
    frame, (rows, V, d_in) -> (rows, V, d_out); STGCN's spatial graph convolution, one partition."""

    def __init__(self, n_keypoints: int, d_in: int, d_out: int):
        super().__init__()
        self.linear = nn.Linear(d_in, d_out)
        self.register_buffer("adjacency", skeleton_adjacency(n_keypoints), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(torch.matmul(self.adjacency, self.linear(x)))


class LSTMDecoder(nn.Module):
    """The LSTM variant's decoder: for each keypoint (weights shared), LSTMs over the 35 frames,
    one per width of dec_widths, each followed by BatchNorm and LeakyReLU; (B, T, V, C) in and
    (B, T, V, dec_widths[-1]) out, like the AttnCnNet blocks it replaces."""

    def __init__(self, cfg: Path2PoseConfig):
        super().__init__()
        widths = (cfg.dec_embed, *cfg.dec_widths)
        self.lstms = nn.ModuleList(nn.LSTM(a, b, batch_first=True)
                                   for a, b in itertools.pairwise(widths))  # fmt: skip
        self.norms = nn.ModuleList(nn.BatchNorm1d(b) for b in cfg.dec_widths)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, v, _ = x.shape
        h = x.permute(0, 2, 1, 3).reshape(b * v, t, -1)  # one sequence per keypoint
        for lstm, norm in zip(self.lstms, self.norms, strict=True):
            h = F.leaky_relu(batch_norm_rows(norm, lstm(h)[0]))
        return h.view(b, v, t, -1).permute(0, 2, 1, 3)


class AttnCnBlock(nn.Module):
    """STGCN-style block with the spatial graph conv replaced by self-attention over keypoints
    (cfg.decoder "attn"; with "gcn" the spatial layer is STGCN's graph convolution again)."""

    def __init__(self, cfg: Path2PoseConfig, d_in: int, d_out: int):
        super().__init__()
        if cfg.decoder == "gcn":
            self.spatial = GraphConv(cfg.n_keypoints, d_in, cfg.dec_d_model)
        else:
            self.spatial = Encoder(cfg.n_keypoints, d_in, cfg.dec_d_model, cfg.dec_d_k,
                                   cfg.dec_d_v, cfg.dec_d_inner, cfg.dec_heads, 1,
                                   cfg.dec_dropout, cfg.dec_dropout)  # fmt: skip
        self.temporal1 = TemporalConv(cfg.dec_d_model, cfg.dec_t_hidden, cfg.dec_t_kernel)
        self.norm1 = nn.BatchNorm1d(cfg.dec_t_hidden)
        self.temporal2 = TemporalConv(cfg.dec_t_hidden, cfg.dec_t_hidden, cfg.dec_t_kernel)
        self.norm2 = nn.BatchNorm1d(cfg.dec_t_hidden)
        self.dense = nn.Linear(cfg.dec_t_hidden, d_out)  # the 1x1 conv
        self.residual = nn.Linear(d_in, d_out) if d_in != d_out else nn.Identity()
        self.norm3 = nn.BatchNorm1d(d_out)
        self.dropout = nn.Dropout(cfg.dec_dropout) if cfg.dec_dropout > 0 else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, V, d_in)
        b, t, v, c = x.shape
        h = self.spatial(x.reshape(b * t, v, c)).view(b, t, v, -1)
        h = F.leaky_relu(batch_norm_rows(self.norm1, self.temporal1(h)))
        h = F.leaky_relu(batch_norm_rows(self.norm2, self.temporal2(h)))
        h = self.dense(h) + self.residual(x)
        return self.dropout(F.leaky_relu(batch_norm_rows(self.norm3, h)))


class Generator(nn.Module):
    """G(path (B, 35, 2), init (B, 5, 22, 2)) -> poses (B, 35, 22, 2) in the window's frame."""

    def __init__(self, cfg: Path2PoseConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or Path2PoseConfig()
        self.pose_encoder = PoseEncoder(cfg)
        self.mix = Mix(2 + cfg.pose_out + cfg.noise_dim, cfg.mix_hidden, cfg.mix_out)
        self.path_encoder = Encoder(cfg.n_synth, cfg.mix_out, cfg.enc_d_model, cfg.enc_d_k,
                                    cfg.enc_d_v, cfg.enc_d_inner, cfg.enc_heads, cfg.enc_layers,
                                    cfg.enc_dropout, cfg.enc_dropout)  # fmt: skip
        # Skip connection + decoder embedding: Linear over [encoder out, c_pose, last pose xy].
        self.embed = nn.Linear(cfg.enc_d_model + cfg.pose_out + 2, cfg.dec_embed)
        self.embed_norm = nn.BatchNorm1d(cfg.dec_embed)
        widths = (cfg.dec_embed, *cfg.dec_widths)
        if cfg.decoder == "lstm":
            self.blocks = nn.ModuleList([LSTMDecoder(cfg)])
        else:
            pairs = itertools.pairwise(widths)
            self.blocks = nn.ModuleList(AttnCnBlock(cfg, a, b) for a, b in pairs)
        self.head = nn.Sequential(
            nn.Linear(widths[-1], cfg.head_hidden), nn.Tanh(), nn.Linear(cfg.head_hidden, 2)
        )

    def forward(
        self, path: torch.Tensor, init: torch.Tensor, unit: torch.Tensor | None = None
    ) -> torch.Tensor:
        cfg = self.cfg
        check_shape("path", path, (cfg.n_synth, 2))
        check_shape("init", init, (cfg.n_init, cfg.n_keypoints, 2))
        return in_body_frame(self._forward, cfg, path, init, unit)

    def _forward(self, path: torch.Tensor, init: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        b, t = path.shape[:2]
        c_pose = self.pose_encoder(init.reshape(b, cfg.n_init, -1))  # (B, 100)
        noise = torch.randn(b, t, cfg.noise_dim, device=path.device, dtype=path.dtype)
        mixed = torch.cat([path, c_pose[:, None].expand(b, t, -1), noise * cfg.noise_scale], -1)
        encoded = self.path_encoder(self.mix(mixed))  # (B, T, 200)
        # The 302-feature Linear split by input block: per frame + per keypoint, broadcast.
        w_enc, w_pose, w_xy = self.embed.weight.split([cfg.enc_d_model, cfg.pose_out, 2], dim=1)
        per_frame = F.linear(encoded, w_enc, self.embed.bias) + F.linear(c_pose, w_pose)[:, None]
        per_keypoint = F.linear(init[:, -1], w_xy)  # (B, V, 256)
        x = per_frame[:, :, None, :] + per_keypoint[:, None, :, :]  # (B, T, V, 256)
        x = F.leaky_relu(batch_norm_rows(self.embed_norm, x))
        for block in self.blocks:
            x = block(x)
        out = self.head(x)
        return out + path[:, :, None, :] if cfg.path_anchor else out


class Discriminator(nn.Module):
    """D(poses (B, 40, 22, 2), path (B, 40, 2)) -> one LSGAN score per sequence (B,)."""

    def __init__(self, cfg: Path2PoseConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or Path2PoseConfig()
        c1, c2, c3, c4, c5 = cfg.disc_channels
        # Input (B, 4, 40 frames, 11 columns, 2 rows); the kernels reduce it to (1, 1, 1).
        layers = [
            nn.Conv3d(4, c1, 2), nn.LeakyReLU(),
            nn.Conv3d(c1, c2, (3, 2, 1), stride=2), nn.LeakyReLU(),
            nn.Conv3d(c2, c3, (3, 3, 1), stride=2), nn.LeakyReLU(),
            nn.Conv3d(c3, c4, (3, 2, 1), stride=2), nn.LeakyReLU(),
            nn.Conv3d(c4, c5, (4, 1, 1)), nn.Tanh(),
            nn.Conv3d(c5, 1, 1),
        ]  # fmt: skip
        self.net = nn.Sequential(
            *(spectral_norm(m) if isinstance(m, nn.Conv3d) else m for m in layers)
        )
        # (column, row) -> keypoint: transposed GRID_INDEX, so the grid axes are (11, 2).
        self.register_buffer("grid", torch.as_tensor(GRID_INDEX.T.copy()), persistent=False)

    def forward(self, poses: torch.Tensor, path: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        check_shape("poses", poses, (cfg.n_frames, cfg.n_keypoints, 2))
        check_shape("path", path, (cfg.n_frames, 2))
        # The window in the generator's frame (BodyFrame of its initial poses, the real ones
        # in real and synthesized windows alike): in body units a body of the wrong length for
        # its initial poses is visible, where in one global scale it passes for another larva
        # (the data's larvae differ by 25 %, and the generator's bodies came out too long). Without
        # body_units and body_frame the window is as given (the paper).
        frame = BodyFrame(cfg, poses[:, : cfg.n_init])
        poses, path = frame.put(poses), frame.put(path)
        grid = poses[:, :, self.grid]  # (B, 40, 11, 2, xy)
        x = torch.cat([grid, path[:, :, None, None, :].expand_as(grid)], dim=-1)
        # (B, 4, 40, 11, 2) in the default layout: oneDNN's channels-last 3D kernels were
        # slower here, forward and backward.
        x = x.permute(0, 4, 1, 2, 3).contiguous()
        # The first conv merges the grid's 2 rows into 1 and every later kernel is 1 wide on
        # that axis, so the later Conv3d layers are evaluated as the identical Conv2d over
        # (time, column), same weights viewed 4-D: 1.6x faster than oneDNN's Conv3d here.
        x = self.net[0](x).squeeze(-1)
        for layer in self.net[1:]:
            x = conv3d_as_2d(layer, x) if isinstance(layer, nn.Conv3d) else layer(x)
        return x.reshape(-1)


def conv3d_as_2d(conv: nn.Conv3d, x: torch.Tensor) -> torch.Tensor:
    """conv(x[..., None])[..., 0] for a Conv3d with kernel 1 and padding 0 on its last axis, as
    a Conv2d on the 4-D x (a size-1 axis stays size 1 at any stride; the spectral norm still
    applies, through conv.weight)."""
    weight = conv.weight.squeeze(-1)
    return F.conv2d(x, weight, conv.bias, conv.stride[:2], conv.padding[:2], conv.dilation[:2])


def body_lengths(poses: torch.Tensor) -> torch.Tensor:
    """Body length (...) of poses (..., 22, 2): stages.common.skeleton.body_length, in torch."""
    pairs = torch.as_tensor(PAIRS, device=poses.device)
    mids = 0.5 * (poses[..., pairs[:, 0], :] + poses[..., pairs[:, 1], :])
    nodes = torch.cat([poses[..., :1, :], mids, poses[..., HEAD : HEAD + 1, :]], dim=-2)
    return nodes.diff(dim=-2).norm(dim=-1).sum(-1)


def length_unit(init: torch.Tensor, unit: torch.Tensor | None = None) -> torch.Tensor:
    """(B, 1, 1, 1): the unit of body_units, `unit` (B,) or the initial poses' mean body
    length; kept away from 0 so a degenerate (collapsed) pose cannot divide by zero."""
    if unit is None:
        unit = body_lengths(init).mean(dim=1)
    return unit.to(init.dtype).clamp_min(1e-6).view(-1, 1, 1, 1)


def heading_turn(init: torch.Tensor) -> torch.Tensor:
    """(B, 2, 2): M such that x @ M turns row vectors x (..., 2) by minus the heading of the
    initial poses (B, K, 22, 2), their mean tail -> head vector (so that heading -> +x)."""
    axis = (init[:, :, HEAD] - init[:, :, 0]).mean(dim=1)
    c, s = (axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)).unbind(-1)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


class BodyFrame:
    """The generator's frame for one batch of windows: body units (cfg.body_units: lengths
    over the unit, length_unit) and / or the body's heading (cfg.body_frame: turned by
    heading_turn), both taken from the initial poses. Both maps fix the origin (the first
    initial head), so a window's translation is untouched; with neither flag both are the
    identity. `put` maps coordinates (B, ..., 2) into the frame, `back` out of it."""

    def __init__(self, cfg: Path2PoseConfig, init: torch.Tensor, unit: torch.Tensor | None = None):
        self.scale = length_unit(init, unit).view(-1) if cfg.body_units else None
        self.turn = heading_turn(init) if cfg.body_frame else None

    def put(self, x: torch.Tensor) -> torch.Tensor:
        lead = (-1,) + (1,) * (x.ndim - 1)
        if self.scale is not None:
            x = x / self.scale.view(lead)
        return x if self.turn is None else x @ self.turn.view(*lead[:-2], 2, 2)

    def back(self, x: torch.Tensor) -> torch.Tensor:
        lead = (-1,) + (1,) * (x.ndim - 1)
        if self.turn is not None:
            x = x @ self.turn.transpose(1, 2).view(*lead[:-2], 2, 2)
        return x if self.scale is None else x * self.scale.view(lead)


def in_body_frame(
    forward: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    cfg: Path2PoseConfig,
    path: torch.Tensor,
    init: torch.Tensor,
    unit: torch.Tensor | None = None,
) -> torch.Tensor:
    """forward(path, init) evaluated in the windows' BodyFrame, its output mapped back."""
    frame = BodyFrame(cfg, init, unit)
    return frame.back(forward(frame.put(path), frame.put(init)))


def check_shape(name: str, x: torch.Tensor, tail: tuple[int, ...]) -> None:
    """Raise ValueError naming the tensor and both shapes unless x is (B, *tail)."""
    if x.ndim != len(tail) + 1 or tuple(x.shape[1:]) != tail:
        expected = ", ".join(("B", *map(str, tail)))
        raise ValueError(f"{name} must have shape ({expected}), got {tuple(x.shape)}")


def head_path(poses: torch.Tensor) -> torch.Tensor:
    """The head keypoint over time: (..., T, 22, 2) -> (..., T, 2)."""
    return poses[..., HEAD, :]


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
