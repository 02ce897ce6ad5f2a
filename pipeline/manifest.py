"""The manifest each output folder carries: why it exists and how it was made.

The `key` decides whether the folder is up to date: the stage's params, the content hash of
every input it read, the hash of its code and the seed. The rest (timings, versions, metrics,
warnings) is for people and for metrics.json.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import inspect
import json
import platform
import sys
from pathlib import Path
from types import ModuleType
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


def code_modules(stage: Stage) -> list[str]:
    """The stage's module, the modules it names in `code`, and every module of the same package
    they use at module level (found through their globals, transitively), so that an edit of a
    helper module such as stages.skeleton reruns the stages built on it. The package's own
    __init__ (the registry) is left out: listing a new stage must not rerun the others."""
    root = stage.run.__module__.split(".")[0]
    todo = [stage.run.__module__, *stage.code]
    seen: set[str] = set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        module = sys.modules.get(name) or importlib.import_module(name)
        if name == root and hasattr(module, "__path__"):
            continue  # the package's __init__: the registry
        seen.add(name)
        for value in vars(module).values():
            used = (
                value.__name__
                if isinstance(value, ModuleType)
                else getattr(value, "__module__", None)
            )
            if isinstance(used, str) and used.split(".")[0] == root:
                todo.append(used)
    return sorted(seen)


def code_hash(stage: Stage) -> str:
    """sha256 of the source of every module in code_modules(stage)."""
    digest = hashlib.sha256()
    for name in code_modules(stage):
        digest.update(name.encode() + b"\0")
        with contextlib.suppress(TypeError, OSError):  # no source (compiled): the name stands in
            digest.update(Path(inspect.getsourcefile(sys.modules[name])).read_bytes())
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
