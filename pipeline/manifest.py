"""The manifest each output folder carries: why it exists and how it was made.

The `key` decides whether the folder is up to date: the stage's params, the content hash of
every input it read, the hash of its code and the seed. `files` records what the folder held
(each file's sha256), so that an output changed after it was made (truncated, cut short,
deleted) makes its stage stale. The rest (timings, versions, metrics, warnings) is for people
and for metrics.json.
"""

from __future__ import annotations

import ast
import contextlib
import hashlib
import importlib.machinery
import importlib.util
import json
import platform
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from pipeline.stage import Stage
from pipeline.workdir import MANIFEST, write_json_atomic

#: The manifest's record of the folder's files when it was made (relative path -> sha256).
FILES = "files"


def read(folder: Path) -> dict[str, Any] | None:
    try:
        data = json.loads((folder / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def write(folder: Path, data: dict[str, Any]) -> None:
    write_json_atomic(folder / MANIFEST, data)


#: (path, mtime_ns, size) -> the imports written in that source file, as (level, module, names)
#: of each `import` / `from ... import` node; the engine hashes ~35 stages per command.
_IMPORTS: dict[tuple[str, int, int], list[tuple[int, str | None, tuple[str, ...]]]] = {}
#: the nodes that hold statements: a block's statements, an except clause, a match case
_BLOCKS = (ast.stmt, ast.excepthandler, ast.match_case)


def _spec(name: str) -> importlib.machinery.ModuleSpec | None:
    """Where module `name` lives, without importing it: importlib.util.find_spec would import
    its parent packages (running their __init__), so below a parent not yet imported the
    search goes through the parent's folders directly. None when there is no such module."""
    parent = name.rpartition(".")[0]
    try:
        if not parent or parent in sys.modules:
            return importlib.util.find_spec(name)
        parent_spec = _spec(parent)
        if parent_spec is None or parent_spec.submodule_search_locations is None:
            return None
        return importlib.machinery.PathFinder.find_spec(
            name, parent_spec.submodule_search_locations
        )
    except (ImportError, ValueError, AttributeError):  # a parent that is not a package, say
        return None


def _source(spec: importlib.machinery.ModuleSpec | None) -> Path | None:
    """The module's source file; None for one without (built-in, compiled, namespace)."""
    if spec is None or not spec.has_location or not spec.origin:
        return None
    path = Path(spec.origin)
    return path if path.suffix in importlib.machinery.SOURCE_SUFFIXES else None


def _imports(path: Path) -> list[tuple[int, str | None, tuple[str, ...]]]:
    """Every import statement in the file, wherever it is written (module level, a function,
    a class, an `if TYPE_CHECKING:` block), cached by the file's path, mtime and size."""
    stat = path.stat()
    key = (str(path), stat.st_mtime_ns, stat.st_size)
    if key not in _IMPORTS:
        try:
            tree = ast.parse(path.read_bytes(), filename=str(path))
        except (SyntaxError, ValueError):  # its bytes still count in code_hash
            tree = ast.Module(body=[], type_ignores=[])
        found: list[tuple[int, str | None, tuple[str, ...]]] = []
        todo: list[ast.AST] = [tree]
        while todo:  # statements only (an import is one): a lot faster than ast.walk
            node = todo.pop()
            if isinstance(node, ast.Import):
                found.extend((0, alias.name, ()) for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                names = tuple(alias.name for alias in node.names)
                found.append((node.level, node.module, names))
            else:
                for _, value in ast.iter_fields(node):
                    if isinstance(value, list):
                        todo.extend(v for v in value if isinstance(v, _BLOCKS))
        _IMPORTS[key] = found
    return _IMPORTS[key]


def _imported(name: str, spec: importlib.machinery.ModuleSpec | None, root: str) -> list[str]:
    """The modules of package `root` that module `name`'s import statements name, relative
    ones resolved; for `from X import n`, X.n when that is a module, else X."""
    path = _source(spec)
    if path is None:
        return []
    is_package = spec is not None and spec.submodule_search_locations is not None
    package = name if is_package else name.rpartition(".")[0]
    out = []
    for level, module, names in _imports(path):
        if level:
            parts = package.split(".") if package else []
            if level > len(parts):
                continue  # above the top-level package: not importable
            base = ".".join(parts[: len(parts) - (level - 1)])
            target = f"{base}.{module}" if module else base
        else:
            target = module or ""
        if target.split(".")[0] != root:
            continue
        if not names:  # `import a.b.c`
            out.append(target)
            continue
        for item in names:
            sub = f"{target}.{item}"
            out.append(sub if item != "*" and _spec(sub) is not None else target)
    return out


def code_modules(stage: Stage) -> list[str]:
    """The modules whose source is the stage's code: the module of `stage.run`, the modules
    named in `stage.code`, and, transitively, every module of the same top-level package that
    any of them imports, read from the source (imports inside functions and `from m import
    CONSTANT` count), with the __init__ of every package on the way (importing a.b.c runs
    a.b's). So an edit of a helper module such as stages.skeleton reruns the stages built on
    it. Nothing is imported. The root package's __init__ and its registry are left out."""
    own = stage.run.__module__
    root = own.split(".")[0]
    # The root package's __init__ and <root>.registry list the stages: adding a stage to them
    # must not rerun the others (and the registry imports every stage module). The stage's
    # own module always counts (a top-level module `toy_stages` is its own root).
    excluded = {root, f"{root}.registry"} - {own}
    todo = [own, *stage.code]
    seen: set[str] = set()
    while todo:
        name = todo.pop()
        if name in seen or name in excluded or not name:
            continue
        seen.add(name)
        parts = name.split(".")
        todo.extend(".".join(parts[:i]) for i in range(1, len(parts)))  # parent packages
        todo.extend(_imported(name, _spec(name), root))
    return sorted(seen)


def imported_modules(name: str) -> list[str]:
    """The modules of its own top-level package that module `name` imports, wherever the import
    is written, read from the source (not transitive; nothing is imported)."""
    return sorted(set(_imported(name, _spec(name), name.split(".")[0])))


def cross_stage_imports(stages: Iterable[Stage]) -> list[str]:
    """One line for each stage whose code (code_modules) takes in the module that declares
    another stage: a stage imports formats, libraries and helpers, never another stage, so
    that no edit of one stage's module reruns another and no import circle can come back."""
    owners: dict[str, list[str]] = {}
    stages = list(stages)
    for stage in stages:
        owners.setdefault(stage.run.__module__, []).append(stage.name)
    lines = []
    for stage in stages:
        own = stage.run.__module__
        for module in code_modules(stage):
            if module != own and module in owners:
                lines.append(
                    f"stage {stage.name} ({own}) imports {module}, the module of stage "
                    + ", ".join(owners[module])
                )
    return lines


def code_hash(stage: Stage) -> str:
    """sha256 of the name and source of every module in code_modules(stage), in name order
    (a module without a source file: its name alone), as 16 hex digits."""
    digest = hashlib.sha256()
    for name in code_modules(stage):
        digest.update(name.encode() + b"\0")
        path = _source(_spec(name))
        if path is not None:
            with contextlib.suppress(OSError):
                digest.update(path.read_bytes())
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
    old_settings, new_settings = old.get("settings", {}), new.get("settings", {})
    changed = sorted(
        f"{section}.{k}"
        for section in new_settings.keys() | old_settings.keys()
        for k in new_settings.get(section, {}).keys() | old_settings.get(section, {}).keys()
        if old_settings.get(section, {}).get(k) != new_settings.get(section, {}).get(k)
    )
    if changed:
        reasons.append("settings it reads changed: " + ", ".join(changed))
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
