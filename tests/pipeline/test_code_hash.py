"""What makes a stage's code hash change: the source of the modules of its package it imports,
wherever the import is written, and nothing else. On a throwaway package built per test."""

from __future__ import annotations

import importlib
import os
import sys
import uuid
from pathlib import Path

import pytest

from pipeline.manifest import code_hash, code_modules
from pipeline.stage import Stage

STAGE_MODULE = """\
import numpy
from pipeline.errors import DlposeError
from {pkg}.consts import LIMIT
from .helpers import double
from .sub.deep import deep


def run(ctx):
    from {pkg} import lazy

    if lazy.value() > LIMIT:
        raise DlposeError(str(numpy.zeros(double(deep()))))
"""

FILES = {
    "__init__.py": '"""The root package."""\n',
    "registry.py": "from {pkg} import stage_mod\n\nSTAGES = (stage_mod,)\n",
    "stage_mod.py": STAGE_MODULE,
    "consts.py": "LIMIT = 3\n",
    "helpers.py": "def double(x):\n    return 2 * x\n",
    "lazy.py": "def value():\n    return 1\n",
    "unrelated.py": "def other():\n    return 0\n",
    "sub/__init__.py": "SUB = 1\n",
    "sub/deep.py": "def deep():\n    return 1\n",
}


@pytest.fixture
def toy(tmp_path, monkeypatch):
    """A package `toypkg_<unique>` on sys.path; yields (its folder, the Stage of stage_mod)."""
    pkg = f"toypkg_{uuid.uuid4().hex[:12]}"
    root = tmp_path / pkg
    for relative, text in FILES.items():
        path = root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text.format(pkg=pkg))
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    module = importlib.import_module(f"{pkg}.stage_mod")
    yield root, Stage(name="toy", run=module.run)
    for name in [m for m in sys.modules if m == pkg or m.startswith(pkg + ".")]:
        del sys.modules[name]


def edit(path: Path, extra: str = "\n# edited\n") -> None:
    """Change a source file so that its size and mtime both change."""
    before = path.stat().st_mtime_ns
    path.write_text(path.read_text() + extra)
    os.utime(path, ns=(before + 2_000_000_000, before + 2_000_000_000))


def test_an_import_inside_a_function_is_followed(toy):
    root, stage = toy
    pkg = root.name
    assert f"{pkg}.lazy" in code_modules(stage)
    assert f"{pkg}.lazy" not in sys.modules  # found in the source, not imported
    before = code_hash(stage)
    edit(root / "lazy.py")
    assert code_hash(stage) != before


def test_a_constant_imported_by_name_counts(toy):
    root, stage = toy
    assert f"{root.name}.consts" in code_modules(stage)
    before = code_hash(stage)
    (root / "consts.py").write_text("LIMIT = 30\n")
    os.utime(root / "consts.py", ns=(2_000_000_000_000_000_000,) * 2)
    assert code_hash(stage) != before


@pytest.mark.parametrize("relative", ["helpers.py", "sub/__init__.py", "sub/deep.py"])
def test_relative_imports_and_subpackage_inits_are_followed(toy, relative):
    root, stage = toy
    pkg = root.name
    assert {f"{pkg}.helpers", f"{pkg}.sub", f"{pkg}.sub.deep"} <= set(code_modules(stage))
    before = code_hash(stage)
    edit(root / relative)
    assert code_hash(stage) != before


@pytest.mark.parametrize("relative", ["unrelated.py", "__init__.py", "registry.py"])
def test_other_modules_root_init_and_registry_do_not_count(toy, relative):
    root, stage = toy
    pkg = root.name
    modules = code_modules(stage)
    assert pkg not in modules and f"{pkg}.registry" not in modules
    assert f"{pkg}.unrelated" not in modules
    before = code_hash(stage)
    edit(root / relative, extra="\nfrom . import unrelated  # a new stage listed\n")
    assert code_hash(stage) == before


def test_other_packages_are_not_in_code_modules(toy):
    root, stage = toy
    pkg = root.name
    modules = code_modules(stage)
    assert all(m.startswith(pkg + ".") for m in modules), modules
    assert modules == sorted(
        f"{pkg}.{m}" for m in ("stage_mod", "consts", "helpers", "lazy", "sub", "sub.deep")
    )
