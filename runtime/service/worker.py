"""The planner service's worker processes: one ``planner.api.Planner`` each, made by the
pool's initializer, and the job they run (``solve_job``). Spawned, never forked; a worker
ignores Ctrl-C (the service stops it), runs under an address-space limit, and exits when its
service dies."""

from __future__ import annotations

import os
import signal
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from planner.errors import Abandoned, BadInput, Infeasible, SolverFailure
from planner.request.parse import CheckedRequest
from planner.verification.report import failed_checks
from runtime.wire import dumps

# The per-process Planner lives in this dict, set by the initializer in each worker process only
# (never used in the service process).

_WORKER: dict[str, Any] = {}


def worker_init(barrier: Any, started: Any = None, memory_mb: int = 0, nice: int = 0) -> None:
    from planner.threads import pin_environment

    pin_environment()
    if hasattr(os, "sched_setscheduler"):  # started by a real-time process (runtime.priority): not in its class
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if nice > 0:  # solves yield the CPU to the real-time processes beside (agents, streamer, ...)
        os.nice(nice)
    # Ctrl-C in the terminal reaches the whole process group: the service shuts the workers
    # down itself, a worker must not die of it mid-solve with a traceback
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if memory_mb > 0:  # a runaway solve fails with MemoryError (a 'failed' reply), not a host OOM
        import resource

        limit = int(memory_mb) << 20
        _, hard = resource.getrlimit(resource.RLIMIT_AS)
        resource.setrlimit(resource.RLIMIT_AS, (limit if hard == resource.RLIM_INFINITY else min(limit, hard), hard))
    _WORKER["memory_mb"] = memory_mb
    load_planner()
    _WORKER["barrier"] = barrier
    _WORKER["started"] = started  # queue of (token, pid): a solve has started in this worker
    _exit_with_parent()


def load_planner() -> None:
    """This process's ``Planner`` (its solver cache), and what every job needs imported while
    the workers warm up, not in a fresh worker's first job."""
    from planner.api import Planner

    _WORKER["planner"] = Planner()
    import planner.request.feasibility  # noqa: F401
    import planner.verification  # noqa: F401
    _WORKER["verify"] = None  # the independent verifier (tests may put a stand-in here)


def _exit_with_parent(period_s: float = 0.5) -> None:
    """A worker whose service died (SIGKILL, crash) exits within ``period_s`` instead of
    finishing a solve nobody will read (its parent is then no longer its parent)."""
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(period_s)  # a poll of the parent pid, not a synchronisation
            if os.getppid() != parent:
                os._exit(70)

    threading.Thread(target=watch, name="atugv-parent-watch", daemon=True).start()


def worker_pid() -> int:
    """Warm-up ping: waits until every worker of the pool runs one, so each reports its pid."""
    _WORKER["barrier"].wait(timeout=120.0)
    return os.getpid()


@dataclass(frozen=True)
class WorkerJob:
    """What a worker runs for one query: ``fn(*args, token, time_limit_s, client_deadline,
    max_reply_bytes)``, which returns (plan id, plan JSON bytes) or raises a typed error."""

    fn: Callable[..., tuple[str, bytes]]
    args: tuple[Any, ...]


def solve_job(request: CheckedRequest, method: str, rate_hz: float, token: int | None = None,
              time_limit_s: float | None = None, client_deadline: float | None = None,
              max_reply_bytes: int | None = None) -> tuple[str, bytes]:
    """Plan, verify and encode one request (in a worker). Returns (plan id, plan JSON bytes).
    Raises the planner's typed errors; a plan that is not optimal or fails verification is a
    ``SolverFailure`` (or ``Infeasible``) naming why. With a ``token``, first reports
    ``(token, pid)`` to the service (the start of its solve-time limit). ``time_limit_s`` is the
    planner's own limit (the service's kill is only the backstop); ``client_deadline`` (UNIX s)
    the moment the querier stops waiting: a job that starts later is dropped unsolved, and the
    planner gets no more than what is left. A vehicle is a shipped name or an inline table here,
    never a path on this machine."""
    from planner.documents.plan_file import PlanStatus
    from planner.verification import verify_document

    started = _WORKER.get("started")
    if token is not None and started is not None:
        started.put((token, os.getpid()))
    if client_deadline is not None:
        left = client_deadline - time.time()
        if left <= 0:
            raise Abandoned(f"abandoned: the querier stopped waiting {-left:.1f} s before the solve could start")
        time_limit_s = left if time_limit_s is None else min(time_limit_s, left)

    planner = _WORKER["planner"]
    try:  # the map (decoding, route, regions) is parsed here, in the worker, under its memory limit
        parsed = request.parsed()
        result = planner.plan(parsed, method=method, rate_hz=rate_hz, time_limit_s=time_limit_s)
    except MemoryError:
        raise SolverFailure(f"the planner worker ran out of memory ({_WORKER.get('memory_mb') or 'no'} MB limit, "
                            "atugv serve --worker-memory-mb)") from None
    if result.status is PlanStatus.INFEASIBLE:
        raise Infeasible(result.message or "infeasible")
    if result.status is not PlanStatus.OPTIMAL or result.plan is None:
        raise SolverFailure(f"plan status {result.status.value}: {result.message}")
    doc = result.plan
    # checked against the request as the querier sent it (the planner checked it against its own copy)
    report = (_WORKER.get("verify") or verify_document)(doc, parsed)
    doc["verification"] = report.to_dict()
    if not report.passed:
        ver = doc["verification"]
        names = failed_checks(ver) or [str(ver.get("reason") or ver.get("status") or "not passed")]
        raise SolverFailure(f"plan {doc['id']} failed verification: {'; '.join(names)}")
    body = dumps(doc)
    if max_reply_bytes is not None and len(body) > max_reply_bytes:
        raise SolverFailure(f"plan {doc['id']} is {len(body)} bytes, more than the reply limit of {max_reply_bytes} bytes "
                            "(atugv serve --max-reply-bytes; lower rate_hz)")
    return doc["id"], body


def store_job(plan: bytes, token: int | None = None, time_limit_s: float | None = None,
              client_deadline: float | None = None, max_reply_bytes: int | None = None) -> tuple[str, bytes]:
    """Check a plan handed in for the archive (a streamer's replan): read, optimal, and verified
    here against its own embedded vehicle, limits and corridor by the independent checker.
    Returns (plan id, the bytes as handed in) or raises ``BadInput`` naming why it is refused."""
    from planner.documents.plan_document import PlanDocument
    from planner.verification import verify_document

    started = _WORKER.get("started")
    if token is not None and started is not None:
        started.put((token, os.getpid()))
    doc = PlanDocument.from_json(plan, "stored plan")
    if not doc.optimal:
        raise BadInput(f"stored plan {doc.id}: status {doc.status.value}, only optimal plans are archived")
    report = (_WORKER.get("verify") or verify_document)(doc.to_dict(), None)
    if not report.passed:
        names = failed_checks(report.to_dict()) or ["not passed"]
        raise BadInput(f"stored plan {doc.id} failed verification: {'; '.join(names)}")
    return doc.id, plan


def replan_job(plan_id: str, plan_json: bytes | None, k: int, offset: list[float] | None,
               corridor: list[dict[str, Any]] | None, time_limit_s: float) -> bytes:
    """Plan on from sample ``k`` of the running plan ``plan_id`` (``planner.replan``), warm-
    started from its rest (same corridor) and verified; the plan as its binary sibling
    (docs/formats.md). The running plan's JSON
    comes with the first job about it and is kept (``plan_json`` None: the kept one). Raises the
    planner's typed errors."""
    import numpy as np

    from planner.documents.plan_document import PlanDocument
    from planner.documents.plan_file import PlanStatus
    from planner.replan import plan_state, remainder, replan_request
    from planner.request.parse import request_from_table

    if plan_json is not None:
        _WORKER["running"] = PlanDocument.from_json(plan_json, "running plan")
    doc = _WORKER.get("running")
    if doc is None or doc.id != plan_id:
        raise SolverFailure(f"replan: the solver process does not hold plan {plan_id}")
    state = plan_state(doc, k)
    table = replan_request(doc, state, offset=None if offset is None else np.asarray(offset, float), corridor=corridor)
    request = request_from_table(table, allow_paths=False)
    # warm-started from the rest of the running plan in the same corridor only: in a new one the
    # old path's fixed point stalled the convex planner (the door narrowed by 10 cm: warm failed at
    # 3 switch points in 0.2 s, cold planned in 0.34-0.45 s)
    warm = remainder(doc, state) if corridor is None else None
    result = _WORKER["planner"].plan(request, rate_hz=float(doc.samples.rate_hz), time_limit_s=time_limit_s, warm_start=warm,
                                     sample_arrays=True)
    if result.status is PlanStatus.INFEASIBLE:
        raise Infeasible(result.message or "infeasible")
    if result.status is not PlanStatus.OPTIMAL or result.plan is None:
        raise SolverFailure(f"plan status {result.status.value}: {result.message}")
    # the binary sibling, not JSON: the streamer checks and schedules a door replan in 9 ms
    # median instead of 18 ms (bench/RESULTS.md "Replans on a busy machine"); the planner's plan
    # is finite (verified), and the streamer's readers refuse anything else
    from planner.documents.plan_file import plan_binary_bytes

    return plan_binary_bytes(result.plan)  # verified by the planner (status optimal); the streamer verifies again
