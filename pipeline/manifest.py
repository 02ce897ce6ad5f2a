"""The manifest each output folder carries: why it exists and how it was made.

The `key` decides whether the folder is up to date: the stage's params, the content hash of
every input it read, the hash of its code and the seed. The rest (timings, versions, metrics,
warnings) is for people and for metrics.json.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import json
import platform
import sys
from pathlib import Path
from typing import Any

from pipeline.stage import Stage
from pipeline.workdir import MANIFEST, write_json_atomic


def read(folder: Path) -> dict[str, Any] | None:
    try:
        data = json.loads((folder / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def write(folder: Path, data: dict[str, Any]) -> None:
    write_json_atomic(folder / MANIFEST, data)


def code_hash(stage: Stage) -> str:
    """sha256 of the source of the stage's module and of the extra modules it names."""
    digest = hashlib.sha256()
    modules = [stage.run.__module__, *stage.code]
    for name in modules:
        module = sys.modules.get(name) or importlib.import_module(name)
        try:
            digest.update(Path(inspect.getsourcefile(module)).read_bytes())
        except (TypeError, OSError):
            digest.update(name.encode())
    return digest.hexdigest()[:16]


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in ("dlpose", "numpy", "torch", "torchvision", "cv2"):
        module = sys.modules.get(name)
        version = getattr(module, "__version__", None) if module else None
        if version:
            out[name] = str(version)
    try:
        from importlib.metadata import version

        out["dlpose"] = version("dlpose")
    except Exception:
        pass
    return out


def diff_keys(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Human reasons why `old` (a stored key) no longer matches `new`."""
    reasons = []
    old_params, new_params = old.get("params", {}), new.get("params", {})
    changed = sorted(
        k for k in new_params.keys() | old_params.keys() if old_params.get(k) != new_params.get(k)
    )
    if changed:
        reasons.append("params changed: " + ", ".join(changed))
    old_inputs, new_inputs = old.get("inputs", {}), new.get("inputs", {})
    changed = sorted(
        k for k in new_inputs.keys() | old_inputs.keys() if old_inputs.get(k) != new_inputs.get(k)
    )
    if changed:
        reasons.append("input changed: " + ", ".join(changed))
    if old.get("code") != new.get("code"):
        reasons.append("code changed")
    if old.get("seed") != new.get("seed"):
        reasons.append("seed changed")
    return reasons or ["key changed"]
