"""What the planner service's Zenoh callback may do with a query: cheap, bounded checks only
(the payload's size, the wire format, the sample rate, the request with its work bounds, a
map up to its header). A bad query is answered at once from here; the rest goes to a worker
as a ``ValidQuery``, whose request the worker parses no second time."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from planner.errors import BadInput
from planner.request.parse import CheckedRequest
from runtime.wire import PlanQuery

log = logging.getLogger("atugv.service")


@dataclass(frozen=True)
class ValidQuery:
    """A plan query that passed the callback's checks: the query as received (``start =
    "current"`` resolved) and its request, checked (parsed unless it has a map)."""

    query: PlanQuery
    request: CheckedRequest


def validate_query(payload: bytes, mocap: Any = None, measure: Any = None, map_dir: Path | None = None) -> ValidQuery:
    """A plan query as the service takes it, or the ``BadInput`` its reply names: the wire
    format, the sample rate, and the request with its work bounds — a vehicle by name or inline
    table only, never a path on this machine. ``start = "current"`` is replaced by the pose
    fitted to the motion capture in ``mocap`` (a ``runtime.vehicle.measured_state.MocapCache``; without
    one it is refused). Nothing is solved, and a map is only checked as far as bounded work
    goes (``planner.request.parse.check_request_table``: its header, its place in ``map_dir``): it
    is decoded and routed in a worker, under the queue, the client's share and the worker's
    memory limit."""
    from planner.formats.bounds import check_rate
    from planner.request.parse import check_request_table, wants_current_start

    parsed = PlanQuery.from_bytes(payload)
    check_rate(parsed.rate_hz, "rate_hz")
    if mocap is not None and wants_current_start(parsed.request):
        from runtime.vehicle.measured_state import MeasureSettings, resolve_current_start

        request, fit = resolve_current_start(parsed.request, mocap, measure or MeasureSettings())
        assert fit is not None
        cell, res = fit.worst
        log.info("start = current: fitted %s (worst cell %d at %.3f m)", fit.pose.to_dict(), cell, res)
        parsed = dataclasses.replace(parsed, request=request)
    return ValidQuery(parsed, check_request_table(parsed.request, allow_paths=False, map_dir=map_dir))


def payload_bytes(query: Any, limit: int | None = None, what: str = "request", flag: str = "--max-request-bytes") -> bytes:
    """The query payload; BadInput when empty or (before copying it) longer than ``limit``
    (``what``: the payload the query must carry, named in the error; ``flag``: the serve option
    of its limit)."""
    if query.payload is None:
        raise BadInput(f"{what}: the query payload must be {'a request' if what == 'request' else what} (JSON); it is empty")
    size = len(query.payload)
    if limit is not None and size > limit:
        raise BadInput(f"{what}: {size} bytes is more than the limit of {limit} bytes (atugv serve {flag})")
    return query.payload.to_bytes()



__all__ = ["ValidQuery", "payload_bytes", "validate_query"]
