"""What the planner service runs on a Dask worker (``atugv serve --scheduler``): the solve of
one query, reported as it starts, and the warm-up of a worker.

A worker holds one ``planner.api.Planner`` (``runtime.service.worker.load_planner``), loaded
once per worker process: by ``ServicePlugin`` as the worker joins (or restarts), else by its
first task. One solve at a time per worker process (``_SOLVE_LOCK``): a CasADi solver is never
called from two threads, so a worker with several threads runs the service's solves one after
another (give the service's workers ``--nthreads 1``). Start reports go to the service as Dask
events on ``TOPIC`` (``Worker.log_event``): ``{"kind", "service", "token", "worker", "pid"}``.
"""

from __future__ import annotations

import asyncio
import os
import threading
from typing import Any, Callable

from distributed.diagnostics.plugin import WorkerPlugin

from runtime.service.worker import _WORKER, load_planner

TOPIC = "atugv-service"
PLUGIN_NAME = "atugv-service"
_LOAD_LOCK = threading.Lock()
_SOLVE_LOCK = threading.Lock()


def ensure_loaded() -> None:
    """Load this worker's planner unless it already has one."""
    with _LOAD_LOCK:
        if "planner" not in _WORKER:
            from planner.threads import pin_environment

            pin_environment()
            load_planner()


class ServicePlugin(WorkerPlugin):
    """Loads the planner in every worker as it joins (outside its event loop)."""

    idempotent = True  # one registration serves every service on the cluster

    async def setup(self, worker: Any) -> None:
        await asyncio.get_running_loop().run_in_executor(None, ensure_loaded)


def _report(kind: str, service: str, token: int) -> None:
    from distributed import get_worker

    worker = get_worker()
    worker.log_event(TOPIC, {"kind": kind, "service": service, "token": token, "worker": worker.address, "pid": os.getpid()})


def warm(service: str) -> int:
    """The warm-up task of one worker: loads its planner, reports; its pid."""
    ensure_loaded()
    _report("warm", service, 0)
    return os.getpid()


def run_solve(service: str, token: int, fn: Callable[..., tuple[str, bytes]], args: tuple[Any, ...],
              time_limit_s: float, client_deadline: float | None, max_reply_bytes: int) -> tuple[str, bytes]:
    """One query's job (``runtime.service.worker.WorkerJob``) on this worker: reported to
    ``service`` under ``token`` once it holds the worker's solver, then run; (plan id, plan
    bytes) or the job's typed error."""
    ensure_loaded()
    with _SOLVE_LOCK:
        _report("started", service, token)
        return fn(*args, None, time_limit_s, client_deadline, max_reply_bytes)


__all__ = ["PLUGIN_NAME", "TOPIC", "ServicePlugin", "ensure_loaded", "run_solve", "warm"]
