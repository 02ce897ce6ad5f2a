"""What counts as a stage's code: its module and the package modules it uses, transitively."""

from pipeline.manifest import code_modules
from stages import smooth, windows


def test_code_modules_follow_imports_within_the_package():
    modules = code_modules(windows.STAGE)
    # windows uses smooth, which uses the skeleton: an edit to either reruns windows
    assert {"stages.windows", "stages.smooth", "stages.skeleton", "stages.posetable"} <= set(
        modules
    )
    # the registry (stages/__init__.py) and other packages' modules do not count
    assert "stages" not in modules and not any(m.startswith("numpy") for m in modules)
    assert "stages.windows" not in code_modules(smooth.STAGE)
