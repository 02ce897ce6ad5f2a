import logging
import os

import pytest

# OpenMP threads that wait passively, set before any test imports torch. `dlpose` itself leaves
# the policy to OpenMP (pipeline/cli.py main: on free cores it is the fast one), but tests run
# small models beside a developer's other work, where a busy core made a spinning two-thread
# inference three times slower than a passive one (a Mask R-CNN validation, 2.15 s / 0.70 s).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def pytest_collection_modifyitems(items):
    """The end-to-end tests first: they are half the suite's time in one file (one module
    fixture, the tiny demo run), so under `make test`'s two workers the other worker runs the
    rest beside them, not after them."""
    items.sort(key=lambda item: item.path.name != "test_end_to_end.py")  # a stable sort


@pytest.fixture
def toy_registry(monkeypatch):
    """Point the engine at the test-only stages of tests/pipeline/toy_stages.py."""
    monkeypatch.setenv("DLPOSE_REGISTRY", "tests.pipeline.toy_stages")


@pytest.fixture(scope="session")
def dask_scheduler():
    """A LocalCluster of 2 worker processes (1 thread each, under nannies, as `dlpose cluster
    local` starts them) for the session;
    yields its scheduler's address. Spawned workers get this process's sys.path, so they import
    the test-only stages as the driver does."""
    from pipeline.dask_executor import new_local_cluster

    cluster = new_local_cluster(2)
    yield cluster.scheduler_address
    cluster.close()


@pytest.fixture(autouse=True)
def _drop_cli_log_handlers():
    """`dlpose` (cli.main) sets up logging to the stderr of the moment, which pytest closes
    after the test; later records (the in-process Dask scheduler logs from its own thread)
    would then fail on the closed stream. Remove the handlers a test's CLI calls added."""
    root = logging.getLogger()
    before, level = list(root.handlers), root.level
    yield
    for handler in list(root.handlers):
        if type(handler) is logging.StreamHandler and handler not in before:
            root.removeHandler(handler)
    root.setLevel(level)
