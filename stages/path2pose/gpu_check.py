"""`dlpose gpu-check`: one epoch of Path2Pose at the paper's settings on a GPU, with AMP.

For the day a GPU machine is lent: it trains one epoch (the paper's sizes, batch 256, AMP:
bfloat16 where the GPU has it, else float16 with loss scaling) through the same trainer the
pipeline uses, and checks that
- the trainer really runs under autocast (the AMP dtype), on the GPU;
- every loss is finite and the weights moved;
- the AMP generator agrees with its float32 self on the same inputs and noise (max error
  below 5 % of the pose scale: bfloat16 keeps ~3 significant digits);
- the checkpoint resumes (a second epoch from it);
and prints the seconds per step, windows per second and the peak GPU memory. Exit code 0
when every check passes. Without --dataset it trains on larva-like random walks (the timings
are the same; the values do not change the work done).

    dlpose gpu-check --out work/gpu-check [--dataset work/demo/dataset] [--device cuda:0]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from pipeline.command import Command
from pipeline.errors import DlposeError
from stages.common.skeleton import HEAD
from stages.path2pose.model import Generator
from stages.path2pose.trainer import CHECKPOINT, Params, load_windows, train


def random_windows(n: int, seed: int = 0) -> np.ndarray:
    """Larva-sized random walks (n, 40, 22, 2) in [-1, 1], head of frame 0 at the origin."""
    rng = np.random.default_rng(seed)
    body = np.linspace(-0.8, 0, 22)[None, None, :, None] * np.array([1.0, 0.1])
    walk = np.cumsum(rng.normal(0, 0.01, (n, 40, 1, 2)), axis=1)
    windows = body + walk
    return (windows - windows[:, :1, HEAD : HEAD + 1]).astype(np.float32)


def gpu_check(
    params: Params, train_windows: np.ndarray, test_windows: np.ndarray, out: Path, device: str
) -> dict:
    """Run the checks (see the module doc); returns the report (also written to out)."""
    dev = torch.device(device)
    out.mkdir(parents=True, exist_ok=True)
    checks, report = {}, {"device": str(dev)}
    if dev.type == "cuda":
        report["gpu"] = torch.cuda.get_device_name(dev)
        torch.cuda.reset_peak_memory_stats(dev)
    first = out / "epoch1"
    first.mkdir(exist_ok=True)
    started = time.perf_counter()
    trainer, history = train(
        train_windows, test_windows, replace(params, epochs=1), first, device=device
    )
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    seconds = time.perf_counter() - started
    steps = len(train_windows) // params.batch_size
    report["amp_dtype"] = str(trainer.amp_dtype)
    report["seconds_per_step"] = seconds / max(steps, 1)
    report["windows_per_s"] = steps * params.batch_size / seconds
    if dev.type == "cuda":
        report["peak_memory_gb"] = torch.cuda.max_memory_allocated(dev) / 1e9
    row = history[-1]
    checks["autocast on the GPU"] = dev.type == "cuda" and trainer.amp_dtype in (
        torch.bfloat16,
        torch.float16,
    )
    checks["losses finite"] = all(
        np.isfinite([row["d_loss"], row["g_loss_adv"], row["g_loss_path"]])
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)  # train()'s seed: the weights it started from
        start = Generator(params.model_config()).state_dict()
    trained = trainer.G.state_dict()
    checks["weights moved"] = any(not torch.equal(trained[k].cpu(), v) for k, v in start.items())
    # AMP against float32, same inputs and noise, eval mode.
    batch = torch.from_numpy(test_windows[: params.batch_size]).to(dev)
    G = trainer.G.eval()
    with torch.inference_mode():
        torch.manual_seed(0)
        exact = G(batch[:, 5:, HEAD], batch[:, :5]).float()
        torch.manual_seed(0)
        with trainer.autocast():
            mixed = G(batch[:, 5:, HEAD], batch[:, :5]).float()
    report["amp_max_error"] = float((exact - mixed).abs().max())
    checks["AMP close to float32 (< 0.05)"] = report["amp_max_error"] < 0.05
    resumed = out / "epoch2"
    resumed.mkdir(exist_ok=True)
    _, history = train(
        train_windows,
        test_windows,
        replace(params, epochs=2, resume=str(first / CHECKPOINT)),
        resumed,
        device=device,
    )
    checks["resumes from its checkpoint"] = [r["epoch"] for r in history] == [1, 2]
    report["checks"] = checks
    report["passed"] = all(checks.values())
    (out / "gpu_check.json").write_text(json.dumps(report, indent=1))
    return report


def _configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="folder for checkpoints + report")
    parser.add_argument("--dataset", type=Path, default=None, help="a `dataset` artifact folder")
    parser.add_argument("--device", default="cuda", help="cuda or cuda:N")
    parser.add_argument(
        "--windows",
        type=int,
        default=2048,
        help="random-walk windows to train on without --dataset",
    )


def _run_command(args: argparse.Namespace) -> int:
    if not args.device.startswith("cuda") or not torch.cuda.is_available():
        raise DlposeError(
            f"gpu-check --device {args.device}: needs a CUDA GPU "
            f"(torch sees {torch.cuda.device_count()})"
        )
    if args.dataset is not None:
        train_windows, test_windows, _ = load_windows(args.dataset)
    else:
        train_windows, test_windows = random_windows(args.windows), random_windows(256, seed=1)
    params = Params(val_windows=256)  # the paper's settings, AMP on
    report = gpu_check(params, train_windows, test_windows, args.out, args.device)
    for key, value in report.items():
        if key != "checks":
            print(f"{key:>18}: {value}")
    for name, ok in report["checks"].items():
        print(f"{'ok' if ok else 'FAILED':>18}: {name}")
    print(f"wrote {args.out / 'gpu_check.json'}")
    return 0 if report["passed"] else 1


COMMAND = Command(
    name="gpu-check",
    help="one epoch of Path2Pose at the paper's settings on a GPU with AMP, checked and timed",
    configure=_configure,
    run=_run_command,
)
