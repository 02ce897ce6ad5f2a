"""The device a run computes on: `auto` becomes cuda where torch sees a GPU, else cpu.

Resolved where the work runs: in the driver for the local executor, on each worker for Dask
(the driver of a cluster run may have no GPU while its workers do).
"""

from __future__ import annotations

import ctypes
import os
from contextlib import contextmanager

from pipeline.errors import DlposeError

#: A cap on the torch threads of every job (unset: the engine's choice, the cores a job is
#: given). Not OMP_NUM_THREADS: Dask's worker processes set that to 1 while the Dask executor
#: gives a task its worker's CPUs, and a stage that read it would compute with other threads
#: (other rounding) under Dask than locally. On a machine where another busy process shares
#: the cores, 1 is the fast choice: two threads that must wait for a busy core run several
#: times slower than one.
THREADS_ENV = "DLPOSE_TORCH_THREADS"


def capped_threads(threads: int) -> int:
    """`threads`, but no more than $DLPOSE_TORCH_THREADS when that is set (and at least 1)."""
    cap = os.environ.get(THREADS_ENV, "")
    if cap.isdigit() and int(cap) > 0:
        threads = min(threads, int(cap))
    return max(1, threads)


def set_torch_threads(threads: int) -> None:
    """torch.set_num_threads(threads) where that changes torch's count, and nothing where it
    already is `threads`. The call is not free when it changes nothing: it also turns MKL's
    dynamic threading off, after which MKL runs even the smallest matmul on every thread. On the
    2-core Zen 5 EPYC, whose default is already 2 threads, demo-size Path2Pose training ran about
    14 % slower per epoch after torch.set_num_threads(2) than without the call (18 of 22
    alternated pairs slower, 2026-12-24)."""
    import torch  # here, not at the top: the engine's driver imports torch only for its stages

    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


@contextmanager
def torch_threads(threads: int):
    """torch computes with `threads` threads inside the block, with its count before after it
    (set_torch_threads both ways: no call where the count is already right)."""
    import torch

    before = torch.get_num_threads()
    set_torch_threads(threads)
    try:
        yield
    finally:
        set_torch_threads(before)


def keep_freed_memory() -> None:
    """Keep freed memory in the process (glibc) instead of returning it to the OS; for the
    processes that allocate and free the same large tensors at every training step.

    By default glibc serves large allocations with a fresh mmap and trims the heap's free top,
    so each step page-faults and zero-fills its activations anew: 17,500 page faults per
    demo keypoint step (10% of its time), the largest decoder matmul of a Path2Pose piece
    twice as slow inside the model as alone, the paper-size Path2Pose step 1.5 times as long
    (8.7 s instead of 5.8 s at batch 256).
    Served from the heap (no mmap) and never trimmed below 2 GiB of free top, the memory is
    reused. Calling it again changes nothing; a no-op where glibc is not the C library.
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    m_trim_threshold, m_mmap_max = -1, -4  # from glibc's malloc.h
    libc.mallopt(m_mmap_max, 0)
    # mallopt takes a C int: a larger Python int would be silently masked (1 << 34 became 0,
    # a trim at every free, until this was found).
    libc.mallopt(m_trim_threshold, 2**31 - 1)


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
