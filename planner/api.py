"""The planner's public entry point: a request in, a ``PlanResult`` out.

``Planner`` owns the solver cache of one process (CasADi solvers are built once per vehicle
and phase structure and reused; never share a ``Planner`` between threads).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping

from planner.errors import AtugvError, BadInput
from planner.plan_file import PlanStatus, build_plan
from planner.request import PlanRequest, request_from_table
from planner.trajectory import Rescaled, evaluate, grid_duration, sample_times

METHODS = ("ocp", "linear")


@dataclass(frozen=True)
class PlanResult:
    """Outcome of one planning call. ``plan`` is the plan document (also for ``failed``
    results when a trajectory exists, so it can be inspected); ``None`` for ``infeasible``."""

    status: PlanStatus
    message: str
    plan: dict[str, Any] | None = None
    info: Mapping[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status is PlanStatus.OPTIMAL


class Planner:
    """Plans requests; keeps the per-process solver cache."""

    def __init__(self) -> None:
        self._ocp_cache: dict[Any, Any] = {}

    def plan(
        self,
        request: PlanRequest | Mapping[str, Any],
        *,
        method: str = "ocp",
        rate_hz: float = 50.0,
        duration: float | None = None,
        warm_start: Mapping[str, Any] | None = None,
    ) -> PlanResult:
        """Plan ``request`` (a ``PlanRequest`` or a request table) with ``method``.

        ``duration`` (s) fixes the baseline's t_f; without it the fastest feasible one is used.
        ``warm_start`` is a previous plan document of the same request structure.
        """
        if method not in METHODS:
            raise BadInput(f"method: '{method}' is not one of: {', '.join(METHODS)}")
        if not rate_hz > 0:
            raise BadInput(f"rate: must be > 0 Hz, got {rate_hz}")
        if not isinstance(request, PlanRequest):
            request = request_from_table(request)
        if method == "linear":
            return self._plan_linear(request, rate_hz, duration)
        from planner.ocp import solve_request

        return solve_request(request, rate_hz=rate_hz, cache=self._ocp_cache, warm_start=warm_start)

    def _plan_linear(self, request: PlanRequest, rate_hz: float, duration: float | None) -> PlanResult:
        from planner.baseline import linear_trajectory

        t0 = time.perf_counter()
        traj = linear_trajectory(request, duration)
        fastest = traj.duration
        grid = Rescaled(traj, grid_duration(traj.duration, rate_hz))
        samples = evaluate(grid, request.vehicle, sample_times(grid.duration, rate_hz), request.start.vector())
        elapsed = time.perf_counter() - t0
        doc = build_plan(
            request,
            samples,
            status=PlanStatus.OPTIMAL,
            method="linear",
            rate_hz=rate_hz,
            solver={"name": "linear", "iterations": 0, "solve_time_s": elapsed, "t_f_fastest": fastest if duration is None else None},
            phases=[{"region": None, "t0": 0.0, "t1": grid.duration}],
        )
        return PlanResult(PlanStatus.OPTIMAL, "linear interpolation (paper baseline)", doc, {"solve_time_s": elapsed})


def plan_request(request: PlanRequest | Mapping[str, Any], **kwargs: Any) -> PlanResult:
    """One-shot convenience around ``Planner().plan``."""
    return Planner().plan(request, **kwargs)


__all__ = ["Planner", "PlanResult", "PlanStatus", "plan_request", "AtugvError"]
