"""The device a run computes on: `auto` becomes cuda where torch sees a GPU, else cpu.

Resolved where the work runs: in the driver for the local executor, on each worker for Dask
(the driver of a cluster run may have no GPU while its workers do).
"""

from __future__ import annotations

import os

from pipeline.errors import DlposeError

#: A cap on the torch threads of every job (unset: the engine's choice, the cores a job is
#: given). Not OMP_NUM_THREADS: Dask's worker processes set that to 1 while the Dask executor
#: gives a task its worker's CPUs, and a stage that read it would compute with other threads
#: (other rounding) under Dask than locally. On a machine where another busy process shares
#: the cores, 1 is the fast choice: two threads that must wait for a busy core run several
#: times slower than one (measured here: 50-60 s instead of 4-5 s per demo Path2Pose epoch).
THREADS_ENV = "DLPOSE_TORCH_THREADS"


def capped_threads(threads: int) -> int:
    """`threads`, but no more than $DLPOSE_TORCH_THREADS when that is set (and at least 1)."""
    cap = os.environ.get(THREADS_ENV, "")
    if cap.isdigit() and int(cap) > 0:
        threads = min(threads, int(cap))
    return max(1, threads)


def resolve_device(device: str) -> str:
    """auto -> cuda if torch sees a GPU, else cpu; an unavailable cuda is an error."""
    if device == "cpu":
        return device
    try:
        import torch
    except ImportError:
        if device == "auto":
            return "cpu"
        raise DlposeError(f"--device {device}: torch is not installed") from None
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if not torch.cuda.is_available():
        raise DlposeError(f"--device {device}: CUDA is not available on this machine")
    index = int(device.split(":")[1]) if ":" in device else 0
    if index >= torch.cuda.device_count():
        raise DlposeError(f"--device {device}: only {torch.cuda.device_count()} GPU(s) here")
    return device
