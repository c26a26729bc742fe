"""The fork pool of ``atugv verify --jobs N``: results from other processes, a task's error
and a dying worker each fail only what they must."""

from __future__ import annotations

import os

from planner.batch.executor import TaskError, TaskErrorKind
from planner.batch.fork_pool import ForkPool


def pid_of(item: object) -> int:
    return os.getpid()


def fail_on_b(item: str) -> str:
    if item == "b":
        raise ValueError("no b")
    return item.upper()


def die_on_x(item: str) -> str:
    if item == "x":
        os._exit(3)  # the worker process dies, as a segfault in a native library would
    return item


def test_tasks_run_in_forked_workers_and_every_index_comes_back():
    with ForkPool(2) as ex:
        results = dict(ex.run(pid_of, range(40)))
    assert sorted(results) == list(range(40))
    assert os.getpid() not in results.values()


def test_a_task_that_raises_fails_alone():
    with ForkPool(2) as ex:
        results = dict(ex.run(fail_on_b, ["a", "b", "c"]))
    assert results[0] == "A" and results[2] == "C"
    assert isinstance(results[1], TaskError) and results[1].kind is TaskErrorKind.ERROR
    assert "ValueError: no b" in results[1].message


def test_a_dying_worker_fails_the_unfinished_tasks_and_the_batch_ends():
    items = ["a"] * 5 + ["x"] + ["a"] * 30
    with ForkPool(2) as ex:
        results = dict(ex.run(die_on_x, items))
    assert sorted(results) == list(range(len(items)))
    assert isinstance(results[5], TaskError) and results[5].kind is TaskErrorKind.KILLED_WORKER
    assert all(r == "a" or (isinstance(r, TaskError) and r.kind is TaskErrorKind.KILLED_WORKER) for r in results.values())
