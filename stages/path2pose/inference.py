"""A fast inference path for a trained Path2Pose generator: the same function as G.eval().

`InferenceGenerator(G)` computes exactly what `G.eval()(path, init)` computes (equal up to
float rounding, ~1e-6; the same noise for the same torch seed), with the evaluation-time
algebra done once, when it is built, instead of on every call:
- every eval-mode BatchNorm is an affine map of its channels, folded into the weights of the
  adjacent Linear / Conv / LSTM input (exact in real arithmetic);
- Linear layers that read the same tensor are one matmul (the Mix block's first layer and its
  shortcut; a decoder block's spatial embedding and its residual projection);
- query, key and value are one matmul; positional encodings are added as a precomputed table;
- a decoder block's attention over the 22 keypoints is folded through its projections (see
  FoldedAttentionLayer): no per-head query, key or value tensors, no head transposes;
- each (5, 1) temporal convolution is 5 accumulated matmuls over time-shifted slices of its
  input (ShiftedTemporalConv), faster than oneDNN's convolution.

`dtype=torch.bfloat16` runs the matmuls in bfloat16 (AMX on recent Xeons): faster, but no
longer the fp32 function (errors ~1e-2 of the pose scale); an explicit choice, never a default.
The parameters of G are copied, so later changes to G do not reach a built InferenceGenerator.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from stages.path2pose.model import (
    AttnCnBlock,
    Encoder,
    EncoderLayer,
    Generator,
    check_shape,
    in_body_frame,
)


def bn_affine(norm: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Eval-mode BatchNorm as y = x * scale + shift, from its running statistics."""
    scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
    return scale, norm.bias - norm.running_mean * scale


def linear(weight: torch.Tensor, bias: torch.Tensor | None, dtype: torch.dtype) -> nn.Linear:
    """An nn.Linear holding (a copy of) the given weight and bias, in dtype."""
    # skip_init: no random initialization (it would advance the global RNG for nothing).
    layer = nn.utils.skip_init(nn.Linear, weight.shape[1], weight.shape[0], bias=bias is not None,
                               device=weight.device, dtype=dtype)  # fmt: skip
    layer.weight.data.copy_(weight)
    if bias is not None:
        layer.bias.data.copy_(bias)
    return layer.requires_grad_(False)


def dense_weight(module: nn.Module, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(W, b) of a Linear, or of the identity (on like's device) when it is nn.Identity."""
    if isinstance(module, nn.Linear):
        return module.weight, module.bias
    width = like.shape[0]
    return torch.eye(width, device=like.device), like.new_zeros(width)


class EvalLayer(nn.Module):
    """An EncoderLayer in eval mode, no dropout: norm1(x + attend(x)), then the feed-forward
    part; each subclass defines `attend` (x -> the projected attention, as x's shape)."""

    def __init__(self, layer: EncoderLayer, dtype: torch.dtype):
        super().__init__()
        self.ff1 = linear(layer.ff1.weight, layer.ff1.bias, dtype)
        self.ff2 = linear(layer.ff2.weight, layer.ff2.bias, dtype)
        self.norm1 = copy.deepcopy(layer.norm1).to(dtype)
        self.norm2 = copy.deepcopy(layer.norm2).to(dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (sequences, length, d_model)
        x = self.norm1(x + self.attend(x))
        return self.norm2(x + self.ff2(F.relu(self.ff1(x))))


class FastEncoderLayer(EvalLayer):
    """EncoderLayer in eval mode: one qkv matmul."""

    def __init__(self, layer: EncoderLayer, dtype: torch.dtype):
        super().__init__(layer, dtype)
        self.heads, self.d_k, self.d_v = layer.heads, layer.d_k, layer.d_v
        self.qkv = linear(layer.qkv.weight, layer.qkv.bias, dtype)
        self.proj = linear(layer.proj.weight, layer.proj.bias, dtype)

    def attend(self, x: torch.Tensor) -> torch.Tensor:
        n, length, _ = x.shape
        h, dk, dv = self.heads, self.d_k, self.d_v
        q, k, v = self.qkv(x).split([h * dk, h * dk, h * dv], dim=-1)
        q, k, v = (a.view(n, length, h, -1).transpose(1, 2) for a in (q, k, v))
        att = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(n, length, h * dv)
        return self.proj(att)


class FoldedAttentionLayer(EvalLayer):
    """EncoderLayer in eval mode with its attention folded through the projections, for a
    narrow layer (d_model < d_k + d_v): a decoder block's, d_model 100, 4 heads of 64 + 64.

    Per head h, score_ij = (x_i Wq_h' + bq_h)(x_j Wk_h' + bk_h)' / sqrt(d_k)
                         = (x_i M_h + u_h) x_j'  +  terms that do not depend on j,
    with M_h = Wq_h' Wk_h / sqrt(d_k) and u_h = bq_h Wk_h / sqrt(d_k); the softmax over j drops
    the terms without j. The output sum_h softmax_h (x Wv_h' + bv_h) Wo_h' + bo is
    sum_h softmax_h x N_h + (bv Wo' + bo), with N_h = Wv_h' Wo_h' (the softmax rows sum to 1).
    So one matmul gives every head's query (x M_h + u_h) against the layer input itself; the
    keys and the values are x; one matmul maps the heads' mixes of x to the output. With the
    heads laid out along rows the two attention products are plain batched matmuls and
    nothing is transposed or copied, and there are fewer multiply-adds (97,600 instead of
    113,600 per keypoint and frame) while d_model < d_k + d_v.
    """

    def __init__(self, layer: EncoderLayer, dtype: torch.dtype):
        super().__init__(layer, dtype)
        heads, dk, dv = layer.heads, layer.d_k, layer.d_v
        self.heads = heads
        # Products in float64: the folded weights as exact as fp32 can hold them.
        w_q, w_k, w_v = layer.qkv.weight.double().split([heads * dk, heads * dk, heads * dv])
        b_q, _, b_v = layer.qkv.bias.double().split([heads * dk, heads * dk, heads * dv])
        w_o = layer.proj.weight.double()
        scale = dk**-0.5
        q_, k_ = (w.view(heads, dk, -1) for w in (w_q, w_k))  # (heads, d_k, d_model)
        v_, o_ = w_v.view(heads, dv, -1), w_o.view(-1, heads, dv).transpose(0, 1)
        queries = torch.cat(list(q_.transpose(1, 2) @ k_ * scale), dim=1)  # (d_model, H d_model)
        query_bias = torch.einsum("hkd,hk->hd", k_, b_q.view(heads, dk)).flatten() * scale
        out = torch.cat(list(v_.transpose(1, 2) @ o_.transpose(1, 2)), dim=0)  # (H d_model, d)
        self.query = linear(queries.T.float(), query_bias.float(), dtype)
        self.out = linear(out.T.float(), (layer.proj.bias.double() + w_o @ b_v).float(), dtype)

    def attend(self, x: torch.Tensor) -> torch.Tensor:
        n, length, d = x.shape
        heads = self.heads
        queries = self.query(x).view(n, length * heads, d)  # rows (token, head)
        scores = torch.bmm(queries, x.transpose(1, 2))  # (n, length x heads, length)
        mixed = torch.bmm(scores.softmax(-1), x).view(n, length, heads * d)
        return self.out(mixed)


class FastEncoder(nn.Module):
    """Encoder: embedding with the positional table as a per-position bias, then the layers."""

    def __init__(self, encoder: Encoder, dtype: torch.dtype):
        super().__init__()
        self.embed = linear(encoder.embed.weight, None, dtype)
        self.register_buffer("bias", (encoder.embed.bias + encoder.positions).to(dtype))
        self.layers = nn.ModuleList(FastEncoderLayer(layer, dtype) for layer in encoder.layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.embed(x) + self.bias
        for layer in self.layers:
            x = layer(x)
        return x


class ShiftedTemporalConv(nn.Module):
    """A TemporalConv (reflect padding, kernel (k, 1)) with a following eval BatchNorm folded
    in, evaluated as k accumulated matmuls of its time-shifted (B, T, V, C) input: with time
    outside the keypoints, each shift is a slice of the padded input, which a batched matmul
    reads in place. Nothing is copied but the padding (an unfold into k shifted copies and one
    matmul, the earlier form: 10% slower at batch 1, 2.3 times slower at batch 64; oneDNN's
    convolution was slower than that unfold at batch 1)."""

    def __init__(self, conv: nn.Conv2d, norm: nn.BatchNorm1d, dtype: torch.dtype):
        super().__init__()
        scale, shift = bn_affine(norm)
        # (out, C, k, 1) -> (k, C, out): one (C, out) matrix per shift.
        weight = (conv.weight[..., 0] * scale[:, None, None]).permute(2, 1, 0)
        self.register_buffer("weight", weight.contiguous().to(dtype))
        self.register_buffer("bias", (conv.bias * scale + shift).to(dtype))
        self.pad = conv.pad

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, v, c = x.shape
        pad, kernel, out_channels = self.pad, self.weight.shape[0], self.weight.shape[2]
        padded = torch.cat([x[:, 1 : pad + 1].flip(1), x, x[:, t - pad - 1 : t - 1].flip(1)], 1)
        rows = padded.view(b, -1, c)  # (B, (T + 2 pad) x V, C): shift i is rows i V ...
        weights = self.weight[:, None].expand(kernel, b, c, out_channels)
        # In place (10 % faster), but not under autocast (a trainer's validation), which casts
        # no in-place op.
        in_place = not torch.is_autocast_enabled(x.device.type)
        out = torch.baddbmm(self.bias, rows[:, : t * v], weights[0])
        for i in range(1, kernel):
            shifted, weight = rows[:, i * v : (i + t) * v], weights[i]
            out = out.baddbmm_(shifted, weight) if in_place else out.baddbmm(shifted, weight)
        return out.view(b, t, v, out_channels)


class FastBlock(nn.Module):
    """AttnCnBlock in eval mode with its three BatchNorms folded and two input matmuls fused."""

    def __init__(self, block: AttnCnBlock, dtype: torch.dtype):
        super().__init__()
        spatial = block.spatial
        self.d_model = spatial.embed.out_features
        scale, shift = bn_affine(block.norm3)
        w_res, b_res = dense_weight(block.residual, block.dense.bias)
        # [spatial embedding ; residual] read the same input: one matmul.
        residual_bias = (b_res + block.dense.bias) * scale + shift
        self.inputs = linear(
            torch.cat([spatial.embed.weight, w_res * scale[:, None]]),
            torch.cat([residual_bias.new_zeros(self.d_model), residual_bias]),
            dtype,
        )
        self.register_buffer("positions", (spatial.embed.bias + spatial.positions).to(dtype))
        self.attention = nn.ModuleList(
            FoldedAttentionLayer(layer, dtype) for layer in spatial.layers
        )
        self.temporal1 = ShiftedTemporalConv(block.temporal1, block.norm1, dtype)
        self.temporal2 = ShiftedTemporalConv(block.temporal2, block.norm2, dtype)
        self.dense = linear(block.dense.weight * scale[:, None], None, dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, V, d_in)
        b, t, v, _ = x.shape
        h, residual = self.inputs(x).split([self.d_model, self.dense.out_features], dim=-1)
        h = (h + self.positions).reshape(b * t, v, -1)
        for layer in self.attention:
            h = layer(h)
        h = F.leaky_relu(self.temporal1(h.view(b, t, v, -1)))
        h = F.leaky_relu(self.temporal2(h))
        return F.leaky_relu(self.dense(h) + residual)


class InferenceGenerator(nn.Module):
    """G.eval() as a fixed function, built once from a (trained) Generator; see the module doc."""

    def __init__(self, G: Generator, dtype: torch.dtype = torch.float32):
        super().__init__()
        if G.cfg.decoder != "attn":
            raise ValueError(
                f"InferenceGenerator folds the AttnCnNet decoder, not {G.cfg.decoder!r}"
            )
        self.cfg = cfg = G.cfg
        self.dtype = dtype
        with torch.no_grad():
            self._build(G, cfg, dtype)
        self.eval().requires_grad_(False)

    def _build(self, G: Generator, cfg, dtype: torch.dtype) -> None:
        pose = G.pose_encoder
        # 1. pose encoder: BN after the embedding, before lstm2's input and before `out`.
        scale, shift = bn_affine(pose.norm1)
        self.pose_embed = linear(pose.embed.weight * scale[:, None],
                                 pose.embed.bias * scale + shift, dtype)  # fmt: skip
        self.lstm1 = copy.deepcopy(pose.lstm1).to(dtype)
        self.lstm2 = copy.deepcopy(pose.lstm2).to(dtype)
        scale, shift = bn_affine(pose.norm2)
        w_ih = pose.lstm2.weight_ih_l0
        self.lstm2.weight_ih_l0.copy_(w_ih * scale)
        self.lstm2.bias_ih_l0.copy_(pose.lstm2.bias_ih_l0 + w_ih @ shift)
        self.lstm2.flatten_parameters()
        scale, shift = bn_affine(pose.norm3)
        self.pose_out = linear(pose.out.weight * scale, pose.out.bias + pose.out.weight @ shift,
                               dtype)  # fmt: skip
        # 3. Mix: fc1 (+ norm1) and the shortcut (+ norm2) read the same input: one matmul.
        mix = G.mix
        s1, t1 = bn_affine(mix.norm1)
        s2, t2 = bn_affine(mix.norm2)
        w_short, b_short = dense_weight(mix.shortcut, mix.fc2.bias)
        self.mix_hidden = mix.fc1.out_features
        self.mix_in = linear(
            torch.cat([mix.fc1.weight * s1[:, None], w_short * s2[:, None]]),
            torch.cat([mix.fc1.bias * s1 + t1, (b_short + mix.fc2.bias) * s2 + t2]),
            dtype,
        )
        self.mix_fc2 = linear(mix.fc2.weight * s2[:, None], None, dtype)
        # 4. path encoder.
        self.path_encoder = FastEncoder(G.path_encoder, dtype)
        # 5.-6. skip connection and decoder embedding (+ embed_norm), split by input block.
        scale, shift = bn_affine(G.embed_norm)
        weight = G.embed.weight * scale[:, None]
        w_enc, w_pose, w_xy = weight.split([cfg.enc_d_model, cfg.pose_out, 2], dim=1)
        self.embed_frame = linear(w_enc, G.embed.bias * scale + shift, dtype)
        self.embed_pose = linear(w_pose, None, dtype)
        self.embed_keypoint = linear(w_xy, None, dtype)
        self.blocks = nn.ModuleList(FastBlock(block, dtype) for block in G.blocks)
        # 7. output head.
        self.head = copy.deepcopy(G.head).to(dtype)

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
        # The same draw as Generator.forward, in the caller's dtype: the same noise per seed.
        noise = torch.randn(b, t, cfg.noise_dim, device=path.device, dtype=path.dtype)
        out_dtype, dtype = path.dtype, self.dtype
        path, init, noise = path.to(dtype), init.to(dtype), noise.to(dtype)
        x = F.leaky_relu(self.pose_embed(init.reshape(b, cfg.n_init, -1)))
        x, state = self.lstm1(x)
        x, _ = self.lstm2(x, state)
        c_pose = self.pose_out(x[:, -1])  # (B, 100)
        mixed = torch.cat([path, c_pose[:, None].expand(b, t, -1), noise * cfg.noise_scale], -1)
        hidden, skip = self.mix_in(mixed).split([self.mix_hidden, self.mix_fc2.out_features], -1)
        encoded = self.path_encoder(F.leaky_relu(skip + self.mix_fc2(F.leaky_relu(hidden))))
        per_frame = self.embed_frame(encoded) + self.embed_pose(c_pose)[:, None]  # (B, T, 256)
        per_keypoint = self.embed_keypoint(init[:, -1])  # (B, V, 256)
        x = F.leaky_relu(per_frame[:, :, None, :] + per_keypoint[:, None, :, :])
        for block in self.blocks:
            x = block(x)
        out = self.head(x)
        return (out + path[:, :, None, :] if cfg.path_anchor else out).to(out_dtype)


def inference_model(G: nn.Module, dtype: torch.dtype = torch.float32) -> nn.Module:
    """The fastest eval-mode function of a trained generator, built from a copy of it: an
    InferenceGenerator for Path2Pose with its AttnCnNet decoder; an eval-mode copy for the
    decoder variants and the baselines (small, and never on the latency path)."""
    if isinstance(G, Generator) and G.cfg.decoder == "attn":
        return InferenceGenerator(G, dtype)
    if dtype != torch.float32:
        raise ValueError("only Path2Pose with the AttnCnNet decoder has a bf16 inference path")
    return copy.deepcopy(G).eval().requires_grad_(False)
