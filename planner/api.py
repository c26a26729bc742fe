"""The planner's public entry point: a request in, a ``PlanResult`` out.

``Planner`` owns the per-process cache of built IPOPT solvers (the convex planner needs no
build: its programs are assembled per solve in milliseconds); never share a ``Planner``
between threads.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any, Mapping

from planner.documents.plan_document import PlanDocument
from planner.documents.plan_file import PlanStatus, build_plan, samples_as_lists
from planner.documents.result import PlanResult
from planner.errors import AtugvError, BadInput
from planner.formats.bounds import check_duration, check_rate
from planner.model.trajectory import on_plan_grid
from planner.request.parse import PlanRequest, request_from_table
from planner.settings import METHODS, PLAN_RATE_HZ
from planner.solvers.spline import SampledChannels


class Planner:
    """Plans requests; keeps the per-process IPOPT solver cache."""

    def __init__(self, settings: Any = None) -> None:
        from planner.settings import PlannerSettings
        from planner.solvers.nlp_solve import SolverCache

        self._nlp_cache = SolverCache()
        self.settings = settings or PlannerSettings()

    def plan(
        self,
        request: PlanRequest | Mapping[str, Any],
        *,
        method: str = "ocp",
        rate_hz: float = PLAN_RATE_HZ,
        duration: float | None = None,
        warm_start: PlanDocument | Mapping[str, Any] | SampledChannels | None = None,
        time_limit_s: float | None = None,
        polish: bool | None = None,
        quality: str | None = None,
        progress: Any = None,
        sample_arrays: bool = False,
    ) -> PlanResult:
        """Plan ``request`` (a ``PlanRequest`` or a request table) with ``method``:
        "ocp" (the convex planner, IPOPT as its fallback), "ipopt" (IPOPT alone) or "linear"
        (the paper's interpolation). ``duration`` (s) fixes the baseline's t_f; without it the
        fastest feasible one is used. ``warm_start`` is a previous plan document of the same
        corridor structure; ``time_limit_s``, ``polish`` and ``quality`` override the
        planner's settings for this call. The plan's sample tables are lists of numbers (JSON
        builtins), or with ``sample_arrays`` the planner's own float64 arrays (what the binary
        sibling and ``PlanDocument`` take without a list per sample; bench/RESULTS.md "Fleet scale")."""
        result = self._plan(request, method, rate_hz, duration, warm_start, time_limit_s, polish, quality, progress)
        if not sample_arrays and result.plan is not None:
            result.plan["samples"] = samples_as_lists(result.plan["samples"])
        return result

    def _plan(self, request: PlanRequest | Mapping[str, Any], method: str, rate_hz: float, duration: float | None,
              warm_start: Any, time_limit_s: float | None, polish: bool | None, quality: str | None, progress: Any) -> PlanResult:
        if method not in METHODS:
            raise BadInput(f"method: '{method}' is not one of: {', '.join(METHODS)}")
        rate_hz = check_rate(rate_hz)
        if duration is not None:
            check_duration(duration, "duration")
        if not isinstance(request, PlanRequest):
            request = request_from_table(request)
        if method == "linear":
            # the checks every method shares, as the optimal planners make them: a start outside
            # its region is bad input (exit 2), one within the clearance of the walls infeasible (3)
            from planner.errors import Infeasible
            from planner.request.feasibility import check_endpoints

            try:
                check_endpoints(request)
            except Infeasible as exc:
                return PlanResult(PlanStatus.INFEASIBLE, str(exc), None, {"stage": "precheck"})
            return self._plan_linear(request, rate_hz, duration)
        from planner.settings import Quality
        from planner.solvers.solve import plan_optimal

        settings = self.settings
        if time_limit_s is not None:
            if not 0 < time_limit_s < float("inf"):
                raise BadInput(f"time limit: must be > 0 s, got {time_limit_s}")
            settings = replace(settings, time_limit_s=float(time_limit_s))
        if polish is not None:
            settings = replace(settings, polish=bool(polish))
        if quality is not None:
            try:
                settings = replace(settings, quality=Quality(quality))
            except ValueError:
                raise BadInput(f"quality: '{quality}' is not one of: {', '.join(q.value for q in Quality)}") from None
        if request.map_source is None or method != "ocp" or settings.map_routes <= 1:
            return plan_optimal(request, rate_hz=rate_hz, settings=settings, warm_start=warm_start, nlp_cache=self._nlp_cache,
                                progress=progress, method=method)
        return self._plan_on_map(request, rate_hz, settings, warm_start, progress)

    def _plan_on_map(self, request: PlanRequest, rate_hz: float, settings: Any, warm_start: Any, progress: Any) -> PlanResult:
        """A request whose corridor was found on a map: when the planner gives no verified plan
        on the route found first, the next best route (away from those tried) is planned, up to
        ``settings.map_routes`` routes. A route after which no other can be offered
        (``MapSource.may_have_next_route``) gets all the time left, else an equal share of it
        with the routes that may follow; messages name the time each route had."""
        from planner.solvers.solve import plan_optimal

        total = settings.time_limit_s
        deadline = time.perf_counter() + total
        tried: list[str] = []
        first: PlanResult | None = None
        current: PlanRequest | None = request
        for k in range(settings.map_routes):
            if current is None:
                break
            assert current.map_source is not None
            more = k + 1 < settings.map_routes and current.map_source.may_have_next_route()
            left = deadline - time.perf_counter()
            if left <= 0.5:
                tried.append(f"route {k}: not tried, {max(left, 0.0):.1f} s left")
                break
            budget = left / (settings.map_routes - k) if more else left
            share = replace(settings, time_limit_s=budget)
            result = plan_optimal(current, rate_hz=rate_hz, settings=share, warm_start=warm_start if k == 0 else None,
                                  nlp_cache=self._nlp_cache, progress=progress, method="ocp", limit_of_s=total)
            if result.status is PlanStatus.OPTIMAL:
                if k and result.plan is not None:
                    result.plan.setdefault("map", {})["routes_tried"] = tried + [f"route {k}: optimal"]
                return result
            tried.append(f"route {k} ({len(current.corridor)} regions, {budget:.1f} s of the {total:g} s limit): "
                         f"{result.status.value}")
            first = first or result
            current = current.map_source.next_route(current) if more else None
        assert first is not None
        note = "; ".join(tried) + ("; no other route" if current is None else "")
        return replace(first, message=f"{first.message} [routes on the map: {note}]")

    def _plan_linear(self, request: PlanRequest, rate_hz: float, duration: float | None) -> PlanResult:
        from planner.solvers.baseline import linear_trajectory

        t0 = time.perf_counter()
        traj = linear_trajectory(request, duration)
        fastest = traj.duration
        grid, samples = on_plan_grid(traj, request.vehicle, rate_hz, request.start.vector())
        elapsed = time.perf_counter() - t0
        doc = build_plan(
            request,
            samples,
            status=PlanStatus.OPTIMAL,
            method="linear",
            rate_hz=rate_hz,
            solver={"name": "linear", "iterations": 0, "solve_time_s": elapsed, "t_f_fastest": fastest if duration is None else None},
            phases=[{"region": None, "t0": 0.0, "t1": grid.duration}],
            arrays=True,
        )
        return PlanResult(PlanStatus.OPTIMAL, "linear interpolation (paper baseline)", doc, {"solve_time_s": elapsed})


def plan_request(request: PlanRequest | Mapping[str, Any], **kwargs: Any) -> PlanResult:
    """One-shot convenience around ``Planner().plan``."""
    return Planner().plan(request, **kwargs)


__all__ = ["Planner", "PlanResult", "PlanStatus", "plan_request", "AtugvError"]
