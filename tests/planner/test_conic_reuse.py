"""The conic solver kept for programs of the same structure (``planner.solvers.conic.SolverReuse``)
and the warm start's first SOCP (``planner.solvers.solve``): the same answers as fresh solves,
the deadline kept, a new structure gets a new solver, and a warm-started replan of the door
converges in fewer SOCPs."""

from __future__ import annotations

import time

import msgspec
import numpy as np
import pytest
import scipy.sparse as sp
from conftest import ROOT

from planner.api import Planner
from planner.documents.plan_document import PlanDocument
from planner.ocp import ProblemData
from planner.replan import plan_state, remainder, replan_request
from planner.request.parse import load_request, request_from_table
from planner.settings import PlannerSettings
from planner.solvers.conic import Cone, ConeBlock, ConicProgram, ConicStatus, SolverReuse
from planner.solvers.guess import initial_guess
from planner.solvers.socp import Mode, SocpTranscription


def _program(c: np.ndarray, radius: float, extra_row: bool = False) -> ConicProgram:
    """min c'z + |z|^2 / 100 over the disc |z| <= radius, z >= -1 (2 variables)."""
    prog = ConicProgram(2, q=np.asarray(c, float), P=sp.csc_matrix(np.eye(2) / 50.0))
    F = sp.csr_matrix(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    prog.add(ConeBlock("disc", Cone.SOC, F, np.array([radius, 0.0, 0.0]), dim=3))
    rows = 3 if extra_row else 2
    prog.add(ConeBlock("lower", Cone.NONNEG, sp.csr_matrix(np.eye(rows, 2)), np.ones(rows)))
    return prog


def test_a_kept_solver_answers_as_a_fresh_one() -> None:
    reuse = SolverReuse()
    for k, (c, r) in enumerate([((1.0, 2.0), 1.0), ((-3.0, 1.0), 2.0), ((0.5, -0.5), 0.7)]):
        kept = _program(np.array(c), r).solve(reuse=reuse)
        fresh = _program(np.array(c), r).solve()
        assert kept.status is fresh.status is ConicStatus.SOLVED
        # the same optimum to the solver's tolerance (on the circle, the point to its square root)
        assert abs(kept.objective - fresh.objective) <= 1e-7 * max(1.0, abs(fresh.objective))
        assert np.allclose(kept.x, fresh.x, atol=1e-3)
        assert reuse.reused == k  # the first program builds the solver, the others update it
    assert len(reuse.solvers) == 1


def test_another_structure_gets_its_own_solver() -> None:
    reuse = SolverReuse(keep=2)
    _program(np.array([1.0, 1.0]), 1.0).solve(reuse=reuse)
    other = _program(np.array([1.0, 1.0]), 1.0, extra_row=True).solve(reuse=reuse)
    assert other.status is ConicStatus.SOLVED and reuse.reused == 0 and len(reuse.solvers) == 2
    _program(np.array([2.0, 1.0]), 1.0).solve(reuse=reuse)  # the first structure again: kept
    assert reuse.reused == 1
    _program(np.array([2.0, 1.0]), 1.0, extra_row=True).solve(reuse=reuse)
    assert reuse.reused == 2 and len(reuse.solvers) == 2


def test_a_kept_solver_keeps_the_new_time_limit() -> None:
    door = load_request(ROOT / "configs/scenarios/door.toml")
    data = ProblemData.of(door)
    s = PlannerSettings().socp_settings()
    tr = SocpTranscription(door.vehicle, data.phases, data.structure.region_edges, data.mask, s)
    ref = tr.reference(initial_guess(door, s.segments_per_phase, door.limits.elbow_rate_max * tr.rate_margin))
    reuse = SolverReuse()
    first = tr.program(data, ref, Mode.FREE).solve(reuse=reuse)
    assert first.status is ConicStatus.SOLVED and first.iterations > 5
    t0 = time.perf_counter()
    late = tr.program(data, ref, Mode.FREE).solve(time_limit_s=1e-4, reuse=reuse)
    assert reuse.reused == 1
    assert late.status is ConicStatus.FAILED and late.solver_status == "MaxTime"
    assert time.perf_counter() - t0 < 0.5 * max(first.solve_time_s, 0.05) + 0.2


@pytest.fixture(scope="module")
def door_plan() -> tuple[Planner, PlanDocument]:
    planner = Planner()
    result = planner.plan(load_request(ROOT / "configs/scenarios/door.toml"))
    assert result.plan is not None
    return planner, PlanDocument.from_json(msgspec.json.encode(result.plan), "running plan")


@pytest.mark.parametrize("share", [0.2, 0.5])
def test_a_replan_from_the_remainder_converges_at_its_first_socp(door_plan: tuple[Planner, PlanDocument], share: float) -> None:
    planner, running = door_plan
    state = plan_state(running, int(share * len(running.samples.t)))
    request = request_from_table(replan_request(running, state), allow_paths=False)
    warm = planner.plan(request, warm_start=remainder(running, state))
    cold = planner.plan(request)
    assert warm.ok and cold.ok and warm.plan is not None and cold.plan is not None
    assert warm.plan["verification"]["passed"]
    assert warm.plan["solver"]["scp_iterations"] == 1, warm.plan["solver"]["message"]
    # no longer than the plan from the planner's own guess (beyond the sample grid's 20 ms)
    assert warm.plan["duration"] <= cold.plan["duration"] + 0.02


@pytest.mark.parametrize("share", [0.28, 0.29])
def test_a_replan_from_inside_the_squeeze_plans(door_plan: tuple[Planner, PlanDocument], share: float) -> None:
    """At 28-29 % of the door plan the vehicle approaches the smallest strain it may have,
    moving towards it: the first segment's own control polygon, along the given start
    velocity, reached past the bound and the replan stalled with slack left; its subdivided
    hull (four Bernstein pieces) holds where the segment does."""
    planner, running = door_plan
    state = plan_state(running, int(share * len(running.samples.t)))
    request = request_from_table(replan_request(running, state), allow_paths=False)
    result = planner.plan(request, rate_hz=float(running.samples.rate_hz), warm_start=remainder(running, state))
    assert result.ok and result.plan is not None, result.message
    assert result.plan["verification"]["passed"]


def test_a_replan_heading_into_the_smallest_strain_plans_on_shorter_segments(door_plan: tuple[Planner, PlanDocument]) -> None:
    """At 30 % the start is 1.6e-4 from the smallest strain and heading into it: one constant
    acceleration over the 0.77 s first segment cannot turn it in time, and the 12 segments per
    phase stall with slack left; the same request on 24 segments per phase plans."""
    planner, running = door_plan
    state = plan_state(running, int(0.30 * len(running.samples.t)))
    request = request_from_table(replan_request(running, state), allow_paths=False)
    result = planner.plan(request, rate_hz=float(running.samples.rate_hz), warm_start=remainder(running, state))
    assert result.ok and result.plan is not None, result.message
    solver = result.plan["solver"]
    assert solver["segments_per_phase"] >= 24 and "on 24 segments per phase, after stalled with slack left" in solver["message"]
    assert result.plan["verification"]["passed"]


def test_the_subdivided_first_segment_is_the_segment_piece_by_piece() -> None:
    """Each piece of ``_subdivided_hull`` is the quadratic segment itself between its two end
    points, with the middle point as the Bezier control point (so their hull contains it)."""
    door = load_request(ROOT / "configs/scenarios/door.toml")
    data = ProblemData.of(door)
    tr = SocpTranscription(door.vehicle, data.phases, data.structure.region_edges, data.mask, PlannerSettings().socp_settings(),
                           moving_start=True)
    N = tr.N
    rng = np.random.default_rng(3)
    X0, V0, V1 = rng.normal(size=3)
    pts = [X0 + a * V0 + b * V1 for a, b in tr._subdivided_hull()]
    for j in range(4):
        p0, p1, p2 = pts[2 * j: 2 * j + 3]
        for t in np.linspace(0, 1, 7):
            f = (j + t) / 4
            curve = X0 + (f - f**2 / 2) * V0 / N + f**2 / (2 * N) * V1
            assert curve == pytest.approx((1 - t) ** 2 * p0 + 2 * t * (1 - t) * p1 + t**2 * p2, abs=1e-12)


def test_a_short_replan_near_the_end_keeps_its_start_velocity(door_plan: tuple[Planner, PlanDocument]) -> None:
    """From 96 % of the door plan the rest takes 0.87 s: stretched to the next whole sample
    period (0.88 s) its start velocity fell 1.3 % and the verifier's ``rest_at_ends`` failed
    at the start; it is solved again at the grid's duration instead."""
    planner, running = door_plan
    state = plan_state(running, int(0.96 * len(running.samples.t)))
    request = request_from_table(replan_request(running, state), allow_paths=False)
    result = planner.plan(request, rate_hz=float(running.samples.rate_hz), warm_start=remainder(running, state))
    assert result.ok and result.plan is not None, result.message
    assert "solved again at the grid's 0.88 s" in result.plan["solver"]["message"]
    checks = {c["name"]: c for c in result.plan["verification"]["checks"]}
    assert checks["rest_at_ends"]["passed"] and result.plan["verification"]["passed"]
