"""The convex planner (SCP over SOCPs) and its solve policy: every goal mask, rotation,
minimum effort (solved two ways), clearance, the zero-slack door, the time limit, the IPOPT
fallback, the trajectory model, the constraint factories, and the lower bounds."""

from __future__ import annotations

import math
import re
import time

import numpy as np
import pytest
from conftest import ROOT, cell_effort
from hypothesis import example, given, settings
from hypothesis import strategies as st

from planner.api import Planner
from planner.constraints import narrowest_width
from planner.documents.plan_file import PlanStatus
from planner.errors import BadInput
from planner.model.kinematics import q_matrix
from planner.model.vehicle import load_vehicle, subdivided_vehicle
from planner.request.parse import load_request, request_from_table
from planner.settings import PlannerSettings, ScpSettings
from planner.solvers import conic_constraints as K
from planner.solvers.socp import SocpTranscription
from planner.solvers.solve import lower_bound
from planner.solvers.spline import PhaseSplines, resample_phases
from planner.verification import verify_document

ROOM = [{"vertices": [[-4.0, -4.0], [5.0, -4.0], [5.0, 5.0], [-4.0, 5.0]]}]


def _room(goal: dict, vehicle: str = "seven_cell", **extra) -> dict:
    return {"vehicle": vehicle, "goal": goal, "corridor": ROOM, **extra}


def _coords(plan: dict, k: int = -1) -> np.ndarray:
    return np.asarray(plan["samples"]["q"][k], float)


GOALS = [
    ("complete", {"lambda1": 0.9, "lambda2": 0.8, "sigma_r": 0.707, "sigma_d": 0.3, "d": [1.0, 1.0]}),
    ("isotropic, rotation free", {"lambda1": 0.85, "lambda2": 0.85, "d": [1.0, -1.0]}),
    ("strain axis free", {"lambda1": 0.9, "lambda2": 0.8, "sigma_r": 0.5, "d": [1.0, 1.0]}),
    ("rotation free", {"lambda1": 0.9, "lambda2": 0.8, "sigma_d": 0.3, "d": [1.0, 1.0]}),
    ("rotation and axis free", {"lambda1": 0.9, "lambda2": 0.8, "d": [-1.0, 1.0]}),
    ("only rotation", {"sigma_r": -0.6, "d": [0.5, 0.5]}),
    ("only translation", {"d": [2.0, 0.0]}),
    ("swapped strains", {"lambda1": 0.8, "lambda2": 0.9, "sigma_r": 0.707, "sigma_d": 0.3 - math.pi / 2, "d": [1.0, 1.0]}),
]


@pytest.fixture(scope="module")
def goal_plans():
    planner = Planner()
    return {name: (goal, planner.plan(request_from_table(_room(goal)))) for name, goal in GOALS}


@pytest.mark.parametrize("name", [g[0] for g in GOALS])
def test_every_goal_mask_plans_verified_and_reaches_the_given_coordinates(goal_plans, name):
    goal, result = goal_plans[name]
    assert result.status is PlanStatus.OPTIMAL, result.message
    plan = result.plan
    assert plan["solver"]["name"] == "scp-socp"
    report = verify_document(plan, _room(goal))
    assert report.passed, report.failed_checks
    q = _coords(plan)
    m = q_matrix(*q[:4])
    if "lambda1" in goal:
        s = sorted([goal["lambda1"], goal["lambda2"]], reverse=True)
        assert sorted(q[:2], reverse=True) == pytest.approx(s, abs=1e-5)
    if "sigma_r" in goal:
        rot = math.atan2(m.m21 - m.m12, m.m11 + m.m22)
        assert (rot - goal["sigma_r"] + math.pi) % (2 * math.pi) - math.pi == pytest.approx(0.0, abs=1e-5)
    assert q[4:6] == pytest.approx(goal["d"], abs=1e-5)


def test_swapped_strains_are_the_same_goal_as_the_plain_one(goal_plans):
    """lambda1 < lambda2 with sigma_d - pi/2 is the same Q as the complete goal: same plan length."""
    plain = goal_plans["complete"][1].plan
    swapped = goal_plans["swapped strains"][1].plan
    assert swapped["duration"] == pytest.approx(plain["duration"], abs=0.03)
    a, b = q_matrix(*_coords(plain)[:4]), q_matrix(*_coords(swapped)[:4])
    assert np.allclose(a, b, atol=1e-5)


def test_rotation_through_the_corner(scenario_plan):
    result = scenario_plan("corridor_turn")
    assert result.status is PlanStatus.OPTIMAL
    m = q_matrix(*_coords(result.plan)[:4])
    assert math.atan2(m.m21 - m.m12, m.m11 + m.m22) == pytest.approx(math.pi / 2, abs=1e-5)




def test_minimum_effort_beats_the_time_optimal_plan_slowed_to_the_same_duration(planner_instance):
    """The same problem two ways: slowing the minimum-time plan to duration D is a feasible
    plan of the minimum-effort problem with duration D, so the effort optimum is no worse."""
    from test_verify_support import slowed

    goal = {"lambda1": 0.9, "lambda2": 0.8, "sigma_r": 0.707, "sigma_d": 0.3, "d": [1.0, 1.0]}
    fastest = planner_instance.plan(request_from_table(_room(goal))).plan
    D = round(fastest["duration"] * 1.6, 2)
    effort = planner_instance.plan(request_from_table(_room(goal, objective={"minimize": "effort", "duration": D})))
    assert effort.status is PlanStatus.OPTIMAL, effort.message
    assert effort.plan["duration"] == pytest.approx(D, abs=0.02)
    assert verify_document(effort.plan).passed
    slow = slowed(fastest, D / fastest["duration"])
    assert verify_document(slow).passed
    assert cell_effort(effort.plan) < cell_effort(slow)


def test_minimum_effort_shorter_than_possible(planner_instance):
    goal = {"lambda1": 0.9, "lambda2": 0.8, "sigma_r": 0.707, "sigma_d": 0.3, "d": [1.0, 1.0]}
    lb = lower_bound(request_from_table(_room(goal)))
    below = planner_instance.plan(request_from_table(_room(goal, objective={"minimize": "effort", "duration": lb * 0.9})))
    assert below.status is PlanStatus.INFEASIBLE
    assert "below the lower bound" in below.message and f"{lb:.3f} s" in below.message
    between = planner_instance.plan(request_from_table(_room(goal, objective={"minimize": "effort", "duration": lb * 1.0001})))
    assert between.status in (PlanStatus.FAILED, PlanStatus.OPTIMAL)
    if between.status is PlanStatus.FAILED:
        assert "the fastest found takes" in between.message


def _door(width: float, clearance: float, vehicle: str = "seven_cell") -> dict:
    table = load_request(ROOT / "configs/scenarios/door.toml").source
    h = width / 2
    table = {**table, "vehicle": vehicle, "limits": {"clearance": clearance}}
    table["corridor"] = [dict(r) for r in table["corridor"]]
    table["corridor"][1] = {"vertices": [[-h, -4.0], [h, -4.0], [h, 4.0], [-h, 4.0]]}
    return table


def test_clearance_is_planned_with_and_verified():
    """A door that needs all of it: with clearance 0 it plans (and passes closer than 5 cm to
    the jambs), with the default 5 cm it is infeasible before any solve."""
    v = load_vehicle("seven_cell")
    width = narrowest_width(v, 0.0) + 0.08  # the bound is within ~2 cm of the true least width
    assert width < narrowest_width(v, 0.05)
    tight = Planner().plan(request_from_table(_door(width, 0.0)))
    assert tight.status is PlanStatus.OPTIMAL, tight.message
    assert tight.plan["limits"]["clearance"] == 0.0
    report = verify_document(tight.plan)
    assert report.passed
    corridor = report.check("corridor")
    assert corridor.limit == pytest.approx(v.cell_radius) and corridor.worst < v.cell_radius + 0.05
    strict = Planner().plan(request_from_table(_door(width, 0.05)))
    assert strict.status is PlanStatus.INFEASIBLE and "clearance 0.050" in strict.message


def test_verifier_checks_the_clearance_the_plan_was_made_with():
    plan = Planner().plan(request_from_table(_door(2.6, 0.05))).plan
    assert verify_document(plan).passed
    worst = verify_document(plan).check("corridor").worst
    plan["limits"]["clearance"] = worst - plan["vehicle"]["cell_radius"] + 0.01  # claims more than it keeps
    assert verify_document(plan).failed_checks == ("corridor",)


def test_zero_slack_door_is_infeasible_at_once_with_the_slack_named(tmp_path, capsys):
    import atugv_cli

    v = load_vehicle("four_cell")
    width = narrowest_width(v, 0.05)
    spec = tmp_path / "door.json"
    spec.write_text(__import__("json").dumps(_door(width, 0.05, "four_cell")))
    t0 = time.perf_counter()
    code = atugv_cli.main(["plan", str(spec), "-o", str(tmp_path / "p.json")])
    out = capsys.readouterr().out
    assert code == 3
    assert "slack 0.0000 m, below the 1 mm the planner needs" in out
    assert time.perf_counter() - t0 < 30  # no solver ran (a generous bound for a loaded machine)
    assert not (tmp_path / "p.json").exists()


def test_time_limit_bounds_the_answer():
    """A limit far below what the door needs: the answer comes within limit + 2 s, either a
    verified plan or failed naming the time limit — never a hang, never an unverified plan."""
    req = load_request(ROOT / "configs/scenarios/door.toml")
    limit = 0.05
    t0 = time.perf_counter()
    result = Planner().plan(req, time_limit_s=limit)
    elapsed = time.perf_counter() - t0
    assert elapsed < limit + 2.0, elapsed
    if result.status is PlanStatus.OPTIMAL:
        assert result.plan["verification"]["passed"]
    else:
        assert result.status is PlanStatus.FAILED and "time limit" in result.message


def test_ipopt_fallback_when_the_convex_planner_fails():
    """No SCP iteration allowed: the convex planner fails and IPOPT, started from the guess,
    gives the verified plan."""
    req = load_request(ROOT / "configs/scenarios/paper_experiment.toml")
    planner = Planner(PlannerSettings(scp=ScpSettings(max_iterations=0)))
    result = planner.plan(req)
    assert result.status is PlanStatus.OPTIMAL, result.message
    solver = result.plan["solver"]
    assert solver["name"] == "ipopt" and solver["role"] == "fallback"
    assert "convex planner" in solver["after"]
    assert result.plan["verification"]["passed"]
    no_fallback = Planner(PlannerSettings(scp=ScpSettings(max_iterations=0), fallback=False)).plan(req)
    assert no_fallback.status is PlanStatus.FAILED and "convex planner" in no_fallback.message


def test_polish_is_kept_only_when_shorter(scenario_plan):
    req = load_request(ROOT / "configs/scenarios/paper_simulation.toml")
    polished = Planner().plan(req, polish=True)
    assert polished.status is PlanStatus.OPTIMAL
    plain = scenario_plan("paper_simulation").plan
    assert polished.plan["duration"] <= plain["duration"] + 1e-9
    if polished.plan["solver"]["name"] == "scp-socp":
        assert "not kept" in polished.plan["solver"]["polish"]


def test_same_request_same_plan():
    req = load_request(ROOT / "configs/scenarios/corridor_turn.toml")
    a, b = Planner().plan(req), Planner().plan(req)
    assert a.plan["id"] == b.plan["id"]
    assert a.plan["solver"]["iterations"] == b.plan["solver"]["iterations"]


def test_warm_start_of_another_structure_is_reported_and_ignored(scenario_plan):
    other = scenario_plan("paper_simulation").plan  # one phase; the door has three
    result = Planner().plan(load_request(ROOT / "configs/scenarios/door.toml"), warm_start=other)
    assert result.status is PlanStatus.OPTIMAL
    assert result.info["warm_start"].startswith("unusable, ignored: warm start: the plan has 1 phases, the request 3")


def test_warm_start_needs_fewer_socps(scenario_plan):
    first = scenario_plan("door").plan
    again = Planner().plan(load_request(ROOT / "configs/scenarios/door.toml"), warm_start=first)
    assert again.info["warm_start"] == "used"
    assert again.plan["solver"]["socps"] < first["solver"]["socps"]
    assert again.plan["duration"] == pytest.approx(first["duration"], abs=0.03)


PRECHECK = [
    ("goal outside its region", {"goal": {"lambda1": 1.0, "lambda2": 1.0, "d": [0.0, -5.0]}}, BadInput,
     r"goal\.d = \(0\.000, -5\.000\) is outside the last region corridor\[2\] by 5\.150 m \(it lies in corridor\[0\]\)"),
    # the apex cell 3 cm below the wall: inside the room, within the 5 cm clearance
    ("start within the clearance", {"start": {"d": [0.0, -0.15 - 1.732051 - 0.2 - 0.03]}}, None,
     r"start: cell 3 is 0\.030 m from the walls of corridor\[0\]; the clearance is 0\.050 m"),
]


@pytest.mark.parametrize("name,change,exc,message", PRECHECK, ids=[p[0] for p in PRECHECK])
def test_prechecks_name_the_cell_and_the_numbers(name, change, exc, message):
    table = {**load_request(ROOT / "configs/scenarios/door.toml").source, **change}
    if exc is not None:
        with pytest.raises(exc, match=message):
            Planner().plan(request_from_table(table))
    else:
        result = Planner().plan(request_from_table(table))
        assert result.status is PlanStatus.INFEASIBLE
        assert re.search(message, result.message), result.message


# ---- the trajectory model, the transcription, the factories --------------------------------------
def test_phase_splines_control_points_bound_the_segments():
    """Channels between knots are convex combinations of the Bernstein control points."""
    rng = np.random.default_rng(1)
    N, P = 5, 2
    T = np.array([2.0, 3.0])
    V = rng.normal(size=(6, P * (N + 1)))
    X = np.zeros((6, P * (N + 1)))
    X[:, 0] = rng.normal(size=6)
    for p in range(P):
        c = p * (N + 1)
        if p:  # continuous position and physical velocity across the phase boundary
            X[:, c] = X[:, c - 1]
            V[:, c] = V[:, c - 1] / T[p - 1] * T[p]
        for k in range(N):
            X[:, c + k + 1] = X[:, c + k] + (V[:, c + k] + V[:, c + k + 1]) / (2 * N)
    spl = PhaseSplines(X, V, T, N)
    assert spl.continuity_error() == pytest.approx(0.0, abs=1e-12)
    cp = spl.control_points()
    t = np.linspace(0.0, spl.duration, 997)
    x, xd, _ = spl.channels(t)
    for j in range(6):
        lo, hi = cp[j].min(), cp[j].max()
        assert x[:, j].min() >= lo - 1e-12 and x[:, j].max() <= hi + 1e-12
    # resampling a phase spline on its own grid gives it back
    back = resample_phases(spl, spl.T, N)
    assert np.allclose(back.X, spl.X) and np.allclose(back.V, spl.V)


def _scaled_door(vehicle) -> dict:
    s = narrowest_width(vehicle, 0.05) / narrowest_width(load_vehicle("seven_cell"), 0.05)
    base = load_request(ROOT / "configs/scenarios/door.toml").source
    return {"vehicle": vehicle.to_table(), "start": {"d": [0.0, -5.0 * s]}, "goal": {"lambda1": 1.0, "lambda2": 1.0, "d": [0.0, 5.0 * s]},
            "corridor": [{"vertices": [[x * s, y * s] for x, y in r["vertices"]]} for r in base["corridor"]]}


def test_convex_constraint_count_does_not_grow_with_cells():
    """Constraints on the three boundary cells and on link directions: the program of the
    124-cell vehicle has exactly the rows of the 7-cell one, and the variables of the 16-cell
    one (room for the elbow rate's linearization of at most ``rate_directions_max`` = 12 link
    directions: the 7-cell vehicle has 9, the 16-cell one 27)."""
    from planner.ocp import ProblemData
    from planner.solvers.guess import initial_guess
    from planner.solvers.socp import Mode

    sizes = {}
    for levels in (2, 3, 5):
        req = request_from_table(_scaled_door(subdivided_vehicle(levels)))
        data = ProblemData.of(req)
        tr = SocpTranscription(req.vehicle, data.phases, (4, 4, 4), data.mask, PlannerSettings().socp_settings())
        ref = tr.reference(initial_guess(req, tr.N, 1.0))
        prog = tr.program(data, ref, Mode.FREE)
        sizes[len(req.vehicle.cells)] = (prog.n, sum(b.rows for b in prog.blocks))
    assert sizes[7][1] == sizes[16][1] == sizes[124][1], sizes
    assert sizes[16][0] == sizes[124][0], sizes
    extra = sizes[16][0] - sizes[7][0]  # 2 auxiliaries per rate point and direction, for 3 more directions
    assert extra > 0 and extra % (2 * (12 - 9)) == 0, sizes


CONIC_ERRORS = [
    (lambda: K.cell_rows(np.zeros((3, 3))), r"reference points: expected \(K, 2\)"),
    (lambda: K.halfplanes_inside("corridor[1]", None, np.zeros((3, 2)), np.zeros((2, 2)), np.zeros(2), 0.2), r"corridor\[1\]: expected \(E >= 3, 2\) normals"),
    (lambda: K.halfplanes_inside("corridor[0]", None, np.zeros((3, 2)), np.zeros((4, 2)), np.zeros(4), -0.1), r"corridor\[0\]: inset must be >= 0 m"),
    (lambda: K.norm_bounded_by_duration("speed", None, np.zeros((3, 2, 6)), np.zeros(3, int), 0.0), r"speed: must be a positive finite number"),
    (lambda: K.strain_min_restricted("strain_min[0]", None, np.zeros(1), float("nan")), r"strain_min\[0\]: must be a positive finite number"),
]


@pytest.mark.parametrize("make,message", CONIC_ERRORS)
def test_conic_factories_check_their_inputs(make, message):
    with pytest.raises(BadInput, match=message):
        make()


@settings(max_examples=300, deadline=None)
@given(lam=st.floats(0.0, 1.0), lam2=st.floats(0.0, 1.0), rot=st.floats(-math.pi, math.pi), axis=st.floats(-math.pi, math.pi),
       n=st.floats(-math.pi, math.pi), name=st.sampled_from(["four_cell", "seven_cell"]))
@example(lam=0.0, lam2=1.0, rot=0.0, axis=2.0, n=1.75, name="seven_cell")  # 2.435 m wide: below the old bound (2.448 m)
def test_narrowest_width_is_a_lower_bound_over_admissible_shapes(lam, lam2, rot, axis, n, name):
    """Any shape within the strain and elbow limits is at least as wide as the bound, in any
    direction (the bound is what the pre-check refuses doors by)."""
    v = load_vehicle(name)
    lim = v.limits
    l1 = v.lambda_min + lam * (lim.lambda_max - v.lambda_min)
    l2 = v.lambda_min + lam2 * (lim.lambda_max - v.lambda_min)
    m = q_matrix(l1, l2, rot, axis)
    pts = np.array([m.apply(*a) for a in v.reference])
    reach = {l.name: l.reach(v.cell_radius) for l in v.links}
    ids = [c.id for c in v.cells]
    for link in v.links:
        d = np.linalg.norm(pts[ids.index(link.cell)] - pts[ids.index(link.neighbor)])
        theta = 2 * math.asin(min(1.0, d / (2 * reach[link.name])))
        if not lim.elbow_min <= theta <= lim.elbow_max:
            return  # not admissible
    direction = np.array([math.cos(n), math.sin(n)])
    width = float(np.ptp(pts @ direction)) + 2 * (v.cell_radius + 0.05)
    assert width >= narrowest_width(v, 0.05) - 1e-9


def _vertices_one_axis(theta, binding, lo, hi):
    """The eigenvalue polygon's vertices for one eigen-axis, by a double loop over its edges
    (how ``narrowest_width`` enumerated them before they were computed for many axes at once)."""
    e = np.array([math.cos(theta), math.sin(theta)])
    lines = [(float(np.dot(u, e)) ** 2, 1.0 - float(np.dot(u, e)) ** 2, s) for u, s in binding]
    edges = [(1.0, 0.0, lo), (1.0, 0.0, hi), (0.0, 1.0, lo), (0.0, 1.0, hi)] + lines
    pts = []
    for i in range(len(edges)):
        for j in range(i + 1, len(edges)):
            (a1, b1, c1), (a2, b2, c2) = edges[i], edges[j]
            det = a1 * b2 - a2 * b1
            if abs(det) >= 1e-12:
                pts.append(((c1 * b2 - c2 * b1) / det, (a1 * c2 - a2 * c1) / det))
    tol = 1e-12 * hi
    keep = [(p1, p2) for p1, p2 in pts if lo - tol <= p1 <= hi + tol and lo - tol <= p2 <= hi + tol
            and all(a * p1 + b * p2 >= s - tol for a, b, s in lines)]
    return np.clip(np.array(keep).reshape(-1, 2), lo, hi)


@settings(max_examples=40, deadline=None)
@given(angles=st.lists(st.floats(0.0, math.pi), min_size=1, max_size=6), stretch=st.floats(0.3, 1.0),
       lo=st.floats(0.2, 0.7), hi=st.floats(1.0, 1.3))
def test_the_eigenvalue_polygons_of_many_axes_are_those_of_each_axis(angles, stretch, lo, hi):
    """``_eigen_vertices`` computes every eigen-axis at once: the same vertices, to the last
    digit, as the double loop for one axis at a time."""
    from planner.constraints import _eigen_vertices

    binding = [(np.array([math.cos(a), math.sin(a)]), (stretch * (1 + 0.1 * k)) ** 2) for k, a in enumerate(angles)]
    thetas = np.linspace(0.0, math.pi, 90, endpoint=False)
    p1, p2, ok = _eigen_vertices(thetas, binding, lo**2, hi**2)
    for k, theta in enumerate(thetas):
        want = _vertices_one_axis(theta, binding, lo**2, hi**2)
        assert np.array_equal(np.stack([p1[k][ok[k]], p2[k][ok[k]]], axis=1), want)


def test_narrowest_width_is_attained_without_binding_elbows():
    v = load_vehicle("four_cell")
    assert narrowest_width(v, 0.05) == pytest.approx(v.lambda_min * v.min_altitude + 0.5, abs=1e-9)
    seven = load_vehicle("seven_cell")
    assert narrowest_width(seven, 0.05) > seven.lambda_min * seven.min_altitude + 0.5 + 0.05  # its 25 deg elbows bind


@pytest.mark.parametrize("name", ["paper_experiment", "paper_simulation", "door", "corridor_turn"])
def test_lower_bound_holds_and_is_close_for_open_rooms(scenario_plan, name):
    from dataclasses import replace

    plan = scenario_plan(name).plan
    req = load_request(ROOT / "configs/scenarios" / f"{name}.toml")
    lb = lower_bound(req)
    assert lb <= plan["duration"]
    # the planner plans to the limits less the headroom: the bound under those limits
    planned = lower_bound(replace(req, vehicle=req.vehicle.with_limits(req.limits.planning())))
    assert lb < planned <= plan["duration"]
    if name.startswith("paper"):
        assert plan["duration"] <= planned * 1.02  # the open-room plans are within 2 % of that bound
