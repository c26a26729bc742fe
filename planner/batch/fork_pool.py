"""Short tasks on worker processes forked from this one (``atugv verify DIR --jobs N``).

A verification takes ~15 ms; an embedded Dask ``LocalCluster`` costs ~1.5 s to start and each
of its worker processes ~1.5 s of CPU importing ``distributed`` and the verifier, the time of
~200 verifications (bench/RESULTS.md "Fleet scale"), so on two cores ``--jobs 2`` was slower
than ``--jobs 1``. Forked workers start with everything this process has imported, in
milliseconds. Only for tasks that hold no lock, thread or session across the fork: the
verifier's (numpy with BLAS pinned to one thread, msgspec, shapely); never in a process that
has opened a Zenoh session or started threads (the pool forks all its workers before its
own manager thread starts). A worker that dies costs its unfinished tasks a re-run, one at a
time, on a pool forked anew; a task that kills its worker ``allowed_failures`` + 1 times alone
is reported as ``KILLED_WORKER``, never the batch.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterable, Iterator

from planner.batch.executor import TaskError, TaskErrorKind, error_of
from planner.settings import BatchSettings


class ForkPool:
    """``workers`` forked processes; ``in_flight_per_worker`` tasks handed out ahead per worker.
    When a worker dies the pool is forked anew and the tasks it had not finished run again, as
    Dask reschedules them: one at a time, so that a death is charged to the task that caused it;
    a task that killed its worker ``allowed_failures`` + 1 times alone is given up
    (``KILLED_WORKER``), the others go on."""

    shares_files = True

    def __init__(self, workers: int, settings: BatchSettings = BatchSettings()) -> None:
        self.workers = workers
        self.where = f"{workers} forked worker processes"
        self._limit = max(1, workers * settings.in_flight_per_worker)
        self._allowed = settings.allowed_failures
        self.restarts = 0  # pools forked anew after a worker died
        self._pool = self._fork()

    def _fork(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=self.workers, mp_context=multiprocessing.get_context("fork"))

    def run(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        """``(index, result or TaskError)`` of ``fn`` over ``items``, in completion order."""
        source = enumerate(items)
        suspects: list[tuple[int, Any]] = []  # unfinished at a worker's death: run again, alone
        deaths: dict[int, int] = {}  # index -> deaths of its worker while it ran alone
        pending: dict[Future[Any], tuple[int, Any]] = {}
        solo = False  # the one pending task is a suspect run alone: a death now is its own
        broken = False  # a submission found the pool broken

        def submit(k: int, item: Any) -> bool:
            nonlocal broken
            try:
                pending[self._pool.submit(fn, item)] = (k, item)
                return True
            except BrokenProcessPool:  # never started: run again, not charged
                suspects.insert(0, (k, item))
                broken = True
                return False

        def feed() -> None:
            nonlocal solo
            if suspects:  # one at a time, nothing beside it
                if not pending:
                    solo = True
                    submit(*suspects.pop(0))
                return
            solo = False
            while len(pending) < self._limit:
                try:
                    k, item = next(source)
                except StopIteration:
                    return
                if not submit(k, item):
                    return

        try:
            while True:
                feed()
                if broken:  # every pending task ends (done, or failed by the broken pool) first
                    wait(pending)
                    broken = False
                    yield from self._after_death(pending, suspects, deaths, solo)
                    continue
                if not pending:
                    return
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                if any(isinstance(f.exception(), BrokenProcessPool) for f in done):
                    yield from self._after_death(pending, suspects, deaths, solo)
                    continue
                for fut in done:
                    k, _ = pending.pop(fut)
                    yield k, _outcome(fut)
        finally:
            for fut in pending:
                fut.cancel()

    def _after_death(self, pending: dict[Future[Any], tuple[int, Any]], suspects: list[tuple[int, Any]],
                     deaths: dict[int, int], alone: bool) -> Iterator[tuple[int, Any]]:
        """A worker died: the finished tasks' results; the unfinished ones to run again alone (a
        task that ran alone, ``alone``, is charged the death, and given up after too many); a new pool.
        (A death among others is charged to nobody: the pool may even have broken before the
        other tasks were handed out, leaving the culprit the only one pending.)"""
        for fut, (k, item) in list(pending.items()):
            if fut.done() and not isinstance(fut.exception(), BrokenProcessPool):
                yield k, _outcome(fut)
                continue
            if alone:
                deaths[k] = deaths.get(k, 0) + 1
            if deaths.get(k, 0) > self._allowed:
                yield k, TaskError(TaskErrorKind.KILLED_WORKER,
                                   f"the task killed its worker process {deaths[k]} times, running alone; given up")
            else:
                suspects.append((k, item))
        pending.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._pool = self._fork()
        self.restarts += 1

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
