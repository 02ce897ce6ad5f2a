"""`make bench` figures of Path2Pose at the paper's sizes on this machine's CPU (2 threads).

path2pose.train_step_b256_s: one G + D training step (a D update, then a G update) at
batch 256; the public implementation takes 17.5 s here. path2pose.piece_latency_ms: one
35-frame piece at batch 1 in eval mode under inference_mode (public: 12.8 ms).
path2pose.long145_latency_ms: a 145-frame sequence (4 pieces, recursive).
Each is the median of repeated runs after a warm-up run.
"""

from __future__ import annotations

import statistics
import time

import torch

from stages.path2pose.synthesize import synthesize_long
from stages.path2pose.train import Params, Trainer, keep_freed_memory
from stages.skeleton import HEAD


def _median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up: first-touch allocations, oneDNN primitive creation
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def benchmark(train_repeats: int = 3) -> dict[str, float]:
    keep_freed_memory()
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            trainer = Trainer(Params(), "cpu")
            # Larva-like magnitudes; the values do not change the work done.
            real = torch.cumsum(torch.randn(256, 40, 22, 2) * 0.01, dim=1)
            step_s = _median_seconds(lambda: trainer.step(real), train_repeats)

            G = trainer.G.eval()
            init, path = real[:1, :5], real[:1, 5:, HEAD]

            def piece():
                with torch.inference_mode():
                    G(path, init)

            piece_s = _median_seconds(piece, 50)
            long_path = torch.cumsum(torch.full((1, 140, 2), 0.01), dim=1)
            long_s = _median_seconds(lambda: synthesize_long(G, init, long_path), 20)
    finally:
        torch.set_num_threads(threads)
    return {
        "path2pose.train_step_b256_s": step_s,
        "path2pose.piece_latency_ms": piece_s * 1e3,
        "path2pose.long145_latency_ms": long_s * 1e3,
    }


if __name__ == "__main__":
    for key, value in benchmark().items():
        print(f"{key} = {value:.4g}")
