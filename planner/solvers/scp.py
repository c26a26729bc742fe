"""Sequential convex programming: SOCPs around a moving reference, then an exact polish.

Minimum time: free-duration SOCPs (``Mode.FREE``) from the guess, each around the previous
solution, with a trust region on the durations that grows while the linearized velocity
continuity stays accurate and shrinks when the merit (total duration + penalized slack and
continuity error) does not improve — so the loop cannot cycle: it ends when the total
duration changes by less than ``tol`` (relative), when the trust region has shrunk below
``min_trust``, or at ``max_iterations``. Then one fixed-ratio SOCP (durations a common multiple
of the last ones) makes continuity and the goal exact; the reference angles are updated and it
is repeated while it still shortens the plan.

Minimum effort: durations fixed (``tau = 1``) at the given total, split like the minimum-time
plan; the fixed-ratio SOCP is repeated with updated reference angles until the effort settles.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any, Callable

import numpy as np

from planner.ocp import ProblemData
from planner.request.parse import Objective
from planner.settings import ScpSettings
from planner.solvers.conic import ConicStatus
from planner.solvers.socp import Mode, Reference, SocpSolution, SocpTranscription


class ScpStatus(str, Enum):
    CONVERGED = "converged"
    INFEASIBLE = "infeasible"  # a subproblem, or slack that would not vanish
    FAILED = "failed"  # solver failure or out of time
    STOPPED = "stopped"  # a plan, not converged: the free iterations stopped to leave the polish its time


@dataclass
class ScpTrace:
    iterations: int = 0
    socps: int = 0
    conic_iterations: int = 0
    solve_time_s: float = 0.0
    history: list[tuple[float, float, float]] = field(default_factory=list)  # (total s, slack, continuity m/s)

    def merged(self, later: "ScpTrace") -> "ScpTrace":
        """This trace followed by ``later`` (counts and times added up)."""
        return ScpTrace(self.iterations + later.iterations, self.socps + later.socps, self.conic_iterations + later.conic_iterations,
                        self.solve_time_s + later.solve_time_s, self.history + later.history)


@dataclass(frozen=True, eq=False)
class ScpOutcome:
    status: ScpStatus
    message: str
    solution: SocpSolution | None
    reference: Reference | None
    trace: ScpTrace
    worst: dict[str, float] = field(default_factory=dict)  # slack per family at the end
    program: Any = None  # the SOCP (a ConicProgram) that gave ``solution``: which constraints are active
    polished: bool = True  # False: ``solution`` is the free iterations' plan, not yet polished (``scp.polished``)


Progress = Callable[[int, float, float], None]  # (iteration, total duration s, violation)


def _remaining(deadline: float) -> float:
    return deadline - time.perf_counter()


def _solve(tr: SocpTranscription, data: ProblemData, ref: Reference, mode: Mode, trace: ScpTrace, deadline: float,
           objective: Objective = Objective.TIME, trust: float = 0.3, angle_trust: float = 0.3, tol: float = 1e-8,
           slack: bool = True):
    prog = tr.program(data, ref, mode, trust=trust, angle_trust=angle_trust, objective=objective, slack=slack)
    res = prog.solve(time_limit_s=max(_remaining(deadline), 1e-3), reuse=tr.reuse, tol=tol)
    trace.socps += 1
    trace.conic_iterations += res.iterations
    trace.solve_time_s += res.solve_time_s
    return res, (tr.unpack(res.x) if res.status is ConicStatus.SOLVED else None), prog


def _stalled(history: list[tuple[float, float, float]], settings: ScpSettings) -> bool:
    """The last ``stall_iterations`` free solves left slack and moved neither it (1 %) nor the
    duration (``tol``): the iteration sits at a fixed point of its own linearization."""
    n = settings.stall_iterations
    if n <= 0 or len(history) < n:
        return False
    last = history[-n:]
    slacks = [h[1] for h in last]
    totals = [h[0] for h in last]
    return (min(slacks) > settings.slack_tol and max(slacks) - min(slacks) <= 0.01 * max(slacks)
            and max(totals) - min(totals) <= settings.tol * max(totals))


def minimum_time(tr: SocpTranscription, data: ProblemData, ref: Reference, settings: ScpSettings, deadline: float,
                 progress: Progress | None = None, polish: bool = True,
                 refined_later: Callable[[Any], bool] | None = None) -> ScpOutcome:
    """The free-duration iterations from ``ref``, then (with ``polish``) the fixed-ratio polish
    of their best plan; without it the outcome is that free plan (``ScpOutcome.polished``
    False), for ``polished`` later or as the start of a finer grid. ``refined_later(splines)``:
    whether a finer grid will start from that iterate; then the iterations stop at
    ``settings.coarse_tol`` (the finer grid converges to ``tol`` itself)."""
    trace = ScpTrace()
    trust = settings.trust
    best: tuple[float, SocpSolution, Reference, Any] | None = None  # (total s, solution, its reference, its program)
    merit_prev = np.inf
    retries = 0
    sol: SocpSolution | None = None
    slack_free = settings.first_without_slack  # the free SOCPs without slack while their reference is a feasible plan
    status, message = ScpStatus.FAILED, "no iteration"
    longest = 0.0  # s, the longest free SOCP so far (assembly and solve)
    for it in range(settings.max_iterations):
        # with a plan in hand, the free SOCPs end early enough to leave the polish its time
        reserve = polish_reserve(settings, longest) if best is not None else 0.0
        stop_at = deadline - reserve
        if _remaining(stop_at) <= 0:
            status, message = ((ScpStatus.STOPPED, _stopped(it, reserve)) if best is not None
                               else (ScpStatus.FAILED, "time limit reached during the free-duration iterations"))
            break
        exact = ref.exact_rates or not tr.rate_dirs  # this SOCP's elbow-rate restriction is exact at its reference
        t_socp = time.perf_counter()
        res, sol, prog = _solve(tr, data, ref, Mode.FREE, trace, stop_at, trust=trust, angle_trust=settings.angle_trust,
                             tol=settings.free_tol, slack=not slack_free)
        if sol is None and slack_free and "Time" not in res.solver_status and _remaining(stop_at) > 0:
            slack_free = False  # this program needs slack after all: the same one again with it
            longest = max(longest, time.perf_counter() - t_socp)
            t_socp = time.perf_counter()
            res, sol, prog = _solve(tr, data, ref, Mode.FREE, trace, stop_at, trust=trust, angle_trust=settings.angle_trust,
                                    tol=settings.free_tol)
        longest = max(longest, time.perf_counter() - t_socp)  # of one SOCP: the polish is one
        trace.iterations += 1
        if sol is None and best is not None and "Time" in res.solver_status:
            status, message = ScpStatus.STOPPED, _stopped(it, reserve)
            break
        if (sol is None and res.status is ConicStatus.FAILED and "Time" not in res.solver_status and best is not None
                and retries < 2 and _remaining(deadline) > 0):
            retries += 1  # a numerical stop of the conic solver: try again from the same reference in a smaller region
            trust *= 0.5
            continue
        if sol is None:
            if res.status is ConicStatus.INFEASIBLE:
                status, message = ScpStatus.INFEASIBLE, f"convex subproblem infeasible at iteration {it + 1} ({res.solver_status})"
            else:
                status, message = ScpStatus.FAILED, f"conic solver stopped ({res.solver_status}) at iteration {it + 1}"
            break
        retries = 0
        total = sol.splines.duration
        slack = sum(sol.slack.values())
        cont = sol.splines.continuity_error()
        trace.history.append((total, slack, cont))
        if progress is not None:
            progress(it + 1, total, max(slack, cont))
        merit = total + tr.settings.slack_weight * slack + 10.0 * cont
        prev_total = ref.splines.duration
        step = abs(total - prev_total) / max(prev_total, 1e-9)
        if merit <= merit_prev + 1e-9 * abs(merit_prev if np.isfinite(merit_prev) else 1.0):
            hit = np.any(np.abs(sol.splines.T / ref.splines.T - 1) > 0.9 * trust)
            if cont < settings.continuity_tol and hit:
                trust = min(trust * 1.5, settings.max_trust)
            elif cont > 10 * settings.continuity_tol:
                trust = max(trust * 0.5, settings.min_trust)
        else:
            trust *= 0.5
        merit_prev = min(merit, merit_prev)
        slack_free = slack <= settings.slack_tol
        # from the first plan without slack on, the elbow rate is linearized about the iterate
        ref = tr.reference(sol.splines, previous=ref, exact_rates=ref.exact_rates or slack <= settings.slack_tol)
        if slack <= settings.slack_tol and (best is None or total < best[0]):
            best = (total, sol, ref, prog)
        coarse = refined_later is not None and step < settings.coarse_tol and refined_later(sol.splines)
        if slack <= settings.slack_tol and (step < settings.tol or coarse) and exact:
            status, message = ScpStatus.CONVERGED, f"converged in {it + 1} SOCPs"
            break
        if trust < settings.min_trust:
            status, message = (ScpStatus.CONVERGED, "trust region collapsed") if slack <= settings.slack_tol else (
                ScpStatus.INFEASIBLE, "trust region collapsed with slack left")
            break
        if best is None and _stalled(trace.history, settings):
            status, message = ScpStatus.INFEASIBLE, f"stalled with slack left ({settings.stall_iterations} SOCPs without progress)"
            break
    else:
        status, message = (ScpStatus.CONVERGED, "iteration limit") if best is not None else (ScpStatus.INFEASIBLE, "iteration limit with slack left")
    if status is ScpStatus.CONVERGED and best is None:
        status = ScpStatus.INFEASIBLE
    if best is None:
        worst = sol.slack if sol is not None else {}
        return ScpOutcome(status, message, None, ref, trace, dict(worst))
    free_total, sol, ref, prog = best
    done = ScpStatus.STOPPED if status is ScpStatus.STOPPED else ScpStatus.CONVERGED
    free = ScpOutcome(done, message, sol, ref, trace, program=prog, polished=False)
    return polished(tr, data, free, settings, deadline) if polish else free


def polish_reserve(settings: ScpSettings, longest_socp_s: float) -> float:
    """The time (s) the free iterations leave for the polish once they have a plan: the
    settings' multiple of their longest SOCP, at least ``polish_reserve_s``."""
    return max(settings.polish_reserve_socps * longest_socp_s, settings.polish_reserve_s)


def _stopped(socps: int, reserve: float) -> str:
    return (f"stopped after {socps} free SOCP{'s' if socps != 1 else ''}, {1000 * reserve:.0f} ms before the time limit, to polish the best plan "
            "without slack so far (not converged)")


def polished(tr: SocpTranscription, data: ProblemData, free: ScpOutcome, settings: ScpSettings, deadline: float) -> ScpOutcome:
    """The free iterations' plan ``free`` polished: durations a common multiple of the
    reference's, exact continuity and goal, the elbow rate inside between the rate points."""
    assert free.solution is not None and free.reference is not None
    trace, message, sol, ref = free.trace.merged(ScpTrace()), free.message, free.solution, free.reference  # free's own trace stays as it is
    free_total = sol.splines.duration
    best, used_prog = None, None
    for _ in range(settings.polish_rounds):
        if _remaining(deadline) <= 0:
            break
        res, cand, prog = _solve(tr, data, ref, Mode.FIXED_RATIO, trace, deadline)
        if cand is None:
            break
        if best is not None and cand.splines.duration >= best.splines.duration:
            break
        best, used_prog = cand, prog
        ref = tr.reference(cand.splines, previous=ref, goal_angles=ref.goal_angles)
        # another round only while the polish moved the plan away from the free solution
        if abs(cand.splines.duration - free_total) <= settings.tol * free_total:
            break
        free_total = cand.splines.duration
    if best is None:
        why = "no time was left for the fixed-ratio polish" if _remaining(deadline) <= 0 else "the fixed-ratio polish failed"
        return ScpOutcome(ScpStatus.FAILED, f"{message}; {why}", None, ref, trace)
    best, used_prog, ref = _rates_inside(tr, data, ref, best, used_prog, Objective.TIME, trace, deadline)
    done = ScpStatus.STOPPED if free.status is ScpStatus.STOPPED else ScpStatus.CONVERGED
    return ScpOutcome(done, message, best, ref, trace, program=used_prog)


def _rates_inside(tr: SocpTranscription, data: ProblemData, ref: Reference, sol: SocpSolution, prog: Any, objective: Objective,
                  trace: ScpTrace, deadline: float, rounds: int = 3) -> tuple[SocpSolution, Any, Reference]:
    """The final plan with its elbow rates at most the limit between the rate points too: while
    a dense check finds an excess, the fixed-ratio solve again with the linearized limit
    lowered by it; a minimum-time plan from rest that still exceeds is slowed down uniformly
    (which lowers every rate and keeps every other constraint)."""
    excess = tr.elbow_rate_excess(sol.splines)
    for _ in range(rounds):
        if excess <= 1.0 or not ref.exact_rates or _remaining(deadline) <= 0:
            break
        trial = replace(ref, rate_scale=ref.rate_scale / excess * (1 - 1e-4))
        _, cand, p = _solve(tr, data, trial, Mode.FIXED_RATIO, trace, deadline, objective=objective)
        if cand is None:
            break
        sol, prog, ref = cand, p, trial
        excess = tr.elbow_rate_excess(sol.splines)
    if excess > 1.0 and objective is Objective.TIME and not data.start_moving:
        sol = replace(sol, splines=sol.splines.scaled(excess * (1 + 1e-6)))
    return sol, prog, ref


def minimum_effort(tr: SocpTranscription, data: ProblemData, ref: Reference, settings: ScpSettings, deadline: float) -> ScpOutcome:
    """Durations fixed at ``ref.splines.T`` (tau = 1): repeat the effort SOCP with updated
    reference angles until the effort changes by less than ``tol``."""
    trace = ScpTrace()
    prev, sol, used_prog = np.inf, None, None
    tr_fixed = tr
    for _ in range(max(settings.polish_rounds, 4)):
        if _remaining(deadline) <= 0:
            break
        res, cand, prog = _solve(tr_fixed, data, ref, Mode.FIXED_RATIO, trace, deadline, objective=Objective.EFFORT)
        trace.iterations += 1
        if cand is None:
            if sol is None:
                status = ScpStatus.INFEASIBLE if res.status is ConicStatus.INFEASIBLE else ScpStatus.FAILED
                return ScpOutcome(status, f"effort subproblem: {res.solver_status}", None, ref, trace)
            break
        sol, used_prog = cand, prog
        ref = tr.reference(cand.splines, previous=ref, goal_angles=ref.goal_angles)
        if abs(prev - res.objective) <= settings.tol * max(abs(res.objective), 1e-9):
            break
        prev = res.objective
    if sol is None:
        return ScpOutcome(ScpStatus.FAILED, "time limit reached", None, ref, trace)
    sol, used_prog, ref = _rates_inside(tr, data, ref, sol, used_prog, Objective.EFFORT, trace, deadline)
    return ScpOutcome(ScpStatus.CONVERGED, f"effort settled after {trace.iterations} SOCPs", sol, ref, trace, program=used_prog)
