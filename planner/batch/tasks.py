"""The tasks a batch sends to its workers (picklable: top-level functions and frozen dataclasses).

``verify_task`` checks one plan (read from its path where the worker shares this machine's
files, else from the bytes sent with it); ``plan_task`` plans one request, verifies the plan and
returns its JSON bytes for the client to write. Neither writes a file nor raises for a bad
input: the outcome says what happened.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from enum import Enum
from typing import Any


@dataclass(frozen=True)
class VerifyJob:
    """One plan to verify: ``path`` names it (and is read when ``data`` is None)."""

    path: str
    data: bytes | None = None
    spec: Any = None  # a CheckSpec (from --request), or None: the plan's embedded copies


def verify_task(job: VerifyJob) -> Any:
    """The ``VerificationReport`` of one plan; never raises for a bad plan (an internal error
    is reported as unreadable, naming it)."""
    from planner.verification import verify_document, verify_file
    from planner.verification.report import unreadable

    try:  # numpy's BLAS threads: pinned by the worker's environment (no casadi import here)
        if job.data is None:
            return verify_file(job.path, spec=job.spec)
        from planner.verification.read import NotJson, load_plan_bytes

        try:
            doc = load_plan_bytes(job.data)
        except NotJson as exc:
            return unreadable(str(exc), job.path)
        return verify_document(doc, path=job.path, spec=job.spec)
    except Exception as exc:  # a verifier bug must not stop the batch; say so plainly
        return unreadable(f"internal verifier error: {type(exc).__name__}: {exc}", job.path)


def verify_chunk_task(jobs: list[VerifyJob]) -> list[Any]:
    """The reports of several plans: one task for a few plans, so that a task's fixed cost on
    the cluster (a few ms on an idle machine, tens of ms on a loaded one) is shared."""
    return [verify_task(job) for job in jobs]


class PlanStatusKind(str, Enum):
    """What became of one request of a batch."""

    PLANNED = "planned"  # verified plan, written
    SKIPPED = "skipped"  # its verified plan was already in the output folder
    INFEASIBLE = "infeasible"
    FAILED = "failed"  # solver failure, failed verification, a crash or a killed worker
    BAD_REQUEST = "bad_request"


@dataclass(frozen=True)
class PlanJob:
    """One request to plan (parsed by the client: a map or vehicle file it names travels in it)."""

    name: str
    request: Any  # planner.request.parse.PlanRequest
    method: str = "ocp"
    rate_hz: float = 50.0
    duration: float | None = None
    time_limit_s: float | None = None
    polish: bool | None = None
    quality: str | None = None
    force: bool = False


@dataclass(frozen=True)
class PlanOutcome:
    """The answer to one ``PlanJob``: ``plan`` is the JSON to write (verified, or failed and
    ``force``d), None otherwise."""

    name: str
    status: PlanStatusKind
    message: str
    plan: bytes | None = None
    plan_id: str | None = None
    duration_s: float | None = None
    samples: int = 0
    verification: str = ""  # passed / failed / unreadable / not checked
    wall_s: float = 0.0  # on the worker


_LOCAL = threading.local()  # one Planner per worker thread (a Planner is never shared between threads)


def _planner() -> Any:
    planner = getattr(_LOCAL, "planner", None)
    if planner is None:
        from planner.api import Planner

        planner = _LOCAL.planner = Planner()
    return planner


def plan_task(job: PlanJob) -> PlanOutcome:
    """Plan, verify and encode one request; errors become the outcome's status and message."""
    from planner.documents.plan_file import plan_bytes
    from planner.errors import BadInput, Infeasible, one_line
    from planner.threads import single_threaded

    t0 = time.perf_counter()
    try:
        with single_threaded():
            result = _planner().plan(job.request, method=job.method, rate_hz=job.rate_hz, duration=job.duration,
                                     time_limit_s=job.time_limit_s, polish=job.polish, quality=job.quality)
            if result.plan is None:
                kind = PlanStatusKind.INFEASIBLE if result.status.value == "infeasible" else PlanStatusKind.FAILED
                return PlanOutcome(job.name, kind, one_line(result.message), wall_s=time.perf_counter() - t0)
            from planner.verdict import verify_into

            plan = result.plan
            passed = verify_into(plan)
            ok = plan["status"] == "optimal" and passed
            body = plan_bytes(plan) if ok or job.force else None
    except BadInput as exc:
        return PlanOutcome(job.name, PlanStatusKind.BAD_REQUEST, one_line(str(exc)), wall_s=time.perf_counter() - t0)
    except Infeasible as exc:
        return PlanOutcome(job.name, PlanStatusKind.INFEASIBLE, one_line(str(exc)), wall_s=time.perf_counter() - t0)
    ver = plan.get("verification") or {}
    return PlanOutcome(job.name, PlanStatusKind.PLANNED if ok else PlanStatusKind.FAILED, one_line(str(plan.get("message", ""))),
                       body, plan["id"], float(plan["duration"]), len(plan["samples"]["t"]), str(ver.get("status", "not checked")),
                       time.perf_counter() - t0)


__all__ = ["PlanJob", "PlanOutcome", "PlanStatusKind", "VerifyJob", "plan_task", "verify_chunk_task", "verify_task"]
