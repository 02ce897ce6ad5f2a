"""Config: one YAML with a section per stage, presets, --config files and --set overrides.

Resolution order (later wins): each Params dataclass's defaults (the paper's settings), the
preset shipped with the stages package, then each --config file, then each --set. Every value is
validated into the stage's frozen Params dataclass: an unknown section or key, a wrong type or
a bad value is a ConfigError that names the key, the value and where it came from.

Two sections belong to the engine: `run` (seed, device, executor) and `inputs` (artifact name
-> external folder, e.g. `inputs: {videos: /data/my_videos}`; relative paths are taken from the
file's folder).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from pipeline.errors import ConfigError

ENGINE_SECTIONS = ("run", "inputs")


@dataclass(frozen=True)
class RunSettings:
    """The `run` section: settings of the engine itself."""

    seed: int = 0  # global seed; each stage and video gets its own stream derived from it
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    executor: Literal["local", "dask"] = "local"  # where jobs run (pipeline/dask_executor.py)
    scheduler: str = ""  # the Dask scheduler's address (else $DLPOSE_DASK_SCHEDULER)
    # how long to wait for the scheduler to answer and for its first worker (a queued batch
    # cluster takes longer)
    scheduler_timeout_s: float = 30.0

    def __post_init__(self):
        check_device(self.device)
        if self.scheduler_timeout_s <= 0:
            raise ValueError(f"scheduler_timeout_s must be > 0, got {self.scheduler_timeout_s}")


def check_device(device: str) -> None:
    ok = device in ("auto", "cpu", "cuda") or (device.startswith("cuda:") and device[5:].isdigit())
    if not ok:
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {device!r}")


@dataclass(frozen=True)
class NoParams:
    """The params of a stage that has none: any key given for it is unknown."""


@dataclass(frozen=True)
class Config:
    """The resolved config: one Params instance per section, plus the engine's settings."""

    sections: dict[str, Any]
    run: RunSettings
    inputs: dict[str, Path]
    sources: dict[str, str] = field(default_factory=dict)  # "section.key" -> where it was set

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"run": dataclasses.asdict(self.run)}
        out["inputs"] = {name: str(path) for name, path in sorted(self.inputs.items())}
        for name, params in self.sections.items():
            out[name] = to_plain(dataclasses.asdict(params))
        return out


def to_plain(value: Any) -> Any:
    """Tuples to lists, recursively, for YAML/JSON output."""
    if isinstance(value, dict):
        return {k: to_plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_plain(v) for v in value]
    return value


def parse_set(assignment: str) -> tuple[str, str, Any]:
    """`section.key=value` -> (section, key, value); the value is read as YAML (3 -> int)."""
    if "=" not in assignment:
        raise ConfigError(f"--set {assignment!r}: expected section.key=value")
    target, raw = assignment.split("=", 1)
    if "." not in target:
        raise ConfigError(f"--set {assignment!r}: expected section.key=value, got no section")
    section, key = target.split(".", 1)
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return section, key, value


def read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {exc}") from None
    data = data or {}
    if not isinstance(data, dict) or not all(isinstance(v, dict | None) for v in data.values()):
        raise ConfigError(f"config file {path}: expected a mapping of sections to mappings")
    return {k: dict(v or {}) for k, v in data.items()}


def load_config(
    param_types: dict[str, type | None],
    preset: Path | None = None,
    files: tuple[Path, ...] = (),
    sets: tuple[str, ...] = (),
) -> Config:
    """Merge preset, files and --set values over the defaults and validate them.

    param_types: config section -> its Params dataclass (None for a stage without params).
    """
    raw: dict[str, dict[str, Any]] = {}
    sources: dict[str, str] = {}
    layers: list[tuple[str, Path | None, dict[str, dict[str, Any]]]] = []
    if preset is not None:
        layers.append((f"preset {preset.stem} ({preset})", None, read_yaml(preset)))
    for path in files:
        layers.append((str(path), path.parent, read_yaml(path)))
    for label, base, data in layers:
        for section, values in data.items():
            for key, value in values.items():
                if section == "inputs" and base is not None and value is not None:
                    value = str((base / str(value)).expanduser())
                raw.setdefault(section, {})[key] = value
                sources[f"{section}.{key}"] = label
    for assignment in sets:
        section, key, value = parse_set(assignment)
        raw.setdefault(section, {})[key] = value
        sources[f"{section}.{key}"] = "--set"

    known = set(param_types) | set(ENGINE_SECTIONS)
    for section in raw:
        if section not in known:
            where = sources[f"{section}.{next(iter(raw[section]))}"] if raw[section] else "config"
            raise ConfigError(
                f"unknown config section {section!r} (from {where}); known sections: "
                f"{', '.join(sorted(known))}"
            )
    run = build_params(RunSettings, "run", raw.get("run", {}), sources)
    inputs = {}
    for name, value in raw.get("inputs", {}).items():
        if value is None or value == "":
            continue
        if not isinstance(value, str):
            raise ConfigError(
                f"inputs.{name} = {value!r} (from {sources[f'inputs.{name}']}): expected a path"
            )
        inputs[name] = Path(value).expanduser()
    sections = {
        name: build_params(cls or NoParams, name, raw.get(name, {}), sources)
        for name, cls in param_types.items()
    }
    return Config(sections=sections, run=run, inputs=inputs, sources=sources)


def build_params(cls: type, section: str, values: dict[str, Any], sources: dict[str, str]) -> Any:
    """Validate `values` against the dataclass `cls` and build it."""
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    kwargs = {}
    for key, value in values.items():
        where = sources.get(f"{section}.{key}", "config")
        if key not in fields:
            raise ConfigError(
                f"unknown config key {section}.{key} (from {where}); known keys of {section}: "
                f"{', '.join(sorted(fields)) or 'none'}"
            )
        try:
            kwargs[key] = coerce(value, hints[key])
        except TypeError as exc:
            raise ConfigError(f"{section}.{key} = {value!r} (from {where}): {exc}") from None
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        origin = ", ".join(sorted({sources.get(f"{section}.{k}", "config") for k in kwargs}))
        raise ConfigError(
            f"config section {section} (from {origin or 'defaults'}): {exc}"
        ) from None


def type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _from_text(value: Any, kind: type) -> Any:
    """A number written as text read with Python's own parser: YAML 1.1 (PyYAML) reads `1e-3`
    and `1E-3` (no dot) as strings, and people write learning rates that way. Anything float()
    (or int()) accepts is accepted; other text is returned unchanged, for the caller to refuse."""
    if not isinstance(value, str):
        return value
    try:
        return kind(value)
    except ValueError:
        return value


def coerce(value: Any, tp: Any) -> Any:
    """Check `value` (as read from YAML) against the annotation `tp`; convert lists to tuples.

    Raises TypeError with the expected type. Supported: bool, int, float, str, tuple[...],
    dict[K, V] (a mapping: values per file, say), Literal[...], X | None, and unions of these.
    A float takes every spelling float() takes (`1e-3`, `1E-3`, `.001`) of a finite number, an
    int every spelling int() takes, never a float.
    """
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise TypeError(f"expected one of {', '.join(map(repr, choices))}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        mappings = [arg for arg in args if typing.get_origin(arg) is dict]
        if isinstance(value, dict) and len(mappings) == 1:
            return coerce(value, mappings[0])  # its own error names the bad key or value
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(value, arg)
            except TypeError as exc:
                errors.append(str(exc))
        raise TypeError(" or ".join(errors) + (" or null" if type(None) in args else ""))
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise TypeError(f"expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0]) for v in value)
        if len(value) != len(args):
            raise TypeError(f"expected a list of {len(args)} values, got {len(value)}")
        return tuple(coerce(v, a) for v, a in zip(value, args, strict=True))
    if origin is dict:
        key_type, value_type = typing.get_args(tp)
        if not isinstance(value, dict):
            raise TypeError(f"expected a mapping, got {type(value).__name__}")
        out = {}
        for key, item in value.items():
            try:
                out[coerce(key, key_type)] = coerce(item, value_type)
            except TypeError as exc:
                raise TypeError(f"key {key!r}: {exc}") from None
        return out
    if tp is bool:
        if not isinstance(value, bool):
            raise TypeError(f"expected true or false, got {type(value).__name__}")
        return value
    if tp is int:
        # A float is refused even when whole (2.0): an int field counts things, and a value
        # written with a decimal point there is more likely a mix-up of fields than a count.
        value = _from_text(value, int)
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"expected an integer, got {type(value).__name__}")
        return value
    if tp is float:
        value = _from_text(value, float)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TypeError(f"expected a number, got {type(value).__name__}")
        # YAML's .inf and .nan and float()'s "inf" and "nan" are floats, but no setting is a
        # limit that infinity could stand for: a non-finite value is a typo or a broken file
        if not math.isfinite(value):
            raise TypeError(f"expected a finite number, got {value}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise TypeError(f"expected a string, got {type(value).__name__}")
        return value
    raise TypeError(f"unsupported config type {type_name(tp)}")
