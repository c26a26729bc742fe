"""The solve policy: which solver runs when, within a time limit, and what the answer is.

``plan_optimal`` answers within ``time_limit_s`` with one of
- a verified plan (status ``optimal``),
- ``infeasible``, only with a reason in numbers: the pre-checks (``planner.request.feasibility``) or,
  for minimum effort, a requested duration below the lower bound,
- ``failed``, naming the most violated constraint family (or the failed verification check).

Order: pre-checks; the convex planner (SCP, ``planner.solvers.scp``) from the initial guess (or a
warm start); the plan document, checked by the independent verifier; IPOPT
(``planner.solvers.nlp``) as the fallback when the convex planner gives no verified plan, and as the
optional polish from the convex solution, kept only when it is verified and shorter.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping

import numpy as np

from planner.documents.plan_document import PlanDocument, PlanTrajectory
from planner.documents.plan_file import PlanStatus, build_plan
from planner.documents.result import PlanResult
from planner.errors import BadInput, Infeasible
from planner.formats.bounds import check_samples
from planner.model.kinematics import channels_of, q_matrix
from planner.model.trajectory import grid_duration, on_plan_grid
from planner.ocp import ProblemData
from planner.request.feasibility import check_request
from planner.request.parse import Objective, PlanRequest
from planner.settings import PlannerSettings
from planner.solvers.guess import initial_guess
from planner.solvers.nlp_solve import NlpStatus, SolverCache, solve_nlp
from planner.solvers.scp import ScpStatus, minimum_effort, minimum_time, polished
from planner.solvers.socp import NOT_LIMITS, SocpTranscription
from planner.solvers.spline import PhaseSplines, SampledChannels, resample_phases

Progress = Callable[[str, int, float, float], None]  # (stage, iteration, duration s, violation)


def lower_bound(request: PlanRequest, samples: int = 720) -> float | None:
    """A lower bound (s) on the duration of any plan: the rest-to-rest time, on a straight
    line under v_max and a_max, of the cell that travels farthest, or the largest elbow
    angle change over the elbow-rate limit, whichever is longer. A free goal rotation or
    strain axis is minimized over a grid of ``samples`` angles, less the grid's possible miss
    (its step times the largest cell radius, over v_max), so the value stays a bound. None when
    the goal strains or translation are free."""
    g = request.goal
    if g.lambda1 is None or g.lambda2 is None or g.d is None:
        return None
    l1, l2, goal_d = g.lambda1, g.lambda2, g.d
    v = request.vehicle
    ref = v.reference
    q0 = request.start.vector()
    start = np.array([q_matrix(*q0[:4]).apply(*p) for p in ref]) + q0[4:6]
    sr = np.array([g.sigma_r]) if g.sigma_r is not None else np.linspace(-math.pi, math.pi, samples, endpoint=False)
    isotropic = l1 == l2
    sd = np.array([g.sigma_d if g.sigma_d is not None else 0.0]) if (g.sigma_d is not None or isotropic) else np.linspace(0, math.pi, samples // 2, endpoint=False)
    R, D = np.meshgrid(sr, sd, indexing="ij")
    m = q_matrix(l1, l2, R.ravel(), D.ravel())
    gx = m.m11[:, None] * ref[:, 0] + m.m12[:, None] * ref[:, 1] + goal_d[0]
    gy = m.m21[:, None] * ref[:, 0] + m.m22[:, None] * ref[:, 1] + goal_d[1]
    dist = np.hypot(gx - start[:, 0], gy - start[:, 1]).max(axis=1)  # farthest cell per candidate
    miss = 0.0
    if len(sr) > 1 or len(sd) > 1:
        step = 2 * math.pi / samples
        miss = step * float(np.linalg.norm(ref, axis=1).max()) * max(l1, l2)
    D_min = max(float(dist.min()) - miss, 0.0)
    vm, am = v.limits.v_max, v.limits.a_max
    travel = D_min / vm + vm / am if D_min >= vm * vm / am else 2 * math.sqrt(D_min / am)
    return max(travel, _elbow_bound(request, q0, l1, l2, sd if len(sd) == 1 else None))


def _elbow_bound(request: PlanRequest, q0: np.ndarray, l1: float, l2: float, sigma_d: np.ndarray | None) -> float:
    """Each elbow's angle change from start to goal over the elbow-rate limit (s), the largest
    over the links; 0 when the goal shape is not fixed (a free strain axis). Link lengths do
    not depend on the rotation, so a free goal rotation does not matter."""
    v = request.vehicle
    if sigma_d is None or not v.links:
        return 0.0
    ref = v.reference
    index = {c.id: k for k, c in enumerate(v.cells)}
    q_start, q_goal = q_matrix(*q0[:4]), q_matrix(l1, l2, 0.0, float(sigma_d[0]))
    worst = 0.0
    for link in v.links:
        a = ref[index[link.cell]] - ref[index[link.neighbor]]
        reach = link.reach(v.cell_radius)
        angles = [2 * math.asin(min(1.0, math.hypot(*q.apply(*a)) / (2 * reach))) for q in (q_start, q_goal)]
        worst = max(worst, abs(angles[1] - angles[0]))
    return worst / v.limits.elbow_rate_max


def warm_trajectory(plan: PlanDocument | Mapping[str, Any], phases: int) -> SampledChannels:
    """The trajectory of a previous plan with ``phases`` phases; ``BadInput`` naming the field
    of a plan that does not fit the plan format, ``ValueError`` naming what does not fit the
    request."""
    doc = PlanTrajectory.of(plan, "warm start")
    t = doc.samples.times()
    q = doc.samples.coordinates()
    bounds = np.array([0.0] + [p.t1 for p in doc.phases])
    if len(t) < 3:
        raise ValueError(f"warm start: {len(t)} samples, at least 3 needed")
    if len(doc.phases) != phases:
        raise ValueError(f"warm start: the plan has {len(doc.phases)} phases, the request {phases}")
    if not np.all(np.isfinite(bounds)) or not np.all(np.diff(bounds) > 0):
        raise ValueError("warm start: empty or unordered phases")
    x = channels_of(q)
    return SampledChannels(t, x, np.gradient(x, t, axis=0), bounds)


def _document(request: PlanRequest, traj: Any, phase_bounds: np.ndarray, rate_hz: float, solver: dict[str, Any],
              status: PlanStatus, message: str, active: list[str]) -> dict[str, Any]:
    from planner.verdict import apply_verdict
    from planner.verification import verify_document

    grid, samples = on_plan_grid(traj, request.vehicle, rate_hz, request.start.vector())
    k = grid.duration / traj.duration
    phases = [{"region": p, "t0": float(phase_bounds[p] * k), "t1": float(phase_bounds[p + 1] * k)} for p in range(len(phase_bounds) - 1)]
    doc = build_plan(request, samples, status=status, method="ocp", rate_hz=rate_hz, solver=solver, phases=phases,
                     active_constraints=active, message=message, arrays=True)
    report = verify_document(doc)  # on the arrays: no list per sample is made for it
    apply_verdict(doc, report)
    return doc


def _status(doc: dict[str, Any]) -> PlanStatus:
    return PlanStatus(doc["status"])


@dataclass
class _Attempts:
    """What each solver tried, for the message of a failure."""

    notes: list[str] = field(default_factory=list)


def plan_optimal(
    request: PlanRequest,
    *,
    rate_hz: float = 50.0,
    settings: PlannerSettings | None = None,
    warm_start: PlanDocument | Mapping[str, Any] | SampledChannels | None = None,
    nlp_cache: SolverCache | dict[Any, Any] | None = None,
    progress: Progress | None = None,
    method: str = "ocp",
    limit_of_s: float | None = None,
) -> PlanResult:
    """Plan ``request`` by optimal control (``method`` "ocp": convex planner with the IPOPT
    fallback; "ipopt": IPOPT alone). See the module docstring for the answer's forms; the
    plan's sample tables are numpy arrays (``Planner.plan`` makes them lists).
    ``limit_of_s``: the user's time limit (s) when ``settings.time_limit_s`` is a share of it
    (one route of a map), for the messages."""
    settings = settings or PlannerSettings()
    t_start = time.perf_counter()
    deadline = t_start + settings.time_limit_s
    try:
        check_request(request)
    except Infeasible as exc:
        return PlanResult(PlanStatus.INFEASIBLE, str(exc), None, {"stage": "precheck"})
    # under the request's own limits: a bound on any plan (from rest: none for a moving start)
    lb = lower_bound(request) if not request.start_moving else None
    document_request = request  # the plan records (and the verifier checks) the request's limits
    request = replace(request, vehicle=request.vehicle.with_limits(request.limits.planning()))
    data = ProblemData.of(request)
    if lb is not None:
        check_samples(lb, rate_hz, "plan (from the lower bound on its duration)")
    attempts = _Attempts()
    info: dict[str, Any] = {"lower_bound_s": lb}
    warm_traj = _usable_warm_start(warm_start, data, info)
    best: dict[str, Any] | None = None
    if data.objective is Objective.EFFORT and lb is not None and data.duration is not None and data.duration < lb * (1 - 1e-9):
        return PlanResult(PlanStatus.INFEASIBLE, f"objective.duration {data.duration:.3f} s is below the lower bound {lb:.3f} s "
                          "(rest-to-rest time of the farthest-travelling cell at v_max and a_max, or the largest elbow angle change "
                          "at elbow_rate_max)", None, {**info, "stage": "lower_bound"})
    if request.start_moving and (method == "ipopt" or settings.disable_scp):
        return PlanResult(PlanStatus.FAILED, "start_velocity: a moving start is planned by the convex planner only "
                          "(method \"ocp\"); IPOPT plans start at rest", None, {**info, "stage": "method"})
    if method == "ipopt" or settings.disable_scp:
        return _nlp_result(request, document_request, rate_hz, settings, nlp_cache, warm_traj, deadline, t_start, lb, info, attempts)

    tr, socp, outcome = _convex_outcome(request, data, settings, warm_traj, deadline, progress, lb, info)
    if data.start_moving and outcome.solution is not None and data.objective is Objective.TIME:
        outcome = _on_the_grid(tr, data, outcome, rate_hz, request, settings, deadline)
    trace = outcome.trace
    best = _convex_document(document_request, tr, socp, outcome, rate_hz, lb, t_start, attempts)

    ok = best is not None and _status(best) is PlanStatus.OPTIMAL
    best_plan: dict[str, Any] = best if best is not None else {}
    # the polish shortens a minimum-time plan; a minimum-effort plan has its duration fixed
    want_nlp = (not ok and settings.fallback) or (ok and settings.polish and data.objective is Objective.TIME)
    if want_nlp and data.start_moving:
        attempts.notes.append(f"IPOPT {'polish' if ok else 'fallback'} skipped: its transcription starts at rest")
        want_nlp = False
    left = deadline - time.perf_counter()
    grid_traj = outcome.solution.splines if outcome.solution is not None else (
        outcome.reference.splines if outcome.reference is not None else None)
    if want_nlp:
        nlp_settings, why = _nlp_grid(request, data.phases, settings, nlp_cache, left, grid_traj)
        if nlp_settings is None:
            attempts.notes.append(f"IPOPT {'polish' if ok else 'fallback'} skipped: {why}")
            want_nlp = False
        else:
            settings = nlp_settings
    if want_nlp:
        # a stalled convex iteration sits at a fixed point that is no better a start for IPOPT
        # than its own guess (measured: the depot's stalled pair is solved from IPOPT's guess only)
        stalled = outcome.solution is None and outcome.message.startswith("stalled")
        guess_traj = outcome.solution.splines if outcome.solution is not None else (
            outcome.reference.splines if outcome.reference is not None and not stalled else None)
        nlp = _nlp_result(request, document_request, rate_hz, settings, nlp_cache, guess_traj, deadline, t_start, lb, info, attempts,
                          role="polish" if ok else "fallback")
        nlp_plan = nlp.plan if nlp.status is PlanStatus.OPTIMAL else None
        if nlp_plan is not None and (not ok or nlp_plan["duration"] < best_plan["duration"]):
            nlp_plan["solver"]["after"] = "polish of the convex plan" if ok else "; ".join(attempts.notes)
            return nlp
        if ok:
            if nlp_plan is not None:
                best_plan["solver"]["polish_duration_s"] = nlp_plan["duration"]
            best_plan["solver"]["polish"] = (f"IPOPT polish not kept: {nlp_plan['duration']:.3f} s is not shorter" if nlp_plan is not None
                                             else f"IPOPT polish not kept ({nlp.status.value}: {nlp.message[:200]})")
        elif nlp.plan is not None and best is None:
            best = nlp.plan
    if ok:
        return PlanResult(PlanStatus.OPTIMAL, best_plan.get("message") or "optimal", best, {**info, "solve_time_s": trace.solve_time_s})
    message = "no verified plan: " + "; ".join(attempts.notes or ["no solver ran"])
    if time.perf_counter() >= deadline:
        share = limit_of_s is not None and settings.time_limit_s < limit_of_s - 1e-9
        message += (f" ({settings.time_limit_s:.1f} s of the {limit_of_s:g} s time limit reached)" if share
                    else f" (time limit {settings.time_limit_s:g} s reached)")
    if best is not None:
        best["status"] = PlanStatus.FAILED.value
        best["message"] = message
    return PlanResult(PlanStatus.FAILED, message, best, info)


def _usable_warm_start(warm_start: PlanDocument | Mapping[str, Any] | SampledChannels | None, data: ProblemData,
                       info: dict[str, Any]) -> SampledChannels | None:
    """The warm start as a trajectory with the request's phases, or None (why, in ``info``)."""
    if isinstance(warm_start, SampledChannels):  # a trajectory already (e.g. the rest of a running plan)
        bounds = warm_start.bounds
        if bounds is None or len(bounds) != data.phases + 1:
            info["warm_start"] = f"unusable, ignored: {0 if bounds is None else len(bounds) - 1} phases, the request {data.phases}"
            return None
        return warm_start
    if warm_start is not None:
        try:
            return warm_trajectory(warm_start, data.phases)
        except (ValueError, BadInput) as exc:
            info["warm_start"] = f"unusable, ignored: {exc}"
    return None


def _convex_outcome(request: PlanRequest, data: ProblemData, settings: PlannerSettings, warm_traj: SampledChannels | None,
                    deadline: float, progress: Progress | None, lb: float | None,
                    info: dict[str, Any]) -> tuple[SocpTranscription, Any, Any]:
    """The convex planner's minimum-time solve (refined where the plan asks for it), then for a
    minimum-effort request its solve at the requested duration: (transcription, its settings,
    outcome)."""
    socp = settings.socp_settings()
    tr = SocpTranscription(request.vehicle, data.phases, data.structure.region_edges, data.mask, socp, moving_start=data.start_moving)
    guess = None
    if warm_traj is not None:
        warm_bounds = warm_traj.phase_bounds()
        guess = resample_phases(warm_traj, np.diff(warm_bounds), socp.segments_per_phase, warm_bounds[:-1])
        info["warm_start"] = "used"
    report = (lambda it, T, viol: progress("scp", it, T, viol)) if progress else None  # noqa: E731
    t_coarse = time.perf_counter()
    outcome = _minimum_time_from(request, tr, data, settings, guess, deadline, report)
    if outcome.solution is None and outcome.status is ScpStatus.INFEASIBLE and data.start_moving:
        tr, outcome = _finer_from_moving_start(request, data, tr, settings, warm_traj, outcome, deadline, report)
    if outcome.solution is not None:  # the free iterations' plan: polished on the grid it is kept on
        per_socp = (time.perf_counter() - t_coarse) / max(outcome.trace.socps, 1)
        tr, outcome = _refined(request, data, tr, outcome, settings, deadline, report, reserve=3 * per_socp)
        socp = tr.settings
    fastest = outcome.solution.splines if outcome.solution is not None else None
    if fastest is not None and data.objective is Objective.EFFORT and data.duration is not None:
        target = data.duration
        if target < fastest.duration:
            outcome = replace(outcome, status=ScpStatus.FAILED, solution=None, message=(
                f"no plan found as short as objective.duration = {target:.3f} s; the fastest found takes {fastest.duration:.3f} s"
                + (f" (lower bound {lb:.3f} s)" if lb is not None else "")))
        else:
            scaled = fastest.scaled(target / fastest.duration)
            fast_ref = outcome.reference
            assert fast_ref is not None  # a solution always comes with the reference it was solved around
            ref = tr.reference(scaled, previous=replace(fast_ref, splines=scaled), goal_angles=fast_ref.goal_angles)
            timing = outcome.trace
            outcome = minimum_effort(tr, data, ref, settings.scp, deadline)
            outcome = replace(outcome, trace=timing.merged(outcome.trace))
    return tr, socp, outcome


def _finer_from_moving_start(request: PlanRequest, data: ProblemData, tr: SocpTranscription, settings: PlannerSettings,
                             warm_traj: SampledChannels | None, outcome: Any, deadline: float, report: Any) -> tuple[SocpTranscription, Any]:
    """A moving start the coarse grid found no plan from, once more on segments half as long:
    one constant acceleration over a long first segment may not turn a start that heads into a
    bound in time (the door's replan from 30 % of its plan, 1.6e-4 from the smallest strain,
    stalled with slack left on 12 segments per phase and plans on 24). The coarse outcome
    stays when there is no finer grid or no time."""
    d = settings.discretization
    n = min(2 * tr.N, d.max_segments_per_phase, d.max_segments // tr.P)
    if n <= tr.N or time.perf_counter() >= deadline:
        return tr, outcome
    fine = SocpTranscription(request.vehicle, tr.P, tr.region_edges, tr.mask, replace(tr.settings, segments_per_phase=n),
                             moving_start=True)
    start = None
    if warm_traj is not None:
        bounds = warm_traj.phase_bounds()
        start = resample_phases(warm_traj, np.diff(bounds), n, bounds[:-1])
    again = _minimum_time_from(request, fine, data, settings, start, deadline, report)
    again = replace(again, trace=outcome.trace.merged(again.trace),
                    message=f"{again.message} (on {n} segments per phase, after {outcome.message} on {tr.N})")
    return (fine, again) if again.solution is not None else (tr, again)


def _on_the_grid(tr: SocpTranscription, data: ProblemData, outcome: Any, rate_hz: float, request: PlanRequest,
                 settings: PlannerSettings, deadline: float) -> Any:
    """A plan from a moving start solved again at the duration of the sample grid (the next
    whole number of periods) when stretching it to that duration would change its start
    velocity by more than a quarter of what the verifier allows (a_max dt / 2): a short replan
    near the end of a plan (the door's from 96 % of it: 0.8686 s stretched to 0.88 s failed
    ``rest_at_ends`` by 0.04 mm/s). Durations fixed, least effort (``minimum_effort``), a hair
    under the grid's duration so that the solver's last digits do not round it up a period;
    the plan as it was when that gives none (a plan that only brakes has no longer one)."""
    sol = outcome.solution
    total = sol.splines.duration
    target = grid_duration(total, rate_hz)
    lim = request.limits
    if lim.v_max * (target / total - 1) <= lim.a_max / rate_hz / 8 or time.perf_counter() >= deadline:
        return outcome
    scaled = sol.splines.scaled(target * (1 - 1e-9) / total)
    ref = tr.reference(scaled, previous=replace(outcome.reference, splines=scaled), goal_angles=outcome.reference.goal_angles)
    fitted = minimum_effort(tr, data, ref, settings.scp, deadline)
    if fitted.solution is None:
        return replace(outcome, message=f"{outcome.message}; not solved again at the grid's {target:.2f} s ({fitted.message})")
    return replace(fitted, trace=outcome.trace.merged(fitted.trace),
                   message=f"{outcome.message}; solved again at the grid's {target:.2f} s: {fitted.message}")


def _minimum_time_from(request: PlanRequest, tr: SocpTranscription, data: ProblemData, settings: PlannerSettings,
                       warm: PhaseSplines | None, deadline: float, report: Any) -> Any:
    """The minimum-time SCP from the warm start ``warm`` (resampled onto the grid), else from the
    planner's own guess. A warm start is a plan (feasible, or nearly), so its elbow rate is
    linearized about it from the first SOCP on, as about the first iterate without slack: the
    free iteration may converge at its first SOCP (the door's replan: 2 SOCPs instead of 3).
    When that gives no plan, the warm start again with the fixed restriction first (as before),
    while time is left. (The planner's own guess after both was tried and dropped: the one
    failure seen, a replan of the door from 30 % of its plan, inside the squeeze, stalls from it
    too.)"""
    def own_guess() -> PhaseSplines:
        return initial_guess(request, tr.settings.segments_per_phase, request.limits.elbow_rate_max * tr.rate_margin)

    starts: list[tuple[str, Callable[[], PhaseSplines], bool]] = [("the planner's guess", own_guess, False)]
    if warm is not None:
        plan = warm
        starts = [("the warm start (its elbow rate linearized)", lambda: plan, True), ("the warm start", lambda: plan, False)]
    outcome: Any = None
    notes: list[str] = []
    for k, (_label, start, exact) in enumerate(starts):
        if outcome is not None and (outcome.solution is not None or time.perf_counter() >= deadline):
            break
        again = minimum_time(tr, data, tr.reference(start(), exact_rates=exact), settings.scp, deadline, report, polish=False,
                             refined_later=lambda splines: refined_segments(splines, request, settings) is not None)
        if outcome is not None:
            notes.append(f"{starts[k - 1][0]}: {outcome.message}")
            again = replace(again, trace=outcome.trace.merged(again.trace))
        outcome = again
    if notes:
        outcome = replace(outcome, message=f"{outcome.message} (after {'; '.join(notes)})")
    return outcome


def _convex_document(document_request: PlanRequest, tr: SocpTranscription, socp: Any, outcome: Any, rate_hz: float,
                     lb: float | None, t_start: float, attempts: "_Attempts") -> dict[str, Any] | None:
    """The convex planner's plan document (verified), or None; why not, into ``attempts``."""
    best: dict[str, Any] | None = None
    trace = outcome.trace
    solver_info = {
        "name": "scp-socp",
        "conic_solver": "clarabel",
        "return_status": outcome.status.value,
        "message": outcome.message,
        "iterations": trace.conic_iterations,
        "socps": trace.socps,
        "scp_iterations": trace.iterations,
        "solve_time_s": trace.solve_time_s,
        "build_time_s": 0.0,
        "segments_per_phase": socp.segments_per_phase,
        "variables": tr.n,
        "lower_bound_s": lb,
    }
    if outcome.solution is not None:
        sol = outcome.solution.splines
        prog = outcome.program
        active = prog.active(outcome.solution.z, skip=NOT_LIMITS)
        solver_info["constraints"] = sum(b.rows for b in prog.blocks)
        solver_info["optimized_duration"] = sol.duration
        solver_info["wall_time_s"] = time.perf_counter() - t_start
        stopped = outcome.status is ScpStatus.STOPPED  # verified, but the time limit came before convergence
        note = f"verified; the convex planner {outcome.message}" if stopped else "optimal"
        best = _document(document_request, sol, sol.phase_bounds(), rate_hz, solver_info, PlanStatus.OPTIMAL, note, active)
        if _status(best) is not PlanStatus.OPTIMAL:
            attempts.notes.append("convex planner: " + best["message"])
    else:
        attempts.notes.append(f"convex planner: {outcome.status.value}: {outcome.message}"
                              + (" (slack left: " + ", ".join(f"{k} {v:.3g}" for k, v in outcome.worst.items() if v > 0) + ")"
                                 if any(v > 0 for v in outcome.worst.values()) else ""))

    return best


def refined_segments(splines: PhaseSplines, request: PlanRequest, settings: PlannerSettings, elbow_bound: bool = False) -> int | None:
    """A finer segment count when the current segments are more than ``refine_trigger`` times the
    target (the quality's ``refine_ramp_fraction`` of the time to reach v_max), or twice as many when
    an elbow rate or minimum binds (those bounds follow the shape and the rotation, which
    piecewise-constant acceleration and one reference per segment track only to the segment
    length; not for the smaller strain, which binds in most squeezes); else ``min_segments`` in all
    when the plan has fewer; None otherwise."""
    if not settings.refine:
        return None
    d = settings.discretization
    lim = request.limits
    target = d.refine_ramp_fraction * lim.v_max / lim.a_max
    longest = float(np.max(splines.T)) / splines.segments
    floor = int(np.ceil(d.min_segments / splines.phases))  # per phase, for the plan's min_segments in all
    if longest > d.refine_trigger * target or elbow_bound:
        n = int(np.ceil(float(np.max(splines.T)) / target))
        if elbow_bound:
            n = max(n, 2 * splines.segments)
    elif splines.segments < floor:
        n = floor
    else:
        return None
    n = min(n, d.max_segments_per_phase, d.max_segments // splines.phases)
    return n if n > splines.segments * 1.25 else None


def _refined(request: PlanRequest, data: ProblemData, tr: SocpTranscription, outcome: Any, settings: PlannerSettings,
             deadline: float, report: Any, reserve: float) -> tuple[SocpTranscription, Any]:
    """The coarse plan of the free iterations (``outcome``, not yet polished) solved again on
    the finer grid, from itself; kept when it converges to a shorter plan, else the coarse
    one is polished (the finer grid stops ``reserve`` s before the deadline to leave time
    for that). Where no finer grid is asked for, the coarse plan polished."""
    sol = outcome.solution.splines
    # the free SOCPs are solved to 1e-6: a bound they hold active sits within about 1e-3 of it
    active = outcome.program.active(outcome.solution.z, tol=1e-3, skip=NOT_LIMITS) if outcome.program is not None else []
    elbow_bound = any(name == "elbow_rate" or name.startswith("elbow_min") for name in active)
    n = refined_segments(sol, request, settings, elbow_bound)
    if n is None or time.perf_counter() >= deadline - reserve:
        return tr, polished(tr, data, outcome, settings.scp, deadline)
    fine = SocpTranscription(request.vehicle, tr.P, tr.region_edges, tr.mask, replace(tr.settings, segments_per_phase=n),
                             moving_start=tr.moving_start)
    start = resample_phases(sol, sol.T, n)
    ref = fine.reference(start, goal_angles=outcome.reference.goal_angles, exact_rates=outcome.reference.exact_rates)
    again = minimum_time(fine, data, ref, settings.scp, deadline - reserve, report)
    if again.solution is None or again.solution.splines.duration >= sol.duration:
        coarse = polished(tr, data, replace(outcome, trace=outcome.trace.merged(again.trace)), settings.scp, deadline)
        return tr, replace(coarse, message=coarse.message + f"; refinement to {n} segments not kept ({again.message})")
    return fine, replace(again, trace=outcome.trace.merged(again.trace), message=f"{outcome.message}; refined to {n} segments per phase: {again.message}")


NLP_BUILD_S_PER_SEGMENT = 0.08  # s per segment of the NLP (phases x segments per phase): its CasADi/IPOPT build,
# which cannot be interrupted: about 0.02 s per segment on an idle machine (bench/RESULTS.md "The NLP's build"),
# 0.05-0.1 s measured on the door at load average 6-7; the busier figure, as the build cannot be stopped


def _nlp_grid(request: PlanRequest, phases: int, settings: PlannerSettings, cache: SolverCache | dict[Any, Any] | None,
              left: float, grid_traj: Any) -> tuple[PlannerSettings | None, str]:
    """The settings IPOPT runs with: on the convex plan's grid (``grid_traj``'s segments, so that
    plan is a point of the NLP) when its build fits in the time left ``left`` (s) twice over, else
    on the NLP's own grid; None (and why) when neither fits."""
    from planner.solvers.nlp import NlpProblem

    own = settings.nlp.segments_per_phase
    candidates = list(dict.fromkeys(([grid_traj.segments] if grid_traj is not None else []) + [own]))
    for n in candidates:
        s = replace(settings, nlp=replace(settings.nlp, segments_per_phase=n))
        built = cache is not None and NlpProblem.from_request(request, s.nlp) in cache
        if left > 0 and (built or left > 2 * NLP_BUILD_S_PER_SEGMENT * phases * n):
            return s, ""
    estimate = NLP_BUILD_S_PER_SEGMENT * phases * candidates[-1]
    return None, f"{max(left, 0):.2f} s left, its solver build alone takes about {estimate:.1f} s"


def _nlp_result(request: PlanRequest, document_request: PlanRequest, rate_hz: float, settings: PlannerSettings,
                cache: SolverCache | dict[Any, Any] | None, guess: Any,
                deadline: float, t_start: float, lb: float | None, info: dict[str, Any], attempts: _Attempts,
                role: str = "primary") -> PlanResult:
    out = solve_nlp(request, rate_hz=rate_hz, cache=cache, guess=guess, settings=settings.nlp, deadline=deadline)
    solver = {**out.info, "role": role, "lower_bound_s": lb, "wall_time_s": time.perf_counter() - t_start}
    if out.trajectory is None:
        attempts.notes.append(f"IPOPT: {out.message}")
        return PlanResult(PlanStatus.FAILED, out.message, None, info)
    status = PlanStatus.OPTIMAL if out.status is NlpStatus.OPTIMAL else PlanStatus.FAILED
    bounds = np.concatenate([[0.0], [p["t1"] for p in out.phases]])
    doc = _document(document_request, out.trajectory, bounds, rate_hz, solver, status, out.message, out.active)
    if _status(doc) is not PlanStatus.OPTIMAL:
        attempts.notes.append("IPOPT: " + doc["message"])
        return PlanResult(PlanStatus.FAILED, doc["message"], doc, info)
    return PlanResult(PlanStatus.OPTIMAL, "optimal", doc, {**info, "solve_time_s": out.info["solve_time_s"]})
