"""Solving a request with the IPOPT transcription: the solver cache, the refinement and retry
policy, and the outcome (``NlpOutcome`` with an ``NlpStatus``)."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from enum import Enum
from typing import Any, Mapping

import numpy as np

from planner.model.kinematics import Mat2
from planner.model.trajectory import Rescaled, evaluate, grid_duration, sample_times
from planner.ocp import ProblemData
from planner.request.parse import PlanRequest
from planner.settings import NlpSettings
from planner.solvers.nlp import NlpProblem, NlpTranscription
from planner.solvers.spline import PhaseSplines


def sampled_excess(traj: Any, request: PlanRequest, rate_hz: float) -> dict[str, float]:
    """Relative excess of the nonlinear limits (strains, elbow angles and rates) on a dense
    sample of ``traj``; empty when every one holds."""
    from planner.model.kinematics import singular_values

    v = request.vehicle
    lim = v.limits
    smp = evaluate(traj, v, sample_times(traj.duration, rate_hz))
    s1, s2 = singular_values(Mat2(*smp.channels[:, :4].T))
    out = {}
    checks = {
        "strain_min": (v.lambda_min - s2.min()) / v.lambda_min,
        "strain_max": (s1.max() - lim.lambda_max) / lim.lambda_max,
        "elbow_min": (lim.elbow_min - smp.elbows.min()) / lim.elbow_min if smp.elbows.size else -1.0,
        "elbow_max": (smp.elbows.max() - lim.elbow_max) / lim.elbow_max if smp.elbows.size else -1.0,
        "elbow_rate": (np.abs(smp.elbow_rates).max() - lim.elbow_rate_max) / lim.elbow_rate_max if smp.elbows.size else -1.0,
    }
    for name, value in checks.items():
        if value > 1e-7:
            out[name] = float(value)
    return out


class SolverCache:
    """Built IPOPT solvers, least recently used first out: a process holds at most
    ``maxsize`` of them (each keeps its CasADi function, a few MB), however many different
    structures or limits its requests bring."""

    def __init__(self, maxsize: int = 4) -> None:
        from collections import OrderedDict

        self.maxsize = maxsize
        self._items: "OrderedDict[Any, Any]" = OrderedDict()

    def __contains__(self, key: Any) -> bool:
        return key in self._items

    def __getitem__(self, key: Any) -> Any:
        self._items.move_to_end(key)
        return self._items[key]

    def __setitem__(self, key: Any, value: Any) -> None:
        self._items[key] = value
        self._items.move_to_end(key)
        while len(self._items) > self.maxsize:
            self._items.popitem(last=False)

    def __len__(self) -> int:
        return len(self._items)


def transcription_for(problem: NlpProblem, cache: Any) -> tuple[NlpTranscription, bool]:
    """The cached transcription of ``problem`` (built on first use); True when just built."""
    if cache is not None and problem in cache:
        return cache[problem], False
    tr = NlpTranscription(problem)
    if cache is not None:
        cache[problem] = tr
    return tr, True


class NlpStatus(str, Enum):
    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"  # IPOPT's local infeasibility: not a proof
    FAILED = "failed"


@dataclass(frozen=True, eq=False)
class NlpOutcome:
    """What one IPOPT solve (with its refinements and retries) gave."""

    status: NlpStatus
    message: str
    trajectory: PhaseSplines | None
    phases: list[dict[str, Any]]
    active: list[str]
    info: dict[str, Any]


def solve_nlp(
    request: PlanRequest,
    *,
    rate_hz: float = 50.0,
    cache: "SolverCache | dict[Any, Any] | None" = None,
    guess: Mapping[str, Any] | None = None,
    settings: NlpSettings | None = None,
    deadline: float | None = None,
) -> NlpOutcome:
    """Plan ``request`` with IPOPT. ``guess`` is a trajectory (``channels(t)``) with phase
    bounds (``phase_bounds()``), e.g. the convex planner's, or None for the default guess.

    When IPOPT fails (or reports local infeasibility) on the first transcription, the request
    is tried once more on a transcription with other segment counts (``retry_segments``): the
    problem is nonconvex and another grid often converges where the first did not.
    """
    settings = settings or NlpSettings()
    first = _solve_once(request, rate_hz, cache, guess, settings, deadline)
    if first.status is NlpStatus.OPTIMAL:
        return first
    for segments in settings.retry_segments:
        retry_settings = replace(settings, segments_per_phase=segments)
        built = cache is not None and NlpProblem.from_request(request, retry_settings) in cache
        # a new transcription's build cannot be interrupted: start one only with time for it
        # (measured: a retry begun 1 s before the limit overran a 10 s limit by 10 s)
        if deadline is not None and deadline - time.perf_counter() < (0.0 if built else settings.retry_min_left_s):
            break
        retry = _solve_once(request, rate_hz, cache, None, retry_settings, deadline)
        retry.info["retried_after"] = first.message
        retry.info["iterations"] += first.info["iterations"]
        retry.info["solve_time_s"] += first.info["solve_time_s"]
        if retry.status is NlpStatus.OPTIMAL:
            return retry
    return first


def _solve_once(
    request: PlanRequest,
    rate_hz: float,
    cache: "SolverCache | dict[Any, Any] | None",
    guess_traj: Any,
    settings: NlpSettings,
    deadline: float | None,
) -> NlpOutcome:
    data = ProblemData.of(request)
    problem = NlpProblem.of(request, data, settings)
    tr, built = transcription_for(problem, cache)
    params = tr.parameters(data)
    guess = tr.initial_guess(request) if guess_traj is None else tr.guess_from(guess_traj)
    raw = tr.solve(params, guess, deadline)
    total_iterations, total_time, refinements = raw.iterations, raw.solve_time_s, 0
    while True:
        violations = tr.violations(raw.g)
        traj = tr.trajectory(raw.solution)
        duration = grid_duration(traj.duration, rate_hz)
        grid = Rescaled(traj, duration)
        excess = sampled_excess(grid, request, 2 * rate_hz)
        if not (raw.success and not violations and excess) or refinements >= settings.max_refinements:
            break
        if deadline is not None and time.perf_counter() >= deadline:
            break
        # the nonlinear limits hold at the checkpoints but not everywhere between them: solve
        # again with larger margins, from this solution
        refinements += 1
        settings = replace(
            settings,
            strain_margin=settings.strain_margin * 3,
            rate_safety=1 - (1 - settings.rate_safety) * 2,
        )
        problem = NlpProblem.of(request, data, settings)
        tr, built_again = transcription_for(problem, cache)
        built = built or built_again
        raw = tr.solve(tr.parameters(data), raw.solution, deadline)
        total_iterations += raw.iterations
        total_time += raw.solve_time_s
    info = {
        "name": "ipopt",
        "return_status": raw.return_status,
        "iterations": total_iterations,
        "solve_time_s": total_time,
        "build_time_s": tr.build_time_s if built else 0.0,
        "refinements": refinements,
        "optimized_duration": traj.duration,
        "segments_per_phase": settings.segments_per_phase,
        "constraints": int(len(tr.lbg)),
        "variables": int(tr.w_layout.size),
    }
    if raw.success and not violations and not excess:
        status, message = NlpStatus.OPTIMAL, "optimal"
    elif raw.success and not violations:
        status = NlpStatus.FAILED
        message = "limits exceeded between checkpoints after refinement: " + ", ".join(f"{k} ({v:.3g})" for k, v in excess.items())
    elif "Infeasible" in raw.return_status:
        status = NlpStatus.INFEASIBLE
        message = "IPOPT found the problem locally infeasible; most violated: " + (
            ", ".join(f"{n} ({v:.3g})" for n, v in violations[:3]) or "none (converged to a point of minimal infeasibility)")
    else:
        status = NlpStatus.FAILED
        message = f"IPOPT stopped ({raw.return_status}); most violated: " + (
            ", ".join(f"{n} ({v:.3g})" for n, v in violations[:3]) or "none"
        )
    return NlpOutcome(status, message, traj, tr.phase_times(raw.solution), tr.active(raw.g), info)


__all__ = ["NlpOutcome", "NlpStatus", "SolverCache", "sampled_excess", "solve_nlp", "transcription_for"]
