"""Short tasks on worker processes forked from this one (``atugv verify DIR --jobs N``).

A verification takes ~15 ms; an embedded Dask ``LocalCluster`` costs ~1.5 s to start and each
of its worker processes ~1.5 s of CPU importing ``distributed`` and the verifier, the time of
~200 verifications (bench/RESULTS.md "Fleet scale"), so on two cores ``--jobs 2`` was slower
than ``--jobs 1``. Forked workers start with everything this process has imported, in
milliseconds. Only for tasks that hold no lock, thread or session across the fork: the
verifier's (numpy with BLAS pinned to one thread, msgspec, shapely); never in a process that
has opened a Zenoh session or started threads (the pool forks all its workers before its
own manager thread starts). A worker that dies fails the tasks not yet finished
(``KILLED_WORKER``), never the batch.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterable, Iterator

from planner.batch.executor import TaskError, TaskErrorKind, error_of
from planner.settings import BatchSettings


class ForkPool:
    """``workers`` forked processes; ``in_flight_per_worker`` tasks handed out ahead per worker."""

    shares_files = True

    def __init__(self, workers: int, settings: BatchSettings = BatchSettings()) -> None:
        self.workers = workers
        self.where = f"{workers} forked worker processes"
        self._limit = max(1, workers * settings.in_flight_per_worker)
        self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork"))

    def run(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        """``(index, result or TaskError)`` of ``fn`` over ``items``, in completion order."""
        source = enumerate(items)
        pending: dict[Future[Any], int] = {}
        broken = ""

        def feed() -> None:
            while not broken and len(pending) < self._limit:
                try:
                    k, item = next(source)
                except StopIteration:
                    return
                pending[self._pool.submit(fn, item)] = k

        try:
            feed()
        except BrokenProcessPool as exc:
            broken = str(exc) or "a worker process died"
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    k = pending.pop(fut)
                    yield k, _outcome(fut)
                    if isinstance(fut.exception(), BrokenProcessPool):
                        broken = str(fut.exception()) or "a worker process died"
                try:
                    feed()
                except BrokenProcessPool as exc:
                    broken = str(exc) or "a worker process died"
            if broken:  # the tasks never handed out: failed, named, the batch goes on
                for k, _ in source:
                    yield k, TaskError(TaskErrorKind.KILLED_WORKER, f"not run: a worker process died ({broken})")
        finally:
            for fut in pending:
                fut.cancel()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> "ForkPool":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _outcome(fut: Future[Any]) -> Any:
    exc = fut.exception()
    if exc is None:
        return fut.result()
    if isinstance(exc, BrokenProcessPool):
        return TaskError(TaskErrorKind.KILLED_WORKER, f"its worker process died ({exc or 'killed'})")
    return error_of(exc)


__all__ = ["ForkPool"]
