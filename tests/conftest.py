import pytest


@pytest.fixture
def toy_registry(monkeypatch):
    """Point the engine at the test-only stages of tests/pipeline/toy_stages.py."""
    monkeypatch.setenv("DLPOSE_REGISTRY", "tests.pipeline.toy_stages")
