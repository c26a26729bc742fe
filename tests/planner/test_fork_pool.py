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


def die_once(item: str, flag: str) -> str:
    """Dies the first time it sees "x" (the flag file marks that it did), then answers."""
    if item == "x" and not os.path.exists(flag):
        open(flag, "w").close()
        os._exit(3)
    return item


def test_a_task_that_kills_its_worker_every_time_is_given_up_and_the_rest_verified():
    """The dying task is given up after allowed_failures + 1 deaths alone; every other task, the
    ones in flight beside it included, is run again on a new pool and answered."""
    items = ["a"] * 5 + ["x"] + ["a"] * 30
    with ForkPool(2) as ex:
        results = dict(ex.run(die_on_x, items))
        restarts = ex.restarts
    assert sorted(results) == list(range(len(items)))
    assert isinstance(results[5], TaskError) and results[5].kind is TaskErrorKind.KILLED_WORKER
    # one death among others (nobody charged), then three alone (the default allowed_failures 2)
    assert "3 times" in results[5].message and restarts == 4
    assert all(r == "a" for k, r in results.items() if k != 5)


def test_a_worker_killed_once_loses_nothing(tmp_path):
    from functools import partial

    items = ["a"] * 5 + ["x"] + ["a"] * 30
    with ForkPool(2) as ex:
        results = dict(ex.run(partial(die_once, flag=str(tmp_path / "died")), items))
        restarts = ex.restarts
    assert results == dict(enumerate(items)) and restarts == 1
