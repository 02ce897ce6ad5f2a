"""The shape of the stages package: no import circle, few floors, no stage importing another
stage, and the few imports written inside functions each saying why."""

from __future__ import annotations

import ast
import functools
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline import manifest, registry
from pipeline.stage import Stage

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "stages"
#: The registry lists every stage and so sits above them all; it is not a floor of the house.
REGISTRY = "stages.registry"
MAX_FLOORS = 8
MAX_LAZY_IMPORTS = 5


def module_names() -> list[str]:
    names = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def import_graph() -> dict[str, list[str]]:
    return {name: manifest.imported_modules(name) for name in module_names() if name != REGISTRY}


def floors(graph: dict[str, list[str]]) -> dict[str, int]:
    """Each module's floor: 0 for one that imports no module of the package, else one above
    the highest module it imports (RecursionError on a circle)."""

    @functools.cache
    def floor(name: str) -> int:
        below = [floor(m) for m in graph.get(name, []) if m != name]
        return 1 + max(below) if below else 0

    return {name: floor(name) for name in graph}


def circles(graph: dict[str, list[str]]) -> list[list[str]]:
    """Strongly connected groups of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, []):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def lazy_imports() -> list[tuple[str, int, str, str]]:
    """(file, line, module, the comment above it) of each import of a project module written
    inside a function."""
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        source = path.read_text()
        lines = source.splitlines()
        for node in ast.walk(ast.parse(source)):
            if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            for inner in ast.walk(node):
                if isinstance(inner, ast.ImportFrom) and inner.level == 0 and inner.module:
                    modules = [inner.module]
                elif isinstance(inner, ast.Import):
                    modules = [alias.name for alias in inner.names]
                else:
                    continue
                for module in modules:
                    if module.split(".")[0] in ("stages", "pipeline"):
                        above = lines[inner.lineno - 2].strip()
                        comment = above[1:].strip() if above.startswith("#") else ""
                        out.append((str(path.relative_to(ROOT)), inner.lineno, module, comment))
    return out


def test_the_stages_package_has_no_import_circle_and_at_most_eight_floors():
    graph = import_graph()
    assert circles(graph) == []
    levels = floors(graph)
    assert max(levels.values()) + 1 <= MAX_FLOORS, sorted(levels.items(), key=lambda kv: kv[1])


def test_no_stage_imports_another_stage():
    assert manifest.cross_stage_imports(registry.load(REGISTRY).stages) == []


def test_imports_inside_functions_are_few_and_each_says_why():
    lazy = lazy_imports()
    assert len(lazy) <= MAX_LAZY_IMPORTS, lazy
    assert [entry for entry in lazy if not entry[3]] == []  # each with its reason above it


def test_a_stage_that_imports_another_stage_is_named_with_it(tmp_path, monkeypatch):
    package = tmp_path / "house_toy"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "first.py").write_text("def run(ctx):\n    pass\n")
    (package / "second.py").write_text(
        "def run(ctx):\n    from house_toy.first import run as first_run\n\n    first_run(ctx)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "house_toy", raising=False)
    from house_toy import first, second

    stages = [
        Stage("first", first.run, outputs=("a",)),
        Stage("second", second.run, inputs=("a",), outputs=("b",)),
    ]
    assert manifest.cross_stage_imports(stages) == [
        "stage second (house_toy.second) imports house_toy.first, the module of stage first"
    ]


@pytest.mark.parametrize("name", ["stages.formats.crops", "stages.common.skeleton"])
def test_the_ground_floors_import_no_step(name):
    # formats and common helpers sit below every step: they import no step's module
    steps = ("video", "annotation", "segmentation", "keypoints", "refinement", "dataset")
    assert not [m for m in manifest.imported_modules(name) if m.split(".")[1] in steps]


def test_the_registry_imports_no_detector_library():
    # Every `dlpose` command starts by importing the registry; torchvision brings torch._dynamo
    # with it (1.5 s of a 2-core CPU's start): only building a Mask R-CNN may import it.
    code = "import sys, stages.registry; print([m for m in sys.modules if 'torchvision' in m])"
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"
