"""The device a run computes on: `auto` becomes cuda where torch sees a GPU, else cpu.

Resolved where the work runs: in the driver for the local executor, on each worker for Dask
(the driver of a cluster run may have no GPU while its workers do).
"""

from __future__ import annotations

from pipeline.errors import DlposeError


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
