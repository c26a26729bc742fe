"""Plan quality where the SCP progresses slowly: a guard on its stopping rules.

door-7c-2 of the generated family (bench/scenario_family.py) at ``--quality best``: its
iterations shorten the plan by under 1 % per SOCP for many SOCPs, so a looser stop on the step
(tried on 2026-12-21 and reverted) ended it 5.4 % long (13.58 s against 12.88 s). The best known
12.88 s is bench/plan_bench.py's (every method, the shortest verified plan, on the 50 Hz grid).
"""

from __future__ import annotations

import importlib.util

import pytest
from conftest import ROOT

from planner.api import Planner
from planner.request.parse import request_from_table

_SPEC = importlib.util.spec_from_file_location("scenario_family", ROOT / "bench" / "scenario_family.py")
assert _SPEC is not None and _SPEC.loader is not None
scenario_family = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(scenario_family)

BEST_KNOWN_S = {"door-7c-2": 12.88}


@pytest.mark.slow
@pytest.mark.parametrize("quality", ["fast", "best"])
def test_a_slowly_progressing_member_plans_within_half_a_percent_of_the_best_known(quality):
    table = dict(scenario_family.family(scenario_family.DEFAULT_SEED))["door-7c-2"]
    result = Planner().plan(request_from_table(table), quality=quality)
    assert result.plan is not None and result.status.value == "optimal", result.message
    assert result.plan["duration"] <= BEST_KNOWN_S["door-7c-2"] * 1.005, result.plan["solver"]["message"]
