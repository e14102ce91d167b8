"""Local worker processes for `labkit reprocess --workers N`: a process pool that outlives a killed worker.

    run_tasks(fn, [args0, args1, ...], workers=2, on_result=lambda i, out: ...)

Each task is `fn(*args)` in one of `workers` processes started fresh (forkserver on Linux, spawn
elsewhere: never a fork of a process that has torch's thread pools running). Results are handed
to `on_result(i, out)` in the calling thread as they arrive, so the caller stays the only writer.
A worker that dies (killed, out of memory) breaks the pool: the tasks without a result are run
again on a new pool, up to `MAX_FRUITLESS_RESTARTS` times in a row without one result arriving
(then a LabkitError says so). An exception raised by a task is raised here, the pool's other
workers stopped. Ctrl-C (KeyboardInterrupt in the caller) stops the workers at once; they ignore
SIGINT themselves, so a terminal's Ctrl-C reaches only the caller, which decides what is kept.

Workers on one machine need no scheduler: beside two busy workers, a Dask LocalCluster's
scheduler, nannies and event loops cost each frame 15-30 % more CPU on a 2-core machine
(BENCHMARKS.md, "Reprocessing"). Dask serves a cluster of machines (`--scheduler`).
"""

from __future__ import annotations

import multiprocessing as mp
import signal
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Sequence

from ..errors import LabkitError

#: Pools started again in a row, after a worker died, without one task's result arriving in between.
MAX_FRUITLESS_RESTARTS = 3


def _context(preload: Sequence[str]):
    """forkserver (Linux: each worker a fork of a clean server that has imported `preload`, so a
    worker starts in milliseconds, not an import of torch), else spawn."""
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(list(preload))  # takes effect when the server starts (the first pool)
        return ctx
    return mp.get_context("spawn")


def start_server(preload: Sequence[str] = ()) -> None:
    """Start the workers' fork server now (where the platform has one), so that its imports of
    `preload` run beside the caller's own preparations rather than before the first task."""
    ctx = _context(preload)
    if ctx.get_start_method() == "forkserver":
        from multiprocessing import forkserver

        forkserver.ensure_running()


def _quiet_worker() -> None:
    """Pool initializer: Ctrl-C is the caller's to handle (it stops the workers)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _stop(pool: ProcessPoolExecutor) -> None:
    """Stop a pool's workers now, running tasks included, and release the pool."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(timeout=5)


def run_tasks(fn: Callable, tasks: Sequence[tuple], workers: int, on_result: Callable[[int, Any], None],
              max_fruitless_restarts: int = MAX_FRUITLESS_RESTARTS, preload: Sequence[str] = ()) -> int:
    """Run `fn(*tasks[i])` for every i on `workers` local processes; `on_result(i, out)` here as
    each result arrives (in completion order). Returns the number of pools started (1 unless a
    worker died). `fn` and the arguments must pickle (a module-level function). `preload`: modules
    the workers' fork server imports once (e.g. "torch"), where the platform forks workers."""
    if workers < 1:
        raise LabkitError(f"workers {workers}: must be at least 1")
    left = dict(enumerate(tasks))
    pools = 0
    fruitless = 0
    while left:
        pools += 1
        pool = ProcessPoolExecutor(max_workers=min(workers, len(left)), mp_context=_context(preload),
                                   initializer=_quiet_worker)
        arrived = 0
        try:
            futures = {pool.submit(fn, *args): i for i, args in left.items()}
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                broken = False
                for fut in sorted(done, key=futures.get):  # every result that arrived is kept
                    if isinstance(fut.exception(), BrokenProcessPool):
                        broken = True
                        continue
                    i = futures[fut]
                    on_result(i, fut.result())  # a task's own exception is raised here
                    del left[i]
                    arrived += 1
                if broken:
                    raise BrokenProcessPool
        except BrokenProcessPool:
            _stop(pool)
            fruitless = 0 if arrived else fruitless + 1
            if fruitless > max_fruitless_restarts:
                raise LabkitError(f"a worker process died {fruitless} times in a row before any task finished "
                                  f"({len(left)} task(s) left undone); the results handed over so far stand") from None
            continue
        except BaseException:
            _stop(pool)
            raise
        pool.shutdown(wait=True)
    return pools
