"""`dlpose bench`: run the stages' benchmark functions, print a table, write bench.json.

Each benchmark function measures its own ratios against a baseline run in the same process
(so the figures mean the same on any machine) and returns {key: number}. Timings are never
asserted in tests; they are reported here and in the issues' notes.
"""

from __future__ import annotations

import json
import logging
import time
import traceback
from collections.abc import Callable, Iterable
from pathlib import Path

from pipeline.workdir import write_json_atomic

log = logging.getLogger("dlpose")


def run_benchmarks(
    functions: Iterable[Callable[[], dict[str, float]]], only: tuple[str, ...] = ()
) -> dict[str, float]:
    """Run each function (or those whose module name contains a word of `only`)."""
    results: dict[str, float] = {}
    for fn in functions:
        name = f"{fn.__module__}.{fn.__name__}"
        if only and not any(word in fn.__module__ for word in only):
            continue
        log.info("benchmark %s ...", name)
        started = time.perf_counter()
        try:
            results.update({k: float(v) for k, v in fn().items()})
        except Exception:
            log.error("benchmark %s failed:\n%s", name, traceback.format_exc())
        log.info("benchmark %s took %.1f s", name, time.perf_counter() - started)
    return dict(sorted(results.items()))


def table(results: dict[str, float]) -> str:
    if not results:
        return "(no benchmark results)"
    width = max(map(len, results))
    return "\n".join(f"{key:<{width}}  {value:>12.4g}" for key, value in results.items())


def write(results: dict[str, float], folder: Path, merge: bool = False) -> Path:
    """Write bench.json; with `merge` (a partial run, --only) keep the other keys already there."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "bench.json"
    if merge and path.is_file():
        results = {**json.loads(path.read_text()), **results}
    write_json_atomic(path, dict(sorted(results.items())))
    return path
