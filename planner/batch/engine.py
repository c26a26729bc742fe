"""Where a batch runs: in this process, on an embedded LocalCluster, or on a Dask scheduler."""

from __future__ import annotations

from typing import Any

from planner.batch.dask_executor import DaskExecutor
from planner.batch.executor import InProcess, check_jobs, cpu_count
from planner.settings import BatchSettings


def open_executor(tasks: int, *, jobs: int | None, scheduler: str | None = None, tls: Any = None,
                  insecure: bool = False, min_tasks: int | None = None, short_tasks: bool = False,
                  settings: BatchSettings = BatchSettings()) -> Any:
    """The executor for ``tasks`` tasks: on the Dask scheduler at ``scheduler`` when given;
    else in this process when ``jobs`` is 1 or the batch has fewer than ``min_tasks`` tasks
    (starting a cluster would cost more than it saves) or only one; else on an embedded
    ``LocalCluster`` of ``jobs`` workers (default: one per CPU); ``short_tasks`` (verification:
    ~15 ms each, nothing that can crash) on ``jobs`` processes forked from this one instead
    (``ForkPool``: no cluster start-up, which costs the time of ~200 verifications)."""
    check_jobs(jobs)
    if scheduler is not None:
        return DaskExecutor.connect(scheduler, tls=tls, insecure=insecure, settings=settings)
    workers = jobs if jobs is not None else cpu_count()
    threshold = 2 if jobs is not None else max(2, min_tasks or 2)
    if workers <= 1 or tasks < threshold:
        return InProcess()
    if short_tasks:
        from planner.batch.fork_pool import ForkPool

        return ForkPool(min(workers, tasks), settings)
    return DaskExecutor.local(min(workers, tasks), settings=settings)


__all__ = ["open_executor"]
