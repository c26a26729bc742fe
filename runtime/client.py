"""Clients of the planner service: ask for a plan, fetch an archived one, wait for the
service. Used by the streamer, the demo, the benchmarks and the tests."""

from __future__ import annotations

import dataclasses
import threading
from typing import Any

from planner.errors import SolverFailure
from runtime import keys
from runtime.wire import ErrorReply, PlanQuery, decode_plan_reply

DEFAULT_TIMEOUT_S = 120.0


def one_reply(replies: Any, what: str, hint: str = "is `atugv serve` running and reachable?") -> bytes:
    """The first reply's payload, or its typed error raised; ``SolverFailure`` naming ``what``
    (and ``hint``: who should have answered) when there is none."""
    for reply in replies:
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        err = decode_plan_reply(reply.err.payload.to_bytes())
        if isinstance(err, ErrorReply):
            raise err.to_exception()
        raise SolverFailure(f"{what}: unexpected error reply")
    raise SolverFailure(f"{what}: no reply ({hint})")


def wait_for_service(session: Any, timeout: float = 10.0) -> bool:
    """Wait until the service's liveliness token is seen (its queryables are then known to this
    session: they are declared before the token). Returns whether it was seen in time."""
    seen = threading.Event()
    sub = session.liveliness().declare_subscriber(keys.ALIVE_PLANNER, lambda sample: seen.set(), history=True)
    try:
        return seen.wait(timeout)
    finally:
        sub.undeclare()


def request_plan_bytes(session: Any, query: PlanQuery, *, timeout: float = DEFAULT_TIMEOUT_S) -> bytes:
    """Ask the service for a plan; the plan JSON bytes, or the reply's typed error raised.
    The query carries this session's zid as its client id (unless it has one) and the
    timeout, so the service drops it unsolved once nobody waits for it."""
    query = dataclasses.replace(query, client=query.client or str(session.info.zid()),
                                timeout_s=query.timeout_s if query.timeout_s is not None else float(timeout))
    replies = session.get(keys.PLANNER_PLAN, payload=query.to_bytes(), timeout=timeout)
    return one_reply(replies, "planner service")


def request_plan(session: Any, query: PlanQuery, *, timeout: float = DEFAULT_TIMEOUT_S) -> dict[str, Any]:
    """Ask the service for a plan; the plan document, or the reply's typed error raised."""
    out = decode_plan_reply(request_plan_bytes(session, query, timeout=timeout))
    assert isinstance(out, dict)
    return out


def fetch_plan_bytes(session: Any, plan_id: str, *, timeout: float = 10.0) -> bytes:
    """The archived plan JSON bytes of ``plan_id`` (BadInput if the archive does not know it)."""
    return one_reply(session.get(keys.archive_key(plan_id), timeout=timeout), f"archive {plan_id}")


def fetch_plan(session: Any, plan_id: str, *, timeout: float = 10.0) -> dict[str, Any]:
    out = decode_plan_reply(fetch_plan_bytes(session, plan_id, timeout=timeout))
    assert isinstance(out, dict)
    return out


def store_plan(session: Any, plan: bytes, *, timeout: float = 10.0) -> str:
    """Hand a verified plan (a streamer's replan) to the service's archive; the id it is
    archived under, or the reply's typed error raised (``BadInput`` when the service's own
    verification refuses it, ``SolverFailure`` when no service answers)."""
    from runtime.wire import PlanStored

    body = one_reply(session.get(keys.PLANNER_STORE, payload=plan, timeout=timeout), "planner archive")
    return PlanStored.from_bytes(body).plan_id
