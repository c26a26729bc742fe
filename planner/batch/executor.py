"""Where the tasks of a batch run: in this process, or on Dask (``planner.batch.dask_executor``).

An executor runs one picklable function over many items and yields ``(index, result)`` as each
finishes, in completion order; a task that raised, or that the cluster gave up on (it killed
its worker again and again), yields a ``TaskError`` in place of its result and the batch goes
on. Only the client (this process) writes files: the tasks return what is to be written.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from enum import Enum
from typing import Any, Callable, Iterable, Iterator, Protocol

from planner.errors import AtugvError, BadInput, one_line


class TaskErrorKind(str, Enum):
    ERROR = "error"  # the task raised (a bug, or a resource error: MemoryError)
    KILLED_WORKER = "killed_worker"  # its worker died each time it ran it (Dask's allowed failures)
    CANCELLED = "cancelled"  # the batch was stopped (Ctrl-C) before it ran


@dataclass(frozen=True)
class TaskError:
    """A task that gave no result: ``kind`` says why, ``message`` in one line."""

    kind: TaskErrorKind
    message: str


class Executor(Protocol):
    """``workers``: tasks that can run at once; ``shares_files``: the tasks see this machine's
    files (else everything a task reads travels with it)."""

    workers: int
    shares_files: bool
    where: str  # for the summary: "this process", "LocalCluster of 2 workers", "tcp://..."

    def run(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[tuple[int, Any]]: ...

    def close(self) -> None: ...


def error_of(exc: BaseException) -> TaskError:
    """A task's exception as a ``TaskError`` (typed errors keep their message)."""
    if isinstance(exc, AtugvError):
        return TaskError(TaskErrorKind.ERROR, one_line(str(exc)))
    return TaskError(TaskErrorKind.ERROR, one_line(f"{type(exc).__name__}: {exc}"))


class InProcess:
    """Runs the tasks one after the other in this process (``--jobs 1``, or a batch too small to
    pay for starting a cluster)."""

    workers = 1
    shares_files = True
    where = "this process"

    def run(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        for k, item in enumerate(items):
            try:
                result = fn(item)
            except Exception as exc:  # a task's failure is its own, the batch goes on
                result = error_of(exc)
            yield k, result

    def close(self) -> None:
        pass

    def __enter__(self) -> "InProcess":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def cpu_count() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def check_jobs(jobs: int | None) -> int | None:
    if jobs is not None and (isinstance(jobs, bool) or jobs < 1):
        raise BadInput(f"--jobs: must be >= 1, got {jobs}")
    return jobs


__all__ = ["Executor", "InProcess", "TaskError", "TaskErrorKind", "check_jobs", "cpu_count", "error_of"]
