"""Replanning from a moving state (planner side): ``start_velocity`` in the request, the
convex planner's start constraint, the verifier's check of it, and ``planner.replan``."""

from __future__ import annotations

import copy
import tomllib

import numpy as np
import pytest

from planner.api import Planner
from planner.documents.plan_document import PlanDocument
from planner.errors import BadInput
from planner.replan import plan_state, remainder, replan_request
from planner.request.parse import request_from_table
from planner.verification import verify_document

DOOR = tomllib.loads((__import__("pathlib").Path(__file__).parents[2] / "configs/scenarios/door.toml").read_text())


@pytest.fixture(scope="module")
def planner():
    return Planner()


@pytest.fixture(scope="module")
def door(planner) -> PlanDocument:
    result = planner.plan(request_from_table(DOOR))
    assert result.plan is not None and result.status.value == "optimal", result.message
    return PlanDocument.of(result.plan)


@pytest.mark.parametrize("t_switch", [3.0, 9.0])
def test_a_replan_from_a_moving_state_continues_the_plan(planner, door, t_switch):
    """From the door plan's state at t_switch (in the first room, in the door): the replan
    starts at that pose with that velocity, is verified, and is no longer than the rest of
    the running plan (which is itself a feasible answer) by more than one sample."""
    k = int(round(t_switch * door.samples.rate_hz))
    state = plan_state(door, k)
    table = replan_request(door, state)
    result = planner.plan(request_from_table(table), warm_start=remainder(door, state))
    assert result.status.value == "optimal", result.message
    new = PlanDocument.of(result.plan)
    assert verify_document(result.plan).passed
    dt = 1.0 / door.samples.rate_hz
    assert new.duration <= door.duration - state.t + dt + 1e-9
    for c in door.vehicle.ids:
        assert np.allclose(new.samples.position(c)[0], door.samples.position(c)[k], atol=1e-9)
        v_old, v_new = door.samples.velocity(c)[k], new.samples.velocity(c)[0]
        # equal up to the rescaling of the optimized duration to whole sample periods
        assert np.linalg.norm(v_new - v_old) <= 2e-3 * max(1.0, float(np.linalg.norm(v_old))), (c, v_old, v_new)
    assert np.linalg.norm(door.samples.velocity(door.vehicle.powered[0])[k]) > 0.05  # really moving


def test_warm_and_cold_replans_agree(planner, door):
    """The same replan solved from the rest of the running plan and from the planner's own
    guess: verified both, durations within 2 %."""
    state = plan_state(door, int(2.0 * door.samples.rate_hz))
    request = request_from_table(replan_request(door, state))
    warm = planner.plan(request, warm_start=remainder(door, state))
    cold = planner.plan(request)
    assert warm.status.value == cold.status.value == "optimal", (warm.message, cold.message)
    assert abs(warm.plan["duration"] - cold.plan["duration"]) <= 0.02 * cold.plan["duration"]


def test_the_verifier_checks_the_start_velocity(planner, door):
    """A replan's document without its start_velocity claims a start at rest: rest_at_ends fails."""
    state = plan_state(door, int(3.0 * door.samples.rate_hz))
    result = planner.plan(request_from_table(replan_request(door, state)), warm_start=remainder(door, state))
    doc = copy.deepcopy(result.plan)
    assert "start_velocity" in doc and verify_document(doc).passed
    del doc["start_velocity"]
    report = verify_document(doc)
    assert not report.passed and "rest_at_ends" in report.failed_checks


def test_ipopt_does_not_take_a_moving_start(planner, door):
    state = plan_state(door, int(3.0 * door.samples.rate_hz))
    result = planner.plan(request_from_table(replan_request(door, state)), method="ipopt")
    assert result.status.value == "failed" and "moving start is planned by the convex planner only" in result.message


def test_a_minimum_effort_replan_keeps_the_end_time():
    doc = PlanDocument.of(Planner().plan({**DOOR, "objective": {"minimize": "effort", "duration": 30.0}}, method="linear").plan)
    state = plan_state(doc, 100)
    assert replan_request(doc, state)["objective"] == {"minimize": "effort", "duration": pytest.approx(30.0 - state.t)}


FAST = {"Q_rate": [[0.0, 0.0], [0.0, 0.0]], "d_rate": [0.0, 0.6]}


@pytest.mark.parametrize("velocity, match", [
    (FAST, r"start_velocity: cell 1 would start at 0\.6 m/s, above v_max = 0\.5 m/s"),
    ({"Q_rate": [[0.0, 0.3], [-0.3, 0.0]]}, r"start_velocity: cell \d+ would start at .* above v_max"),
    ({"q_rate": [[0.0, 0.0], [0.0, 0.0]]}, r"start_velocity: unknown field `q_rate`|start_velocity.*q_rate"),
    ({"d_rate": [0.0, float("nan")]}, r"start_velocity.*d_rate\[1\]: must be finite"),
    ({"d_rate": [0.0]}, r"start_velocity.d_rate"),
])
def test_bad_start_velocities_are_refused_naming_the_field(velocity, match):
    with pytest.raises(BadInput, match=match):
        request_from_table({**DOOR, "start_velocity": velocity})


def test_plan_state_rejects_a_sample_outside_the_plan(door):
    with pytest.raises(BadInput, match=r"sample 99999 outside 0\.\.\d+"):
        plan_state(door, 99999)
