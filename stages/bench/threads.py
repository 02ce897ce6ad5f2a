"""`make bench` figures of torch's CPU threads: what two threads and OpenMP's wait policy give.

The work is the demo's keypoint training step (the demo preset's train-keypoints: HRNet-W18-small,
batches of 16 crops of 128 x 64, its bfloat16 where the CPU computes it natively), on random
crops: the cost of a step does not depend on the pixels. Each setting runs in a process of its
own, because OpenMP reads its wait policy once, when torch loads it:

- `threads.step_ms_1` one thread; `threads.step_ms_2` two threads, OpenMP's own wait policy (what
  `dlpose` runs with: pipeline/cli.py main); `threads.step_ms_2_passive` two threads with
  OMP_WAIT_POLICY=PASSIVE (which `dlpose` no longer sets);
- `threads.speedup_2` = step_ms_1 / step_ms_2 and `threads.passive_slowdown` = step_ms_2_passive
  / step_ms_2, the ratios that say which to run with here.

Each timing is the median of STEPS steps after two warm-up steps. On a machine with one core
the two-thread figures are absent."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace

from pipeline import registry
from stages.common import training
from stages.keypoints.trainer import Trainer

STEPS = 8


def step_ms() -> float:
    """The median ms of the demo's keypoint training step in this process, at torch's threads."""
    import statistics
    import time

    import numpy as np
    import torch

    torch.manual_seed(0)
    precision = "bf16" if training.cpu_bf16_native() else "fp32"
    demo = registry.load(registry.DEFAULT).preset_section("demo", "train-keypoints")
    params = replace(demo, cpu_precision=precision)
    trainer = Trainer(params, "cpu", total_steps=STEPS + 2)
    rng = np.random.default_rng(0)
    h, w = params.crop_size
    images = rng.uniform(0, 1, (params.batch_size, h, w)).astype(np.float32)
    points = np.stack([np.c_[np.full(22, w / 2), np.linspace(8, h - 8, 22)]] * params.batch_size)
    times = []
    for i in range(STEPS + 2):
        started = time.perf_counter()
        trainer.step(images, points)
        if i >= 2:
            times.append(time.perf_counter() - started)
    return statistics.median(times) * 1e3


def _in_process(threads: int, policy: str | None) -> float:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if policy:
        env["OMP_WAIT_POLICY"] = policy
    code = (
        "import json, torch; from stages.bench.threads import step_ms; "
        f"torch.set_num_threads({threads}); print(json.dumps(step_ms()))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    return float(json.loads(out.stdout.strip().splitlines()[-1]))


def benchmark() -> dict[str, float]:
    results = {"threads.step_ms_1": _in_process(1, None)}
    if (os.cpu_count() or 1) >= 2:
        results["threads.step_ms_2"] = _in_process(2, None)
        results["threads.step_ms_2_passive"] = _in_process(2, "PASSIVE")
        results["threads.speedup_2"] = results["threads.step_ms_1"] / results["threads.step_ms_2"]
        results["threads.passive_slowdown"] = (
            results["threads.step_ms_2_passive"] / results["threads.step_ms_2"]
        )
    return results


if __name__ == "__main__":
    for key, value in benchmark().items():
        print(f"{key} = {value:.4g}")
