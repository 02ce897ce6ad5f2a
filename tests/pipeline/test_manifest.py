"""What counts as a stage's code: its module and the package modules it uses, transitively."""

from pipeline.manifest import code_modules
from stages.annotation import import_annotations
from stages.dataset import smooth, windows
from stages.keypoints import train


def test_code_modules_follow_imports_within_the_package():
    modules = code_modules(windows.STAGE)
    # windows uses the smoothing filters, which use the skeleton: an edit to either reruns it,
    # as does one of the package __init__ its imports run
    assert {
        "stages.dataset",
        "stages.dataset.windows",
        "stages.dataset.filters",
        "stages.common.skeleton",
        "stages.formats.posetable",
    } <= set(modules)
    # the registry and the root package, another stage's module and other packages' modules
    # do not count
    assert not {"stages", "stages.registry", "stages.dataset.smooth"} & set(modules)
    assert not any(m.startswith(("numpy", "pipeline")) for m in modules)
    assert "stages.dataset.windows" not in code_modules(smooth.STAGE)


def test_the_imports_that_escaped_the_old_code_hash_count():
    # the two kinds the globals-based hash missed: a module used only inside a function
    # (train-keypoints' pretrained weights) and one that gives plain values by name
    # (import-annotations' COORD_COLUMNS)
    assert "stages.formats.pretrained" in code_modules(train.STAGE)
    assert "stages.formats.posetable" in code_modules(import_annotations.STAGE)
