"""Where the engine finds its stages: `stages.registry`, or the module $DLPOSE_REGISTRY names.

A registry module exposes STAGES (list of Stage), and may expose COMMANDS (extra subcommands),
BENCHMARKS (functions returning {key: number}), PRESETS_DIR (a folder of <name>.yaml),
HEADLINE (the figures `dlpose metrics` shows first: metric keys or fnmatch patterns such as
"pose.nmpjpe.round*", in print order; without it every figure is shown), CHECKS and GOALS
(the bars `dlpose metrics --check` holds the figures to, see pipeline/checks.py) and
SOURCES (artifacts no stage makes, filled by people: they live in the work folder under their
name unless the config's `inputs:` binds them elsewhere, and the engine only reads them).
Tests point $DLPOSE_REGISTRY at small test-only stages; a lab can point it at its own module.
"""

from __future__ import annotations

import fnmatch
import importlib
import os
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

from pipeline import checks as figure_checks
from pipeline.command import Command
from pipeline.config import load_config
from pipeline.errors import ConfigError, DlposeError
from pipeline.stage import Stage

DEFAULT = "stages.registry"


@dataclass(frozen=True)
class Registry:
    module: ModuleType
    stages: tuple[Stage, ...]
    commands: tuple[Command, ...]
    benchmarks: tuple
    presets_dir: Path | None
    headline: tuple[str, ...] | None = None  # None: the registry names no headline figures
    sources: tuple[str, ...] = ()
    checks: tuple[str, ...] = ()
    goals: tuple[str, ...] = ()

    def preset(self, name: str) -> Path:
        names = sorted(p.stem for p in self.presets_dir.glob("*.yaml")) if self.presets_dir else []
        if name not in names:
            raise ConfigError(f"unknown preset {name!r}; presets: {', '.join(names) or 'none'}")
        return self.presets_dir / f"{name}.yaml"

    def headline_figures(self, figures: dict[str, float]) -> dict[str, float]:
        """The headline figures that exist, in HEADLINE's order (a pattern's matches sorted)."""
        if self.headline is None:
            return dict(figures)
        chosen: dict[str, float] = {}
        for pattern in self.headline:
            for key in sorted(fnmatch.filter(figures, pattern)):
                chosen.setdefault(key, figures[key])
        return chosen

    def param_types(self) -> dict[str, type | None]:
        return {stage.config_section: stage.params for stage in self.stages}

    def preset_section(self, preset: str, section: str):
        """One config section's params as preset `preset` sets them (the defaults where it is
        silent): for the commands and benches that work at a preset's sizes outside a run."""
        return load_config(self.param_types(), self.preset(preset)).sections[section]


def load(name: str | None = None) -> Registry:
    name = name or os.environ.get("DLPOSE_REGISTRY") or DEFAULT
    try:
        module = importlib.import_module(name)
    except ImportError as exc:
        raise DlposeError(f"cannot import the stage registry {name!r}: {exc}") from None
    presets = getattr(module, "PRESETS_DIR", None)
    headline = getattr(module, "HEADLINE", None)
    if headline is not None and (
        isinstance(headline, str) or not all(isinstance(h, str) for h in headline)
    ):
        raise DlposeError(f"{name}.HEADLINE must be a tuple of metric keys or patterns")
    bars = {}
    for attr in ("CHECKS", "GOALS"):
        value = getattr(module, attr, ())
        if isinstance(value, str) or not all(isinstance(c, str) for c in value):
            raise DlposeError(f"{name}.{attr} must be a tuple of figure checks")
        for check in value:
            figure_checks.parse(check)
        bars[attr.lower()] = tuple(value)
    return Registry(
        module=module,
        stages=tuple(getattr(module, "STAGES", ())),
        commands=tuple(getattr(module, "COMMANDS", ())),
        benchmarks=tuple(getattr(module, "BENCHMARKS", ())),
        presets_dir=Path(presets) if presets else None,
        headline=tuple(headline) if headline is not None else None,
        sources=tuple(getattr(module, "SOURCES", ())),
        **bars,
    )
