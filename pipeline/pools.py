"""Process pools that end at once when a run is stopped.

`ProcessPoolExecutor.shutdown()` (and leaving its `with` block) waits for every running task to
finish; on Ctrl-C or SIGTERM (pipeline.cli turns both into KeyboardInterrupt) a run must end
now, its unfinished work discarded. `ended_on_interrupt` is the one way the engine's runner and
a stage's own pool (the simulator's) do that.
"""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager


def end_now(pool: ProcessPoolExecutor) -> None:
    """Terminate the pool's worker processes and shut it down without waiting for their tasks."""
    # concurrent.futures has no public way to end a running task; its processes are this map
    # (CPython 3.8+), and a terminated worker only breaks this pool.
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.terminate()
    manager = getattr(pool, "_executor_manager_thread", None)
    pool.shutdown(wait=False, cancel_futures=True)
    # Wait for the pool's manager thread to see its workers gone and close its wake-up pipe:
    # CPython 3.11's exit hook (concurrent.futures.process._python_exit) wakes that thread
    # without a lock, and a thread closing the pipe at that moment made a run's last line
    # "OSError: [Errno 9] Bad file descriptor" after the interrupted message (seen once in the
    # SIGINT fault test under load; CPython gh-125451 puts a lock there in 3.12+).
    if manager is not None:
        manager.join(timeout=10)


@contextmanager
def ended_on_interrupt(pool: ProcessPoolExecutor) -> Iterator[ProcessPoolExecutor]:
    """`with ended_on_interrupt(ProcessPoolExecutor(...)) as pool:` a pool that is shut down as
    usual when the block ends, and ended at once (end_now) when it ends by an interrupt."""
    try:
        yield pool
    except KeyboardInterrupt:
        end_now(pool)
        raise
    pool.shutdown()
