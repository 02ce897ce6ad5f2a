"""`make bench` figures of dlpose's Path2Pose against the authors' public implementation
(github chenjj0702/Path2Pose, its `Gen_attn_cn` and `Disc_cnn_40`), both at the paper's sizes on
this machine's CPU (2 threads), measured alternately in this one process:

path2pose.step_vs_public: dlpose's G + D training step (Trainer.step, batch 256, its default
precision) over the public code's step (its backbone_lsgan loop: a D update, then a G update);
path2pose.piece_vs_public: one 35-frame piece at batch 1 (synthesize's default precision)
over the public generator's eval-mode forward. 0.33 = three times faster. The public times
themselves are recorded too (`path2pose.public_step_b256_s`, `path2pose.public_piece_ms`).

path2pose.step_floor_vs_public / piece_floor_vs_public: how low each ratio can go without
less arithmetic. dlpose's matmul and convolution FLOPs (torch's FlopCounterMode; elementwise
work not counted) at the rate of one large float32 matmul on this machine (2048 x 2048,
timed in the same turns), over the public code's measured time. A ratio near its floor
leaves nothing to gain from kernels or threading, only from computing less.

The public code is not vendored: whoever benches fetches it and names its folder (the clone,
or its code/path2pose) in P2P_PUBLIC. Without it, or with a folder that does not hold it,
this says so and records nothing.
"""

from __future__ import annotations

import importlib
import logging
import os
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import torch
import torch.nn as nn
from torch.utils.flop_counter import FlopCounterMode

from pipeline.device import keep_freed_memory, torch_threads
from stages.common.skeleton import HEAD
from stages.path2pose import synthesize
from stages.path2pose.inference import InferenceGenerator
from stages.path2pose.synthesize import DTYPES
from stages.path2pose.trainer import Params, Trainer

log = logging.getLogger("dlpose")

ENV = "P2P_PUBLIC"

#: The public code's modules the benchmark builds its networks from, under its code/path2pose.
PUBLIC_MODULES = ("models/generator_attn_cn.py", "models/discriminator.py")

#: The public code's defaults (its main.py argparse) for the two networks, at the paper's sizes;
#: batch 256 is the paper's (the code's default is 128), as in dlpose's own bench.
PUBLIC_ARGS = dict(
    dim=2, n_points=22, d_pose=44, gen_bn=True, gen_dp=0.0, d_rnn_out=100, d_rnn_hidden=100,
    d_mix_hidden=256, d_mix_out=100, d_noise=2, noise_lambda=0.1, enc_d_model=200, enc_d_k=64,
    enc_d_v=64, enc_d_inner=512, enc_n_layers=2, enc_n_heads=8, enc_dropout=0.1,
    dec_d_model=100, dec_d_k=64, dec_d_v=64, dec_d_inner=128, dec_n_heads=4, dec_t_hidden=64,
    dec_t_kernel=5, dec_dropout=0.0, disc_sn=True, disc_dp=0.0, seq_max_len=100,
    lambda_recon=0.1, lr_g=1e-4, lr_d=5e-4,
)  # fmt: skip

BATCH = 256


def public_root(folder: Path) -> Path | None:
    """The public code's code/path2pose folder in `folder` (a clone, or that folder itself)."""
    for root in (folder / "code" / "path2pose", folder):
        if all((root / name).is_file() for name in PUBLIC_MODULES):
            return root
    return None


def load_public(root: Path) -> tuple[type, type]:
    """The public Gen_attn_cn and Disc_cnn_40 classes. The public modules import each other as
    top-level `models.attention` and `attention` (its own layout, run from its folder), so its
    folder and its models/ are put on sys.path for the import only; its modules are then taken
    out of sys.modules again, so nothing of it stays importable under those generic names."""
    before = set(sys.modules)
    paths = [str(root), str(root / "models")]
    sys.path[:0] = paths
    try:
        generator = importlib.import_module("models.generator_attn_cn")
        discriminator = importlib.import_module("models.discriminator")
        return generator.Gen_attn_cn, discriminator.Disc_cnn_40
    finally:
        for path in paths:
            sys.path.remove(path)
        for name in set(sys.modules) - before:
            origin = getattr(sys.modules[name], "__file__", None) or ""
            if origin.startswith(str(root)):
                del sys.modules[name]


class PublicStep:
    """The public code's training step (backbone_lsgan.Backbone_LSGAN.train, one batch): LSGAN
    targets 0.9 / 0.1, the D update on the detached output, then the G update on D's score of
    the same output plus lambda_recon x the head path's MSE; Adam (0.5, 0.999)."""

    def __init__(self, gen_cls: type, disc_cls: type):
        args = SimpleNamespace(**PUBLIC_ARGS)
        device = torch.device("cpu")
        self.gen, self.disc = gen_cls(args, device), disc_cls(args, device)
        self.lambda_recon = args.lambda_recon
        self.opt_g = torch.optim.Adam(self.gen.parameters(), lr=args.lr_g, betas=(0.5, 0.999))
        self.opt_d = torch.optim.Adam(self.disc.parameters(), lr=args.lr_d, betas=(0.5, 0.999))

    def __call__(self, real: torch.Tensor) -> None:
        b, t = real.shape[:2]
        pose_glb, path_glb = real.reshape(b, t, -1), real[:, :, HEAD]
        guide, gold, hist = path_glb[:, 5:], pose_glb[:, 5:], pose_glb[:, :5]
        mse = nn.MSELoss()
        output = self.gen(guide, hist)
        res_real = self.disc(gold, path_glb, hist)
        res_fake = self.disc(output.detach(), path_glb, hist)
        loss_d = 0.5 * (
            mse(res_real, torch.full_like(res_real, 0.9))
            + mse(res_fake, torch.full_like(res_fake, 0.1))
        )
        self.opt_d.zero_grad()
        loss_d.backward()
        self.opt_d.step()
        res_g = self.disc(output, path_glb, hist)
        fake_path = output.reshape(b, t - 5, -1, 2)[:, :, HEAD]
        loss_g = mse(res_g, torch.full_like(res_g, 0.9)) + self.lambda_recon * mse(fake_path, guide)
        self.opt_g.zero_grad()
        loss_g.backward()
        self.opt_g.step()


def alternated_medians(functions, repeats: int) -> list[float]:
    """Median seconds of each function, run in turns after one warm-up run each (so a machine
    that slows down or speeds up midway weighs on all alike)."""
    for fn in functions:
        fn()
    times: list[list[float]] = [[] for _ in functions]
    for _ in range(repeats):
        for fn, out in zip(functions, times, strict=True):
            started = time.perf_counter()
            fn()
            out.append(time.perf_counter() - started)
    return [statistics.median(t) for t in times]


def counted_flops(fn) -> int:
    """The matmul and convolution FLOPs of one call of fn (torch's FlopCounterMode)."""
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return counter.get_total_flops()


#: The matmul whose rate stands for the machine's best: large enough for every core to run
#: at its peak, small enough to take a fraction of a second.
GEMM_SIZE = 2048


def matmul_timer():
    """A function doing one GEMM_SIZE-square float32 matmul, and the FLOPs it does."""
    a, b = torch.randn(GEMM_SIZE, GEMM_SIZE), torch.randn(GEMM_SIZE, GEMM_SIZE)
    return (lambda: a @ b), 2 * GEMM_SIZE**3


def benchmark(step_repeats: int = 3, piece_repeats: int = 50) -> dict[str, float]:
    folder = os.environ.get(ENV)
    if not folder:
        log.info(
            "public Path2Pose: %s is not set (a clone of chenjj0702/Path2Pose): no ratios", ENV
        )
        return {}
    root = public_root(Path(folder).expanduser())
    if root is None:
        log.warning(
            "public Path2Pose: %s=%s holds no %s (nor code/path2pose/ with them): no ratios",
            ENV,
            folder,
            " and ".join(PUBLIC_MODULES),
        )
        return {}
    keep_freed_memory()
    with torch_threads(2), torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        public = PublicStep(*load_public(root))
        ours = Trainer(Params(), "cpu")
        # Larva-like magnitudes; the values do not change the work done.
        real = torch.cumsum(torch.randn(BATCH, 40, 22, 2) * 0.01, dim=1)
        gemm, gemm_flops = matmul_timer()
        step_flops = counted_flops(lambda: ours.step(real))
        public_step, our_step, step_gemm = alternated_medians(
            [lambda: public(real), lambda: ours.step(real), gemm], step_repeats
        )
        public.gen.eval()
        piece_model = InferenceGenerator(ours.G.eval(), DTYPES[synthesize.Params().precision])
        init, path = real[:1, :5], real[:1, 5:, HEAD]
        hist = init.reshape(1, 5, -1)

        def public_piece():
            with torch.inference_mode():
                public.gen(path, hist)

        def our_piece():
            with torch.inference_mode():
                piece_model(path, init)

        piece_flops = counted_flops(our_piece)
        public_ms, our_ms, piece_gemm = alternated_medians(
            [public_piece, our_piece, gemm], piece_repeats
        )
    return {
        "path2pose.public_step_b256_s": public_step,
        "path2pose.public_piece_ms": public_ms * 1e3,
        "path2pose.step_vs_public": our_step / public_step,
        "path2pose.piece_vs_public": our_ms / public_ms,
        "path2pose.step_floor_vs_public": step_flops / gemm_flops * step_gemm / public_step,
        "path2pose.piece_floor_vs_public": piece_flops / gemm_flops * piece_gemm / public_ms,
    }
