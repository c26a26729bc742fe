"""IPOPT on the convex planner's grid (issue 23, section 1): the NLP's trajectory model is the
convex planner's (piecewise-constant acceleration, the same segments), so the convex plan is a
point of the NLP, the polish starts from it and lands next to it, and IPOPT alone is not longer
by construction of its grid."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import ROOT

from planner.api import Planner
from planner.ocp import ProblemData
from planner.request.parse import load_request
from planner.settings import NlpSettings, PlannerSettings
from planner.solvers.nlp import NlpProblem, NlpTranscription
from planner.solvers.spline import PhaseSplines

PAPER = ROOT / "configs" / "scenarios" / "paper_experiment.toml"


def test_a_phase_spline_is_a_point_of_the_nlp_exactly():
    """guess_from -> decision_vector -> unscaled -> trajectory gives the same splines back."""
    request = load_request(PAPER)
    data = ProblemData.of(request)
    N = 7
    tr = NlpTranscription(NlpProblem.of(request, data, replace(NlpSettings(), segments_per_phase=N)))
    rng = np.random.default_rng(3)
    P = data.phases
    splines = PhaseSplines(rng.normal(size=(6, P * (N + 1))), rng.normal(size=(6, P * (N + 1))), rng.uniform(1, 5, P), N)
    guess = tr.guess_from(splines)
    w, tnom = tr.decision_vector(guess)
    back = tr.trajectory(tr.unscaled(w, tnom))
    assert np.allclose(back.X, splines.X) and np.allclose(back.V, splines.V) and np.allclose(back.T, splines.T)
    t = np.linspace(0, splines.duration, 97)
    for a, b in zip(back.channels(t), splines.channels(t), strict=True):
        assert np.allclose(a, b)


def test_a_spline_on_another_grid_is_resampled_at_the_knots():
    request = load_request(PAPER)
    data = ProblemData.of(request)
    tr = NlpTranscription(NlpProblem.of(request, data, replace(NlpSettings(), segments_per_phase=6)))
    other = PhaseSplines(np.zeros((6, data.phases * 4)), np.zeros((6, data.phases * 4)), np.full(data.phases, 2.0), 3)
    guess = tr.guess_from(other)
    assert guess["X"].shape == (12, data.phases * 7)
    with pytest.raises(ValueError, match="guess: 2 phases, the transcription has 1"):
        tr.guess_from(PhaseSplines(np.zeros((6, 8)), np.zeros((6, 8)), np.ones(2), 3))


@pytest.fixture(scope="module")
def paper_plans():
    request = load_request(PAPER)
    base = PlannerSettings(time_limit_s=60.0)
    default = Planner(base).plan(request)
    polished = Planner(replace(base, polish=True)).plan(request)
    ipopt = Planner(base).plan(request, method="ipopt")
    return default, polished, ipopt


def test_the_polish_starts_at_the_convex_plan_and_lands_beside_it(paper_plans):
    default, polished, _ = paper_plans
    assert default.ok and polished.ok
    assert polished.plan["duration"] <= default.plan["duration"]  # kept only when shorter
    # the NLP's optimum from the convex plan on its grid: not the 13 % longer plan of a grid of its own
    solver = polished.plan["solver"]
    kept = solver.get("after") == "polish of the convex plan"
    polish_s = polished.plan["duration"] if kept else solver["polish_duration_s"]  # a verified polish, kept or not
    assert polish_s <= default.plan["duration"] * 1.005, polished.plan["solver"].get("polish")


def test_ipopt_alone_is_within_a_few_percent_of_the_convex_plan(paper_plans):
    default, _, ipopt = paper_plans
    assert ipopt.ok and ipopt.plan["verification"]["passed"]
    assert ipopt.plan["duration"] <= default.plan["duration"] * 1.03


def test_the_nlp_grid_is_the_convex_one_when_its_build_fits():
    """The build of the NLP cannot be interrupted: the convex plan's grid when twice its
    estimated build fits in the time left, else the NLP's own, else none (said why)."""
    from types import SimpleNamespace

    from planner.solvers.solve import NLP_BUILD_S_PER_SEGMENT, _nlp_grid

    request = load_request(PAPER)
    settings = PlannerSettings()
    own = settings.nlp.segments_per_phase
    grid = SimpleNamespace(segments=48)
    build = lambda n: NLP_BUILD_S_PER_SEGMENT * 3 * n  # noqa: E731  three phases
    chosen, _ = _nlp_grid(request, 3, settings, None, 2 * build(48) + 0.1, grid)
    assert chosen is not None and chosen.nlp.segments_per_phase == 48
    chosen, _ = _nlp_grid(request, 3, settings, None, 2 * build(own) + 0.1, grid)
    assert chosen is not None and chosen.nlp.segments_per_phase == own
    chosen, why = _nlp_grid(request, 3, settings, None, 2 * build(own) - 0.1, grid)
    assert chosen is None and why == f"{2 * build(own) - 0.1:.2f} s left, its solver build alone takes about {build(own):.1f} s"
    chosen, _ = _nlp_grid(request, 3, settings, None, 2 * build(own) + 0.1, None)
    assert chosen is not None and chosen.nlp.segments_per_phase == own
