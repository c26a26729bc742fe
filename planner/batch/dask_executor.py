"""Batches on Dask distributed: an embedded ``LocalCluster`` or an existing scheduler.

The client (this process) hands tasks to the scheduler a few at a time (``in_flight_per_worker``
per worker thread) and takes the results back as they finish; it alone writes plans and
reports. A worker that dies mid-batch loses nothing: the scheduler runs its tasks again
elsewhere; a task that killed ``allowed-failures`` workers is given up (``KilledWorker``) and
reported as failed, the batch goes on. The embedded cluster listens on 127.0.0.1 only, one
thread per worker process (the planner is single-threaded: BLAS/OpenMP pinned to one thread).
A scheduler beyond loopback is reached only over TLS (``tls://``) or with ``insecure``
(``planner.batch.address``).
"""

from __future__ import annotations

import logging
import os
import signal
from typing import Any, Callable, Iterable, Iterator

from planner.batch.address import TlsFiles, check_scheduler_address
from planner.batch.executor import TaskError, TaskErrorKind, error_of
from planner.errors import BadInput, one_line
from planner.settings import BatchSettings

# what the worker processes inherit (the nanny sets them before the worker starts)
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
# the embedded cluster's settings: nothing that wakes a worker's event loop tens of times a second
# beside the solver's thread (the statistical profiler every 10 ms, the loop's own tick every
# 20 ms, memory and system monitors: a door plan took 2.1 s on a worker with them, 0.7 s without);
# by default one task at a time on a worker (a task that kills it takes no other's attempt with it)
WORKER_CONFIG = {"distributed.worker.profile.enabled": False, "distributed.admin.tick.interval": "1s",
                 "distributed.worker.memory.monitor-interval": "1s", "distributed.admin.system-monitor.interval": "5s"}
SATURATION_ONE = 1.0
SATURATION_SHORT = 2.0  # short tasks that cannot crash (verification): the next waits on the worker, no idle round trip


class DaskExecutor:
    """Tasks on a Dask cluster; use ``local`` or ``connect``, then as a context manager."""

    def __init__(self, client: Any, cluster: Any, where: str, shares_files: bool, settings: BatchSettings) -> None:
        self.client = client
        self.cluster = cluster
        self.where = where
        self.shares_files = shares_files
        self.settings = settings

    @classmethod
    def local(cls, workers: int, settings: BatchSettings = BatchSettings(), saturation: float = SATURATION_ONE) -> "DaskExecutor":
        """An embedded ``LocalCluster`` of ``workers`` processes on 127.0.0.1 (no dashboard);
        ``saturation``: tasks handed to a worker per thread (Dask's ``worker-saturation``)."""
        import dask
        from distributed import Client, LocalCluster

        with dask.config.set({"distributed.scheduler.allowed-failures": settings.allowed_failures,
                              "distributed.scheduler.worker-saturation": saturation, **WORKER_CONFIG}):
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address="127.0.0.1:0", worker_dashboard_address=None, silence_logs=logging.ERROR,
                                   env=dict(WORKER_ENV))
            try:
                client = Client(cluster, set_as_default=False)
            except BaseException:
                cluster.close()
                raise
        return cls(client, cluster, f"LocalCluster of {workers} worker processes", True, settings)

    @classmethod
    def connect(cls, address: str, *, tls: TlsFiles | None = None, insecure: bool = False,
                settings: BatchSettings = BatchSettings()) -> "DaskExecutor":
        """The scheduler at ``address`` (``tcp://HOST:PORT`` on loopback, ``tls://HOST:PORT``
        with ``tls``, or beyond loopback over tcp with ``insecure``). Its workers need not see
        this machine's files: everything a task reads travels with it."""
        from distributed import Client

        security = check_scheduler_address(address, tls, insecure)
        try:
            client = Client(address, security=security, timeout=settings.connect_timeout_s, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise BadInput(f"--scheduler: cannot reach {address} within {settings.connect_timeout_s:g} s: {one_line(str(exc))}") from None
        try:
            client.wait_for_workers(1, timeout=settings.worker_wait_s)
        except (OSError, TimeoutError):
            client.close()
            raise BadInput(f"--scheduler: {address} has no worker (none joined within {settings.worker_wait_s:g} s)") from None
        return cls(client, None, f"scheduler {address}", False, settings)

    @property
    def workers(self) -> int:
        return max(1, sum(self.client.nthreads().values()))

    def run(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        """``(index, result or TaskError)`` of ``fn`` over ``items``, in completion order."""
        from distributed import as_completed

        source = enumerate(items)
        index: dict[str, int] = {}
        pending = as_completed(loop=self.client.loop, with_results=False)
        limit = max(1, self.workers * self.settings.in_flight_per_worker)

        def feed() -> None:
            while pending.count() < limit:
                try:
                    k, item = next(source)
                except StopIteration:
                    return
                fut = self.client.submit(fn, item, pure=False)
                index[fut.key] = k
                pending.add(fut)

        feed()
        try:
            while not pending.is_empty():
                fut = next(pending)
                k = index.pop(fut.key)
                yield k, _outcome(fut)
                fut.release()
                feed()
        finally:
            rest = list(pending.futures)
            if rest:
                self.client.cancel(rest)

    def close(self) -> None:
        """Disconnect; an embedded cluster is stopped, and a worker process that did not stop
        within ``close_timeout_s`` (a loaded machine) is killed: the batch's results stand."""
        pids = [pid for n in (self.cluster.workers.values() if self.cluster is not None else ()) if (pid := getattr(n, "pid", None))]
        try:
            self.client.close(timeout=self.settings.close_timeout_s)
        except Exception as exc:  # the results are in: a slow goodbye does not fail the batch
            _warn(f"closing the Dask client: {type(exc).__name__}: {one_line(str(exc))}")
        if self.cluster is None:
            return
        try:
            self.cluster.close(timeout=self.settings.close_timeout_s)
        except Exception as exc:
            _warn(f"stopping the embedded Dask cluster: {type(exc).__name__}: {one_line(str(exc))}; its workers are killed")
            for pid in pids:  # our own worker processes, by pid (still ours: not yet reaped)
                try:
                    os.kill(pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass

    def __enter__(self) -> "DaskExecutor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _warn(text: str) -> None:
    import sys

    print(f"atugv: warning: {text}", file=sys.stderr, flush=True)


def _outcome(fut: Any) -> Any:
    from distributed.scheduler import KilledWorker

    try:
        return fut.result()
    except KilledWorker as exc:
        return TaskError(TaskErrorKind.KILLED_WORKER, f"the task killed its worker each time it ran ({one_line(str(exc))[:200]}); given up")
    except Exception as exc:  # raised inside the task: its failure alone
        return error_of(exc)


__all__ = ["DaskExecutor", "WORKER_ENV"]

