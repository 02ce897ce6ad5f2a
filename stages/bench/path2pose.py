"""`make bench` figures of Path2Pose at the paper's sizes on this machine's CPU (2 threads).

path2pose.train_step_b256_s: one G + D training step (a D update, then a G update) at
batch 256. path2pose.piece_latency_ms: one 35-frame piece at batch 1 in eval mode under
inference_mode. (public_path2pose.py sets both beside the authors' code, as ratios.)
path2pose.long145_latency_ms: a 145-frame sequence (4 pieces, recursive).
path2pose.paths_per_s_b64: 35-frame pieces per second with 64 paths in one call (the
throughput of `dlpose synthesize` with many --path files, and of evaluate).
These three keys are for the default precisions (train: Params.cpu_precision; synthesis:
synthesize.Params.precision); the `_fp32` and `_bf16` keys give both precisions, and
`path2pose.piece_latency_ms_eager` the plain Generator.eval() (no InferenceGenerator).
Each is the median of repeated runs after a warm-up run.
"""

from __future__ import annotations

import statistics
import time

import torch

from pipeline.device import keep_freed_memory, torch_threads
from stages.common.skeleton import HEAD
from stages.path2pose import synthesize
from stages.path2pose.inference import InferenceGenerator
from stages.path2pose.long_sequences import synthesize_long
from stages.path2pose.synthesize import DTYPES
from stages.path2pose.trainer import Params, Trainer


def _median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up: first-touch allocations, oneDNN primitive creation
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def _train_step_seconds(precision: str, real: torch.Tensor, repeats: int):
    """Median seconds of Trainer.step at this precision, and the trainer's generator."""
    trainer = Trainer(Params(cpu_precision=precision), "cpu")
    return _median_seconds(lambda: trainer.step(real), repeats), trainer.G.eval()


def _latencies_ms(G: torch.nn.Module, real: torch.Tensor) -> tuple[float, float]:
    """Median ms of one 35-frame piece and of a 145-frame sequence (4 pieces), batch 1."""
    init, path = real[:1, :5], real[:1, 5:, HEAD]
    long_path = torch.cumsum(torch.full((1, 140, 2), 0.01), dim=1)

    def piece():
        with torch.inference_mode():
            G(path, init)

    piece_s = _median_seconds(piece, 50)
    long_s = _median_seconds(lambda: synthesize_long(G, init, long_path), 20)
    return piece_s * 1e3, long_s * 1e3


def _pieces_per_s(G: torch.nn.Module, real: torch.Tensor, batch: int = 64) -> float:
    """35-frame pieces per second when `batch` paths are synthesized in one call."""
    init, path = real[:batch, :5], real[:batch, 5:, HEAD]

    def pieces():
        with torch.inference_mode():
            G(path, init)

    return batch / _median_seconds(pieces, 5)


def benchmark(train_repeats: int = 3) -> dict[str, float]:
    keep_freed_memory()
    results = {}
    with torch_threads(2), torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        # Larva-like magnitudes; the values do not change the work done.
        real = torch.cumsum(torch.randn(256, 40, 22, 2) * 0.01, dim=1)
        for precision in ("fp32", "bf16"):
            step_s, G = _train_step_seconds(precision, real, train_repeats)
            results[f"path2pose.train_step_b256_s_{precision}"] = step_s
        generators = {"eager": G, **{p: InferenceGenerator(G, d) for p, d in DTYPES.items()}}
        for name, generator in generators.items():
            piece_ms, long_ms = _latencies_ms(generator, real)
            results[f"path2pose.piece_latency_ms_{name}"] = piece_ms
            results[f"path2pose.long145_latency_ms_{name}"] = long_ms
            results[f"path2pose.paths_per_s_b64_{name}"] = _pieces_per_s(generator, real)
    train_default, synth_default = Params().cpu_precision, synthesize.Params().precision
    return {
        "path2pose.train_step_b256_s": results[f"path2pose.train_step_b256_s_{train_default}"],
        "path2pose.piece_latency_ms": results[f"path2pose.piece_latency_ms_{synth_default}"],
        "path2pose.long145_latency_ms": results[f"path2pose.long145_latency_ms_{synth_default}"],
        "path2pose.paths_per_s_b64": results[f"path2pose.paths_per_s_b64_{synth_default}"],
        **results,
    }


if __name__ == "__main__":
    for key, value in benchmark().items():
        print(f"{key} = {value:.4g}")
