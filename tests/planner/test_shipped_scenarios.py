"""The optimal-control planner: every shipped scenario plans to optimal and passes the
independent checker, is never slower than the paper's baseline, minimum effort against the
baseline at the same duration, warm start, solver reuse, and a constraint count that does not
grow with the number of cells."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ROOT, SCENARIOS, cell_effort

from planner.documents.plan_file import PlanStatus
from planner.errors import BadInput
from planner.model.vehicle import load_vehicle, subdivided_vehicle
from planner.request.parse import load_request, request_from_table
from planner.solvers import nlp_constraints as C
from planner.solvers.layout import VectorLayout
from planner.solvers.nlp import NlpProblem, NlpSettings, NlpTranscription
from planner.verification import verify_document


@pytest.mark.parametrize("name", SCENARIOS)
def test_every_shipped_scenario_plans_to_optimal_and_verifies(scenario_plan, name):
    result = scenario_plan(name, "ocp")
    assert result.status is PlanStatus.OPTIMAL, result.message
    report = verify_document(result.plan, load_request(ROOT / "configs/scenarios" / f"{name}.toml").source)
    assert report.passed, report.failed_checks
    samples = result.plan["samples"]
    assert samples["t"][0] == 0.0 and samples["t"][-1] == result.plan["duration"]


@pytest.mark.parametrize("name", SCENARIOS)
def test_never_slower_than_the_baseline(scenario_plan, name):
    ocp = scenario_plan(name, "ocp").plan
    linear = scenario_plan(name, "linear").plan
    baseline_ok = verify_document(linear).passed
    if name in ("door", "corridor_turn"):
        # the paper's straight interpolation cannot pass these corridors at any t_f
        assert not baseline_ok
        assert "corridor" in verify_document(linear).failed_checks
    else:
        assert baseline_ok
        assert ocp["duration"] <= linear["duration"]




def test_minimum_effort_beats_the_baseline_at_the_same_duration(planner_instance):
    table = {
        "vehicle": "seven_cell",
        "goal": {"lambda1": 0.9, "lambda2": 0.8, "sigma_r": 0.707, "sigma_d": 0.3, "d": [1.0, 1.0]},
        "corridor": [{"vertices": [[-4, -4], [5, -4], [5, 5], [-4, 5]]}],
        "objective": {"minimize": "effort", "duration": 12.0},
    }
    effort = planner_instance.plan(request_from_table(table))
    assert effort.status is PlanStatus.OPTIMAL, effort.message
    assert effort.plan["duration"] == pytest.approx(12.0)
    assert verify_document(effort.plan).passed
    table.pop("objective")
    linear = planner_instance.plan(request_from_table(table), method="linear", duration=12.0)
    assert linear.plan["duration"] == pytest.approx(12.0)
    assert cell_effort(effort.plan) < cell_effort(linear.plan)


def test_solver_is_built_once_per_structure(planner_instance):
    table = {"vehicle": "four_cell", "goal": {"d": [0.5, 0.0]}, "corridor": [{"vertices": [[-2, -2], [3, -2], [3, 2], [-2, 2]]}]}
    first = planner_instance.plan(request_from_table(table), method="ipopt")
    table["goal"]["d"] = [1.0, 0.3]  # same structure, other numbers: cached solver
    table["corridor"][0]["vertices"][1] = [4, -2]
    second = planner_instance.plan(request_from_table(table), method="ipopt")
    assert first.plan["solver"]["build_time_s"] >= 0
    assert second.plan["solver"]["build_time_s"] == 0.0
    assert second.status is PlanStatus.OPTIMAL


def _door_for(vehicle):
    """The door scenario scaled to a vehicle's size."""
    scale = vehicle.min_altitude / load_vehicle("seven_cell").min_altitude
    base = load_request(ROOT / "configs/scenarios/door.toml").source
    corridor = [{"vertices": [[x * scale, y * scale] for x, y in r["vertices"]]} for r in base["corridor"]]
    return {
        "vehicle": vehicle.to_table(),
        "start": {"d": [0.0, -5.0 * scale]},
        "goal": {"lambda1": 1.0, "lambda2": 1.0, "d": [0.0, 5.0 * scale]},
        "corridor": corridor,
    }


def test_constraint_count_does_not_grow_with_cells():
    counts = {}
    for levels in (2, 5):
        v = subdivided_vehicle(levels)
        table = _door_for(v)
        tr = NlpTranscription(NlpProblem.from_request(request_from_table(table), NlpSettings()))
        counts[len(v.cells)] = (len(tr.lbg), tr.w_layout.size)
    (n7, w7), (n124, w124) = counts[7], counts[124]
    assert w7 == w124
    assert n124 <= n7 * 1.05, counts  # one more (conservative) elbow-rate row per checkpoint at most


def test_layout_packs_and_unpacks_named_blocks():
    layout = VectorLayout.of(("X", 3, 4), ("J", 2, 3), ("T", 2))
    values = {"X": np.arange(12.0).reshape(3, 4), "J": -np.arange(6.0).reshape(2, 3), "T": [7.0, 8.0]}
    flat = layout.pack(values)
    back = layout.unpack(flat)
    assert flat.shape == (layout.size,)
    assert np.array_equal(back["X"], values["X"]) and np.array_equal(back["J"], values["J"])
    assert back["T"].ravel().tolist() == [7.0, 8.0]
    with pytest.raises(ValueError, match="block J: expected 2x3 values"):
        layout.pack({**values, "J": np.zeros(5)})


FACTORY_ERRORS = [
    (lambda: C.strain_bounds(0.0, 1.0), r"lambda_min: must be a positive finite number"),
    (lambda: C.strain_bounds(0.9, 0.8), r"need lambda_min < lambda_max"),
    (lambda: C.cell_speed(-1.0, np.zeros((3, 2))), r"v_max: must be a positive"),
    (lambda: C.cell_acceleration(1.0, np.zeros((3, 3))), r"boundary_reference: expected \(K, 2\)"),
    (lambda: C.corridor_region(2, 2, 0.2, np.zeros((3, 2))), r"corridor\[2\]: need at least 3 edges"),
    (lambda: C.elbow_angle_limits(load_vehicle("four_cell"), 1.0, 0.5, 0.7, 1.0), r"need 0 < elbow_min < elbow_max"),
    (lambda: C.elbow_rate_limits(load_vehicle("four_cell"), 1.0, 2.0, 1.0, exact_directions=0), r"exact_directions: must be >= 1"),
    (lambda: C.goal_conditions(False, False, True, True), r"goal\.sigma_d: needs lambda1 and lambda2"),
]


@pytest.mark.parametrize("make,message", FACTORY_ERRORS)
def test_constraint_factories_check_their_inputs(make, message):
    with pytest.raises(BadInput, match=message):
        make()


def test_dominated_links_are_pruned():
    v = subdivided_vehicle(5)
    lim = v.limits
    assert C.elbow_angle_limits(v, lim.elbow_min, lim.elbow_max, v.lambda_min, lim.lambda_max) is None
    seven = load_vehicle("seven_cell")
    con = C.elbow_angle_limits(seven, seven.limits.elbow_min, seven.limits.elbow_max, seven.lambda_min, 1.0)
    assert con is not None and con.size == 3  # the three short-link directions, merged with their parallels


def test_a_region_is_normalized_whatever_its_first_vertex_and_order():
    from planner.model.corridor import make_region

    square = [(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (1.0, 1.0), (0.0, 1.0)]  # (1, 1) is collinear
    want = ((0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0))
    for k in range(len(square)):
        rotated = square[k:] + square[:k]
        assert make_region(rotated, 0).vertices == want
        assert make_region(rotated[::-1], 0).vertices == want


def test_the_same_request_with_rotated_vertices_gives_the_same_plan(scenario_plan, planner_instance):
    """Issue 14: the corridor written from another vertex (or clockwise) is the same request:
    the same normalized corridor, the same solve, the same plan id."""
    from conftest import scenario_table

    base = scenario_plan("door", "ocp").plan
    table = scenario_table("door")
    table["corridor"] = [{"vertices": (r["vertices"][k + 1:] + r["vertices"][:k + 1])[:: -1 if k % 2 else 1]}
                         for k, r in enumerate(table["corridor"])]
    assert [r["vertices"] for r in table["corridor"]] != [r["vertices"] for r in scenario_table("door")["corridor"]]
    other = planner_instance.plan(request_from_table(table), method="ocp").plan
    assert other["request"]["corridor"] == base["request"]["corridor"]
    assert other["id"] == base["id"]
    # the demo sends the normalized request (PlanRequest.to_dict) to the service: normalizing again changes nothing
    again = planner_instance.plan(request_from_table(base["request"]), method="ocp").plan
    assert again["id"] == base["id"]
