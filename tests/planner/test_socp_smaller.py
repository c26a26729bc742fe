"""The convex planner's smaller programs (issue 23 §4), each against the larger one it replaces:
variables fixed at 0 left out of what the solver sees; free SOCPs without slack about a reference
that is a feasible plan (and again with slack when such a program is infeasible); the elbow
rate's cheapest bound the reference does not approach."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import ROOT

from planner.ocp import ProblemData
from planner.request.parse import load_request
from planner.settings import PlannerSettings, ScpSettings
from planner.solvers import conic_constraints as K
from planner.solvers import elbow_rate as ER
from planner.solvers.conic import Cone, ConeBlock, ConicProgram, ConicStatus
from planner.solvers.guess import initial_guess
from planner.solvers.scp import ScpStatus, minimum_time, polished
from planner.solvers.socp import Mode, SocpTranscription
from planner.solvers.solve import _refined


def _quadratic(fixed: str) -> ConicProgram:
    """min |z - (1, -2, 3)|^2 with z0 + z1 + z2 <= 1 and z2 = 0, the last as ``fixed``."""
    prog = ConicProgram(3, q=-2.0 * np.array([1.0, -2.0, 3.0]), P=sp.csc_matrix(2.0 * np.eye(3)))
    prog.add(ConeBlock("sum", Cone.NONNEG, sp.csr_matrix(-np.ones((1, 3))), np.array([1.0])))
    if fixed == "row":
        prog.add(ConeBlock("z2", Cone.ZERO, sp.csr_matrix(np.array([[0.0, 0.0, 1.0]])), np.zeros(1)))
    else:
        prog.fix_zero(np.array([2]))
    return prog


def test_a_fixed_variable_is_left_out_and_zero_in_the_solution() -> None:
    with_row, left_out = _quadratic("row").solve(), _quadratic("left out").solve()
    assert with_row.status is left_out.status is ConicStatus.SOLVED
    assert left_out.x.shape == (3,) and left_out.x[2] == 0.0
    assert np.allclose(left_out.x, with_row.x, atol=1e-6)
    assert left_out.objective == pytest.approx(with_row.objective, abs=1e-6)
    assert np.allclose(left_out.x[:2], [1.0, -2.0], atol=1e-6)  # the sum bound is not active: the unconstrained optimum


@pytest.fixture(scope="module")
def door_solved():
    door = load_request(ROOT / "configs/scenarios/door.toml")
    data = ProblemData.of(door)
    s = PlannerSettings().socp_settings()
    tr = SocpTranscription(door.vehicle, data.phases, data.structure.region_edges, data.mask, s)
    start = tr.reference(initial_guess(door, s.segments_per_phase, door.limits.elbow_rate_max * tr.rate_margin))
    outcome = minimum_time(tr, data, start, ScpSettings(), time.perf_counter() + 60.0)
    assert outcome.status is ScpStatus.CONVERGED and outcome.reference is not None, outcome.message
    return tr, data, start, outcome


def test_about_a_feasible_plan_the_free_socp_without_slack_is_the_same_program_in_fewer_iterations(door_solved) -> None:
    tr, data, _, outcome = door_solved
    ref = tr.reference(outcome.solution.splines, previous=outcome.reference)
    with_slack = tr.program(data, ref, Mode.FREE).solve()
    without = tr.program(data, ref, Mode.FREE, slack=False).solve()
    assert with_slack.status is without.status is ConicStatus.SOLVED
    a, b = tr.unpack(with_slack.x), tr.unpack(without.x)
    assert max(a.slack.values()) <= 1e-6 and max(b.slack.values()) == 0.0
    assert b.splines.duration == pytest.approx(a.splines.duration, rel=1e-6)
    assert without.iterations < with_slack.iterations


def test_a_free_socp_that_needs_slack_is_solved_again_with_it(door_solved) -> None:
    """A reference rotation a quarter turn off: the restricted smallest strain cannot hold near
    the start without slack. The SCP answers with the plan it gives when it starts with slack,
    after one more SOCP."""
    tr, data, start, _ = door_solved
    off = replace(start, theta=start.theta + math.pi / 2)
    assert tr.program(data, off, Mode.FREE, slack=False).solve().status is ConicStatus.INFEASIBLE
    needs = tr.program(data, off, Mode.FREE).solve()
    assert needs.status is ConicStatus.SOLVED and tr.unpack(needs.x).slack["strain_min"] > 1e-3
    runs = {first: minimum_time(tr, data, off, ScpSettings(first_without_slack=first), time.perf_counter() + 60.0)
            for first in (True, False)}
    assert runs[True].status is runs[False].status is ScpStatus.CONVERGED
    assert runs[True].solution.splines.duration == pytest.approx(runs[False].solution.splines.duration, rel=1e-9)
    assert runs[True].trace.socps == runs[False].trace.socps + 1


def _tier(dQ: np.ndarray, Q: np.ndarray, margins: tuple[float, ...] = (0.5,)) -> tuple[int, int]:
    """(spectral auxiliaries used, linearization's auxiliaries used) of the elbow rate at two rate
    points (the first a knot) where the vehicle's Q and dQ/ds are ``Q``, ``dQ``: link
    directions (1, 0) and then (0, 1) with ``margins``, one of them linearized at most while
    the other's bound is not approached, limit 1 rad/s, T = 1 s."""
    D = len(margins)
    nvar = 14 + 4 * D
    pos = K.PointMap(np.tile(np.arange(6)[None, :, None], (2, 1, 1)), np.ones((2, 6, 1)), nvar)
    vel = K.PointMap(np.tile((6 + np.arange(6))[None, :, None], (2, 1, 1)), np.ones((2, 6, 1)), nvar)
    z = np.zeros(nvar)
    z[:4], z[6:10] = Q.ravel(), dQ.ravel()
    dirs = [K.RateDirection(u, 1.0, 1.5) for u in [(1.0, 0.0), (0.0, 1.0)][:D]]
    settings = PlannerSettings().socp_settings()
    blocks, used, exact = ER.linearized_blocks(pos, vel, dirs, np.array(margins), (1, 2), z, np.zeros(2, int), np.ones(1), np.ones(1), 1.0,
                                               np.array([13, 13]), np.arange(14, nvar), np.array([12, 12]), np.array([0]),
                                               near=settings.rate_near, all_near=settings.rate_all_near)
    assert blocks
    return used, exact


@pytest.mark.parametrize("omega,stretch,expected", [
    (0.05, 0.0, (1, 0)),   # far from every bound: the fixed spectral bound at the knot
    (0.6, 0.0, (2, 0)),    # a fast pure rotation: no elbow moves; the bound without rotation at every rate point
    (0.6, 0.3, (0, 4)),    # the links stretch near the limit: linearized
])
def test_the_elbow_rate_takes_the_cheapest_bound_the_reference_does_not_approach(omega, stretch, expected) -> None:
    psi = 0.4
    R = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
    J = np.array([[0.0, -1.0], [1.0, 0.0]])
    assert _tier(omega * J @ R + stretch * R, R) == expected


@pytest.mark.parametrize("stretch,expected", [
    (0.3, (2, 4)),  # the other direction's bound (margin 0.9) used to 67 %: it stays, one direction linearized
    (0.5, (0, 8)),  # used to 111 %: it would be active and conservative, so both directions are linearized
])
def test_the_directions_not_linearized_keep_their_bound_only_while_the_reference_does_not_approach_it(stretch, expected) -> None:
    psi = 0.4
    R = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
    J = np.array([[0.0, -1.0], [1.0, 0.0]])
    assert _tier(0.6 * J @ R + stretch * R, R, margins=(0.5, 0.9)) == expected


def test_the_polish_apart_from_the_free_iterations_gives_the_same_plan(door_solved) -> None:
    """``minimum_time(polish=False)`` then ``polished`` is ``minimum_time`` itself (the coarse
    grid's plan is polished only where it is kept, not before a finer grid starts from it)."""
    tr, data, start, outcome = door_solved
    free = minimum_time(tr, data, start, ScpSettings(), time.perf_counter() + 60.0, polish=False)
    assert free.status is ScpStatus.CONVERGED and not free.polished and outcome.polished
    done = polished(tr, data, free, ScpSettings(), time.perf_counter() + 60.0)
    assert done.polished and done.solution is not None and outcome.solution is not None
    assert done.solution.splines.duration == pytest.approx(outcome.solution.splines.duration, rel=1e-9)  # kept solvers: not bit-identical
    assert done.trace.socps == outcome.trace.socps > free.trace.socps


def test_a_coarse_plan_without_time_for_a_finer_grid_is_polished_and_kept(door_solved) -> None:
    """Less time left than the reserve for the coarse polish: no finer grid is tried, and the
    plan that is returned is the coarse one polished (a free-iteration plan is never the result)."""
    tr, data, start, outcome = door_solved
    door = load_request(ROOT / "configs/scenarios/door.toml")
    free = minimum_time(tr, data, start, ScpSettings(), time.perf_counter() + 60.0, polish=False)
    kept_tr, kept = _refined(door, data, tr, free, PlannerSettings(), time.perf_counter() + 30.0, None, reserve=60.0)
    assert kept_tr is tr and kept.polished and kept.solution is not None
    assert kept.solution.splines.duration == pytest.approx(outcome.solution.splines.duration, rel=1e-9)
