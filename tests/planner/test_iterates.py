"""Every iterate of the convex planner is verifiable, and a time limit does not lose it.

A free-duration iterate without slack satisfies every restriction, which are inner ones, but
not yet the goal (its free angles are linearized on their circle) nor the velocity continuity
(linearized in the durations): it is not a plan yet. One fixed-ratio SOCP from it makes both
exact, and the independent verifier must pass what that gives, from every such iterate. That is
what lets the free iterations stop early, when the time limit is near, and polish the best
iterate so far instead of losing it (``ScpSettings.polish_reserve_socps``).
"""

from __future__ import annotations

import importlib.util
import time
from dataclasses import replace

import pytest
from conftest import ROOT

import planner.solvers.scp as scp
import planner.solvers.solve as solve
from planner.api import Planner
from planner.documents.plan_file import PlanStatus
from planner.request.parse import load_request, request_from_table
from planner.settings import PlannerSettings
from planner.solvers.socp import Mode

_SPEC = importlib.util.spec_from_file_location("scenario_family", ROOT / "bench" / "scenario_family.py")
assert _SPEC is not None and _SPEC.loader is not None
scenario_family = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(scenario_family)

DOOR = ROOT / "configs" / "scenarios" / "door.toml"


def _request(name: str):
    if name == "door":
        return load_request(DOOR)
    return request_from_table(dict(scenario_family.family(scenario_family.DEFAULT_SEED))[name])


@pytest.mark.parametrize("name", ["door", "lturn-7c-0", "elbow-4c-0", "elbow-7c-0", "slot-16c-0"])
def test_every_free_iterate_without_slack_polishes_to_a_verified_plan(name, monkeypatch):
    """The door, a turn, two members where the elbow rate and minimum bind, a sixteen-cell slot."""
    request = _request(name)
    seen = []
    inner = scp._solve

    def spy(tr, data, ref, mode, trace, deadline, **kw):
        res, sol, prog = inner(tr, data, ref, mode, trace, deadline, **kw)
        if mode is Mode.FREE and sol is not None and sum(sol.slack.values()) <= 1e-6:
            seen.append((tr, data, ref, sol))
        return res, sol, prog

    monkeypatch.setattr(scp, "_solve", spy)
    result = Planner().plan(request, sample_arrays=True)
    assert result.status is PlanStatus.OPTIMAL, result.message
    monkeypatch.setattr(scp, "_solve", inner)
    assert len(seen) >= 3, "too few iterates to say anything"
    lower = result.plan["solver"]["lower_bound_s"]
    settings = PlannerSettings().scp
    for k, (tr, data, ref, sol) in enumerate(seen):
        start = tr.reference(sol.splines, previous=ref, exact_rates=True)
        free = scp.ScpOutcome(scp.ScpStatus.CONVERGED, "iterate", sol, start, scp.ScpTrace(), polished=False)
        out = scp.polished(tr, data, free, settings, time.perf_counter() + 60.0)
        assert out.solution is not None, f"iterate {k}: {out.message}"
        splines = out.solution.splines
        doc = solve._document(request, splines, splines.phase_bounds(), 50.0, {"name": "iterate"}, PlanStatus.OPTIMAL, "iterate", [])
        failed = [c["message"] for c in doc["verification"]["checks"] if not c["passed"]]
        assert doc["verification"]["passed"], f"iterate {k} of {len(seen)}: {failed}"
        assert splines.duration >= lower * (1 - 1e-9)


def _stall_after(iteration: int, limit_s: float, left_s: float, t0: list[float]):
    """A progress callback that, after free SOCP ``iteration``, holds the planner until ``left_s``
    before the deadline, and after any later one until past it (a machine that stalls)."""
    def progress(stage: str, it: int, total: float, violation: float) -> None:
        if stage != "scp":
            return
        until = t0[0] + limit_s - left_s if it == iteration else (t0[0] + limit_s + 0.05 if it > iteration else None)
        while until is not None and time.perf_counter() < until:
            time.sleep(min(0.01, max(until - time.perf_counter(), 0.0)))
    return progress


@pytest.mark.parametrize("reserve_s,planned", [(1.0, True), (0.0, False)])
def test_near_the_time_limit_the_free_iterations_stop_to_polish_the_best_iterate(reserve_s, planned):
    """The door from the planner's own guess with a 2.5 s limit, held after its second free SOCP
    until 0.9 s are left: with 1 s kept for the polish the iterations stop there, and the plan
    (verified, not converged, no shorter than the converged one) is the polished second
    iterate; with nothing kept (the rule before) the third free SOCP runs into the stall and
    the time limit, and no plan is left."""
    request = load_request(DOOR)
    converged = Planner().plan(request)
    assert converged.ok
    base = PlannerSettings()
    # the reserve's multiple of the longest SOCP off: only the stated reserve counts here
    settings = replace(base, time_limit_s=2.5, fallback=False,
                       scp=replace(base.scp, polish_reserve_s=reserve_s, polish_reserve_socps=0.0))
    t0 = [0.0]
    progress = _stall_after(2, 2.5, 0.9, t0)
    t0[0] = time.perf_counter()
    result = Planner(settings).plan(request, progress=progress)
    if not planned:
        assert result.status is PlanStatus.FAILED and result.plan is None
        assert "no time was left for the fixed-ratio polish" in result.message, result.message
        return
    assert result.status is PlanStatus.OPTIMAL, result.message
    solver = result.plan["solver"]
    assert result.plan["verification"]["passed"]
    assert solver["return_status"] == "stopped" and solver["scp_iterations"] == 2, solver["message"]
    assert "stopped after 2 free SOCPs" in solver["message"]
    # the plan says so where a user reads it (``atugv plan`` prints it beside the status)
    assert result.plan["message"].startswith("verified; the convex planner stopped after 2 free SOCPs"), result.plan["message"]
    assert result.message == result.plan["message"]
    assert result.plan["duration"] >= converged.plan["duration"]
