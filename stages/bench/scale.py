"""`make bench` figures of the executors: downsample + clips on the local executor and on a
Dask LocalCluster, at 1 and 2 workers, in the same process.

The videos are simulated once (6 larvae x 30 s, 256 x 256 px, 100 FPS MJPG); then each setting
runs ingest -> downsample -> clips on them through the engine, in a fresh work folder, as
`dlpose run` does (the Dask runs include the executor's checks before work). The wall time
of a setting is the best of two runs (the machine is shared); items are videos x 2 per-video
stages. The Dask clusters (pipeline.dask_executor.new_local_cluster: 1 thread a worker, no
malloc trimming) are started before their timings (a lab's cluster runs already).

scale.items_per_s_{local,dask}_{1,2}: items per second; scale.dask_overhead_ratio: Dask's wall
time over the local executor's at 2 workers (goal <= 1.15), scale.dask_overhead_ratio_1w the
same at 1 worker.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from pipeline import dag, registry
from pipeline.config import load_config
from pipeline.dask_executor import DaskExecutor, new_local_cluster
from pipeline.runner import Executor, LocalExecutor, Runner
from pipeline.workdir import Workdir

VIDEOS = 6
PER_VIDEO_STAGES = ("downsample", "clips")
SIMULATE = ("simulate.larvae=6", "simulate.seconds=30", "simulate.size=[256, 256]")
REPEATS = 2


def _runner(root: Path, sets: tuple[str, ...], executor: Executor) -> Runner:
    reg = registry.load("stages.registry")
    config = load_config(reg.param_types(), sets=(*sets, "run.device=cpu"))
    graph = dag.build_graph(reg.stages, bound=config.inputs)
    quiet = lambda text: None  # noqa: E731 (the runner's echo)
    return Runner(graph, config, Workdir(root), show_progress=False, echo=quiet, executor=executor)


def _run(runner: Runner, targets: list[str]) -> float:
    """One run as `dlpose run` makes it; its wall time in seconds."""
    started = time.perf_counter()
    plan = runner.plan(targets, None)
    runner.workdir.open()
    try:
        runner.executor.start(runner, plan)
        ok = runner.run(plan, set())
    finally:
        runner.executor.close()
        runner.workdir.close()
    if not ok:
        raise RuntimeError(f"the benchmark's run of {targets} in {runner.workdir.root} failed")
    return time.perf_counter() - started


def _best_wall_s(tmp: Path, name: str, videos: Path, make_executor) -> float:
    walls = []
    for attempt in range(REPEATS):
        runner = _runner(tmp / f"{name}-{attempt}", (f"inputs.videos={videos}",), make_executor())
        walls.append(_run(runner, ["clips"]))
    return min(walls)


def benchmark() -> dict[str, float]:
    results: dict[str, float] = {}
    items = VIDEOS * len(PER_VIDEO_STAGES)
    with tempfile.TemporaryDirectory(prefix="dlpose-bench-scale-") as tmp:
        tmp = Path(tmp)
        _run(_runner(tmp / "source", SIMULATE, LocalExecutor(2)), ["simulate"])
        videos = tmp / "source" / "videos"
        walls = {}
        for workers in (1, 2):
            walls[f"local_{workers}"] = _best_wall_s(
                tmp, f"local{workers}", videos, lambda w=workers: LocalExecutor(w)
            )
            with new_local_cluster(workers) as cluster:
                address = cluster.scheduler_address
                walls[f"dask_{workers}"] = _best_wall_s(
                    tmp, f"dask{workers}", videos, lambda a=address: DaskExecutor(a)
                )
    for name, wall in walls.items():
        results[f"scale.items_per_s_{name}"] = items / wall
    results["scale.dask_overhead_ratio"] = walls["dask_2"] / walls["local_2"]
    results["scale.dask_overhead_ratio_1w"] = walls["dask_1"] / walls["local_1"]
    return results
