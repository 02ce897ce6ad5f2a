import pytest


@pytest.fixture
def toy_registry(monkeypatch):
    """Point the engine at the test-only stages of tests/pipeline/toy_stages.py."""
    monkeypatch.setenv("DLPOSE_REGISTRY", "tests.pipeline.toy_stages")


@pytest.fixture(scope="session")
def dask_scheduler():
    """A LocalCluster of 2 worker processes (1 thread each, under nannies) for the session;
    yields its scheduler's address. Spawned workers get this process's sys.path, so they import
    the test-only stages as the driver does."""
    from dask.distributed import LocalCluster

    cluster = LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    )
    yield cluster.scheduler_address
    cluster.close()
