"""The coarse-to-fine refinement's stopping rules (issue 23 §4): the coarse grid stops at
``coarse_tol`` whenever a finer grid will follow, also when an elbow limit is what asks for it;
the finer grid's free iterations stop at ``refined_tol``. Each against the stricter rule it
replaces: the same plan within 0.1 %, fewer SOCPs."""

from __future__ import annotations

import importlib.util
from dataclasses import replace

import pytest
from conftest import ROOT

from planner.api import Planner
from planner.request.parse import load_request, request_from_table
from planner.settings import PlannerSettings, ScpSettings

_SPEC = importlib.util.spec_from_file_location("scenario_family", ROOT / "bench" / "scenario_family.py")
assert _SPEC is not None and _SPEC.loader is not None
scenario_family = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(scenario_family)


def _plan(request, **scp):
    settings = PlannerSettings(scp=replace(ScpSettings(), **scp))
    result = Planner(settings).plan(request)
    assert result.plan is not None and result.status.value == "optimal", result.message
    return result.plan


@pytest.mark.parametrize("scenario", ["paper_experiment", "corridor_turn"])
def test_the_finer_grid_stops_at_refined_tol_with_the_same_plan_within_0_1_percent(scenario):
    """On the finer grid the first free SOCP moves the plan there; a second changed it by a few
    hundredths of a percent on the family (bench/RESULTS.md), so it is left out."""
    request = load_request(ROOT / "configs" / "scenarios" / f"{scenario}.toml")
    strict, default = _plan(request, refined_tol=1e-3), _plan(request)
    assert "refined to 24 segments per phase: converged in 2 SOCPs" in strict["solver"]["message"]
    assert "refined to 24 segments per phase: converged in 1 SOCPs" in default["solver"]["message"]
    assert default["solver"]["socps"] == strict["solver"]["socps"] - 1
    assert default["duration"] == pytest.approx(strict["duration"], rel=1e-3)


def test_the_coarse_grid_stops_at_coarse_tol_when_an_elbow_limit_asks_for_the_finer_grid():
    """sbend-7c-1 is refined because an elbow rate or minimum binds (its segments are short
    enough for the ramp rule): its coarse iterations end at ``coarse_tol``, as for any plan a
    finer grid starts from, instead of running on to ``tol`` (5 SOCPs before)."""
    request = request_from_table(dict(scenario_family.family(scenario_family.DEFAULT_SEED))["sbend-7c-1"])
    plan = _plan(request)
    message = plan["solver"]["message"]
    assert message.startswith("converged in 3 SOCPs; refined to 24 segments per phase"), message
    # the coarse grid run to tol instead (coarse_tol = tol): two more SOCPs, the same plan
    strict = _plan(request, coarse_tol=1e-3)
    assert strict["solver"]["message"].startswith("converged in 5 SOCPs; refined to 24 segments per phase"), strict["solver"]["message"]
    assert plan["duration"] == pytest.approx(strict["duration"], rel=1e-3)
