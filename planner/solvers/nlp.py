"""The nonlinear transcription, solved by IPOPT through CasADi (the fallback and the polish).

``NlpProblem`` is the structure a built solver depends on (vehicle, limits, phase structure,
goal mask, objective); ``NlpTranscription`` turns it into one CasADi NLP with parameters
(start, goal, corridor half-planes, duration) and builds the solver once; ``solve_nlp`` runs it
on a request with the refinement and retry policy and returns an ``NlpOutcome``. IPOPT runs
with pinned BLAS threads and fixed MUMPS orderings (``NlpSettings.tuned``) so its path does
not depend on the machine's load.

Transcription: the six channels (Q11, Q12, Q21, Q22, d1, d2) are triple integrators driven by
piecewise-constant jerk, one phase per corridor region with free duration and ``N`` segments.
Per segment the motion is an exact cubic, so
- corridor half-planes on the Bernstein points of the three boundary cells hold on the whole
  segment, for every cell (positions are convex combinations of the boundary cells'),
- speeds on the Bernstein points of the quadratic velocity hold on the whole segment,
- accelerations (linear per segment) hold between knots when they hold at knots,
- the nonlinear conditions (strain, elbow angles and rates) are imposed at knots and segment
  midpoints, with a small conservative margin, and checked afterwards on the sample grid.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from enum import Enum
from itertools import pairwise
from typing import Any, Mapping

import numpy as np

from planner.model.kinematics import Mat2, q_matrix
from planner.model.trajectory import Rescaled, evaluate, grid_duration, sample_times
from planner.ocp import GoalMask
from planner.request.parse import Objective, PlanRequest
from planner.settings import NlpSettings
from planner.solvers import nlp_constraints as C
from planner.solvers.guess import waypoints
from planner.solvers.layout import VectorLayout
from planner.threads import single_threaded

N_STATE = 18  # channels, their rates and accelerations


def DeadlineCallback(nx: int, ng: int, npar: int) -> Any:
    """An IPOPT iteration callback that stops the solve once ``deadline`` (perf_counter s)
    has passed; ``deadline = None`` never stops it. One per built solver."""
    import casadi as ca

    class _Deadline(ca.Callback):
        def __init__(self) -> None:
            ca.Callback.__init__(self)
            self.deadline: float | None = None
            self.construct("atugv_deadline", {})

        def get_n_in(self) -> int:
            return ca.nlpsol_n_out()

        def get_n_out(self) -> int:
            return 1

        def get_name_in(self, i: int) -> str:
            return ca.nlpsol_out(i)

        def get_name_out(self, i: int) -> str:
            return "ret"

        def get_sparsity_in(self, i: int) -> Any:
            name = ca.nlpsol_out(i)
            if name == "f":
                return ca.Sparsity.scalar()
            if name in ("x", "lam_x"):
                return ca.Sparsity.dense(nx)
            if name in ("g", "lam_g"):
                return ca.Sparsity.dense(ng)
            if name == "lam_p":
                return ca.Sparsity.dense(npar)
            return ca.Sparsity(0, 0)

        def eval(self, arg: Any) -> list[int]:
            return [1 if self.deadline is not None and time.perf_counter() > self.deadline else 0]

    return _Deadline()


@dataclass(frozen=True)
class NlpProblem:
    """The structure of one planning problem: what a cached solver depends on."""

    vehicle_key: str
    vehicle: Any = field(compare=False, hash=False)
    limits: tuple[float, ...]
    region_edges: tuple[int, ...]
    goal: GoalMask
    objective: Objective
    settings: NlpSettings

    @property
    def phases(self) -> int:
        return len(self.region_edges)

    @staticmethod
    def from_request(request: PlanRequest, settings: NlpSettings) -> "NlpProblem":
        v = request.vehicle
        key = repr((v.cell_radius, [(c.id, c.neighbors, c.arm_lengths, c.reference, c.powered) for c in v.cells]))
        mask = GoalMask.of(request)
        limits = tuple(v.limits.to_dict().values())
        return NlpProblem(key, v, limits, tuple(len(r.vertices) for r in request.corridor), mask, request.objective, settings)


@dataclass(frozen=True)
class ConstraintBlock:
    """A named run of constraint rows in the NLP's g vector (for diagnostics)."""

    name: str
    start: int
    stop: int


@dataclass(frozen=True)
class PiecewiseJerk:
    """The solved trajectory: knot states (18, K+1) and jerks (6, K) over segment times."""

    knots_t: np.ndarray  # (K+1,)
    states: np.ndarray  # (18, K+1)
    jerks: np.ndarray  # (6, K)

    @property
    def duration(self) -> float:
        return float(self.knots_t[-1])

    def channels(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.clip(np.asarray(t, float), 0.0, self.duration)
        k = np.clip(np.searchsorted(self.knots_t, t, side="right") - 1, 0, self.jerks.shape[1] - 1)
        tau = (t - self.knots_t[k])[:, None]
        x, v, a = self.states[0:6, k].T, self.states[6:12, k].T, self.states[12:18, k].T
        j = self.jerks[:, k].T
        return (
            x + v * tau + a * tau**2 / 2 + j * tau**3 / 6,
            v + a * tau + j * tau**2 / 2,
            a + j * tau,
        )


class NlpTranscription:
    """The NLP of one ``NlpProblem`` with its solver, built once and reused."""

    def __init__(self, problem: NlpProblem) -> None:
        import casadi as ca

        t0 = time.perf_counter()
        self.problem = problem
        s = problem.settings
        v = problem.vehicle
        lim = v.limits
        P, N = problem.phases, s.segments_per_phase
        K = P * N
        # Per phase p: N segments in normalized time sigma in [0, 1] (step 1/N); states are the
        # channels and their first two sigma-derivatives, so the dynamics are linear and the
        # phase duration T_p enters only the limits (physical rate = x' / T_p, x'' / T_p^2).
        # Decision variables are scaled by nominal phase durations Tn (parameters, from the
        # initial guess) so that all are of the order of physical values: x' = Tn xh',
        # x'' = Tn^2 xh'', j = Tn^3 jh, T = Tn tau.
        self.w_layout = VectorLayout.of(("Xh", N_STATE, P * (N + 1)), ("Jh", 6, K), ("tau", P))
        self.p_layout = VectorLayout.of(
            ("start", 6), ("goal", 7), ("duration", 1), ("tnom", P),
            *[(f"region{p}", 3 * e) for p, e in enumerate(problem.region_edges)],
        )
        w = ca.SX.sym("w", self.w_layout.size)
        par = ca.SX.sym("p", self.p_layout.size)
        dv = self.w_layout.unpack(w)
        pv = {b.name: par[self.p_layout.slice(b.name)] for b in self.p_layout.blocks}
        tnom = pv["tnom"]
        T = dv["tau"] * tnom
        X = ca.horzcat(*[
            ca.vertcat(dv["Xh"][0:6, c], dv["Xh"][6:12, c] * tnom[c // (N + 1)], dv["Xh"][12:18, c] * tnom[c // (N + 1)] ** 2)
            for c in range(P * (N + 1))
        ])
        J = ca.horzcat(*[dv["Jh"][:, k] * tnom[k // N] ** 3 for k in range(K)])

        refs = v.boundary_reference
        safety = s.limit_safety
        strain = C.strain_bounds(v.lambda_min * (1 + s.strain_margin), lim.lambda_max, s.strain_smoothing)
        # inside the trajectory the upper bound gets the margin too; the first and last segment
        # keep the plain bound, since start and goal may sit on it (lambda = lambda_max = 1)
        strain_inner = C.strain_bounds(
            v.lambda_min * (1 + s.strain_margin), lim.lambda_max * (1 - s.strain_margin), s.strain_smoothing
        )
        speed = C.cell_speed(lim.v_max * safety, refs)
        accel = C.cell_acceleration(lim.a_max * safety, refs)
        elbow = C.elbow_angle_limits(
            v, lim.elbow_min * (1 + s.strain_margin), lim.elbow_max * (1 - s.strain_margin), v.lambda_min, lim.lambda_max
        )
        rate = C.elbow_rate_limits(v, lim.elbow_rate_max * s.rate_safety, lim.elbow_max, lim.lambda_max, s.exact_rate_directions)
        regions = [C.corridor_region(p, e, v.cell_radius + lim.clearance, refs) for p, e in enumerate(problem.region_edges)]
        gm = problem.goal
        goal = C.goal_conditions(gm.lambdas, gm.sigma_r, gm.sigma_d, gm.translation, gm.isotropic)
        goal_sign = C.goal_orientation_sign(problem.goal.sigma_r, problem.goal.lambdas)
        checkpoint = [c for c in (strain, elbow, rate) if c is not None]

        g: list[Any] = []
        lbg: list[Any] = []
        ubg: list[Any] = []
        blocks: list[Any] = []

        def add(name: str, exprs: list[Any], lo: Any, hi: Any) -> None:
            n0 = sum(int(e.numel()) for e in g)
            ex = ca.vertcat(*exprs)
            g.append(ex)
            lbg.extend(np.broadcast_to(np.asarray(lo, float), (ex.numel(),)).tolist())
            ubg.extend(np.broadcast_to(np.asarray(hi, float), (ex.numel(),)).tolist())
            blocks.append(ConstraintBlock(name, n0, n0 + int(ex.numel())))

        def add_c(con: C.Constraint, x: Any, xd: Any = None, params: Any = None, tag: str = "") -> None:
            if con.name.split("[")[0] in s.disabled:
                return
            add(con.name + tag, con(x, xd, params), con.lower, con.upper)

        ds = 1.0 / N
        col = lambda p, n: p * (N + 1) + n  # noqa: E731  column of knot n of phase p
        add("start", [X[0:6, 0] - pv["start"], X[6:18, 0]], 0.0, 0.0)
        for p in range(P):
            Tp = T[p]
            region = regions[p]
            rp = pv[f"region{p}"]
            if p > 0:
                a, b, Tq = col(p - 1, N), col(p, 0), T[p - 1]
                add(
                    f"phase_continuity {p}",
                    [X[0:6, b] - X[0:6, a], X[6:12, b] / Tp - X[6:12, a] / Tq, X[12:18, b] / Tp**2 - X[12:18, a] / Tq**2],
                    0.0,
                    0.0,
                )
                add_c(region, X[0:6, b], params=rp, tag=f" phase {p} start")
            for n in range(N):
                k = p * N + n
                c0, c1 = col(p, n), col(p, n + 1)
                x, xd, xdd = X[0:6, c0], X[6:12, c0], X[12:18, c0]
                j = J[:, k]
                x1 = x + xd * ds + xdd * ds**2 / 2 + j * ds**3 / 6
                v1 = xd + xdd * ds + j * ds**2 / 2
                a1 = xdd + j * ds
                add("dynamics", [X[0:6, c1] - x1, X[6:12, c1] - v1, X[12:18, c1] - a1], 0.0, 0.0)
                # Bernstein control points of the cubic position and the quadratic velocity.
                # (the first two control points of the first segment are the start itself, at rest:
                # checked before solving, without the clearance)
                hull = [x + xd * ds / 3, x + 2 * xd * ds / 3 + xdd * ds**2 / 6] if k > 0 else []
                for pt in hull + [X[0:6, c1]]:
                    add_c(region, pt, params=rp, tag=f" segment {k}")
                # Points that the start and goal equalities fix at rest are left out: a
                # constraint whose gradient vanishes there only hurts the solver.
                vel_points = [xd + xdd * ds / 2] if k > 0 else []
                if k + 1 < K:
                    vel_points.append(X[6:12, c1])
                for vel in vel_points:
                    add_c(speed, vel / Tp, tag=f" segment {k}")
                if k + 1 < K:
                    add_c(accel, X[12:18, c1] / Tp**2, tag=f" knot {k + 1}")
                xm = x + xd * ds / 2 + xdd * ds**2 / 8 + j * ds**3 / 48
                vm = xd + xdd * ds / 2 + j * ds**2 / 8
                final = k + 1 == K
                edge = k == 0 or k >= K - 2
                for con in checkpoint:
                    if con is strain and not edge:
                        con = strain_inner
                    add_c(con, xm, vm / Tp, tag=f" segment {k}")
                    if not (final and con is strain and problem.goal.lambdas):
                        add_c(con, X[0:6, c1], X[6:12, c1] / Tp, tag=f" knot {k + 1}")
        last = col(P - 1, N)
        add_c(goal, X[0:6, last], params=pv["goal"])
        if goal_sign is not None:
            add_c(goal_sign, X[0:6, last], params=pv["goal"])
        add("goal_rest", [X[6:18, last]], 0.0, 0.0)

        jerk_sq = sum(ca.sumsqr(dv["Jh"][:, k]) for k in range(K)) * ds  # ~ physical jerk^2
        if problem.objective is Objective.TIME:
            # the split between phases is not unique where consecutive regions overlap widely: a
            # small quadratic term on the phase durations makes the optimum isolated
            f = ca.sum1(T) + s.jerk_weight * jerk_sq + s.phase_weight * ca.sumsqr(T)
        else:
            add("duration", [ca.sum1(T) - pv["duration"]], 0.0, 0.0)
            # integral of the summed squared accelerations of all cells, exact for the linear
            # acceleration of each segment: sum_i |A_i|^2 = tr(C S C^T) with S the second
            # moments of [a_i, 1] and C the channel accelerations per axis.
            S = np.zeros((3, 3))
            for ax, ay in v.reference:
                phi = np.array([ax, ay, 1.0])
                S += np.outer(phi, phi)
            Sx = ca.DM(S)

            def quad(c0: Any, c1: Any) -> Any:
                rx0, ry0 = ca.vertcat(c0[0], c0[1], c0[4]), ca.vertcat(c0[2], c0[3], c0[5])
                rx1, ry1 = ca.vertcat(c1[0], c1[1], c1[4]), ca.vertcat(c1[2], c1[3], c1[5])
                return ca.bilin(Sx, rx0, rx1) + ca.bilin(Sx, ry0, ry1)

            f = 0
            for p in range(P):
                acc = 0
                for n in range(N):
                    a0, a1 = X[12:18, col(p, n)], X[12:18, col(p, n + 1)]
                    acc += (quad(a0, a0) + quad(a0, a1) + quad(a1, a1)) / 3
                f += acc * ds / T[p] ** 3  # physical acceleration x'' / T^2, dt = T dsigma
            f += 1e-6 * jerk_sq

        gg = ca.vertcat(*g)
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        self.blocks = blocks
        nlp = {"x": w, "p": par, "f": f, "g": gg}
        opts = {
            "ipopt.print_level": s.print_level,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.max_iter": s.max_iter,
            "ipopt.tol": s.tol,
            "ipopt.mu_strategy": s.mu_strategy,
            "ipopt.linear_solver": "mumps",
            **({"ipopt.mumps_pivot_order": 0, "ipopt.mumps_permuting_scaling": 0} if s.tuned else {}),
            **{f"ipopt.{k}": v for k, v in s.ipopt_options},
            "expand": True,
        }
        self._deadline = DeadlineCallback(self.w_layout.size, int(gg.numel()), self.p_layout.size)
        opts["iteration_callback"] = self._deadline
        self.solver = ca.nlpsol("atugv_ocp", "ipopt", nlp, opts)
        self.tnom_slice = self.p_layout.slice("tnom")
        self.build_time_s = time.perf_counter() - t0

    # -------------------------------------------------------------------------------------
    def parameters(self, request: PlanRequest) -> np.ndarray:
        g = request.goal
        goal = [
            g.lambda1 or 0.0,
            g.lambda2 or 0.0,
            g.sigma_r or 0.0,
            g.sigma_d or 0.0,
            *(g.d or (0.0, 0.0)),
            0.0,
        ]
        values = {"start": request.start.channels(), "goal": goal, "duration": [request.duration or 0.0], "tnom": np.ones(self.problem.phases)}
        for p, region in enumerate(request.corridor):
            normals, offsets = region.halfplanes
            values[f"region{p}"] = np.column_stack([normals, offsets]).reshape(-1)
        return self.p_layout.pack(values)

    def initial_guess(self, request: PlanRequest) -> dict[str, np.ndarray]:
        """Waypoints of ``planner.solvers.guess`` (a fitting shape centred in each overlap); within each
        phase the paper's rest-to-rest interpolation (shape coordinates blended by a
        smoothstep, the centroid of the boundary cells straight), timed by its fastest
        feasible duration (by the requested duration split by length for minimum effort)."""
        from planner.solvers.baseline import fastest_duration, smoothstep

        v = request.vehicle
        P, N = self.problem.phases, self.problem.settings.segments_per_phase
        bounds_q = waypoints(request)
        centroid = v.boundary_reference.mean(axis=0)
        centres = [np.array(q_matrix(*q[:4]).apply(*centroid)) + q[4:6] for q in bounds_q]
        lengths = [max(float(np.linalg.norm(b - a)), 0.05) for a, b in pairwise(centres)]
        K = P * N
        X = np.zeros((N_STATE, P * (N + 1)))
        J = np.zeros((6, K))
        durations = []
        fine = 8 * N + 1
        for p in range(P):
            qa, qb = bounds_q[p], bounds_q[p + 1]
            ca_, cb_ = centres[p], centres[p + 1]
            if request.objective is Objective.EFFORT:
                assert request.duration is not None  # a minimum-effort request has a duration
                Tp = request.duration * lengths[p] / sum(lengths)
            else:
                Tp = max(1.2 * fastest_duration(qa, qb, v, samples=201), 1.0)
            durations.append(Tp)
            sig = np.linspace(0.0, 1.0, fine)
            beta = smoothstep(sig)[0]
            ch = np.zeros((fine, 6))
            for i, bt in enumerate(beta):
                shape = qa[:4] + bt * (qb[:4] - qa[:4])
                m = q_matrix(*shape)
                ch[i] = [*m, *(ca_ + bt * (cb_ - ca_) - np.array(m.apply(*centroid)))]
            d1 = np.gradient(ch, sig, axis=0)
            d2 = np.gradient(d1, sig, axis=0)
            pick = np.arange(0, fine, 8)
            block = np.vstack([ch[pick].T, d1[pick].T, d2[pick].T])
            block[6:, 0] = 0.0
            block[6:, -1] = 0.0
            X[:, p * (N + 1) : (p + 1) * (N + 1)] = block
            J[:, p * N : (p + 1) * N] = np.diff(block[12:18], axis=1) * N
        return {"X": X, "J": J, "T": np.array(durations)}

    def guess_from(self, traj: Any) -> dict[str, np.ndarray]:
        """An initial guess from a trajectory with the same phases (``channels(t)`` and
        ``phase_bounds()``), e.g. the convex planner's solution or a previous plan."""
        bounds = np.asarray(traj.phase_bounds(), float)
        P, N = self.problem.phases, self.problem.settings.segments_per_phase
        if len(bounds) != P + 1:
            raise ValueError(f"guess: {len(bounds) - 1} phases, the transcription has {P}")
        cols, jerks = [], []
        for p in range(P):
            Tp = bounds[p + 1] - bounds[p]
            knots = np.linspace(bounds[p], bounds[p + 1], N + 1)
            x, xd, xdd = traj.channels(knots)
            blockx = np.vstack([x.T, xd.T * Tp, xdd.T * Tp**2])
            cols.append(blockx)
            jerks.append(np.diff(blockx[12:18], axis=1) * N)
        X = np.hstack(cols)
        X[6:, 0] = 0.0
        X[6:, -1] = 0.0
        return {"X": X, "J": np.hstack(jerks), "T": np.diff(bounds)}

    def decision_vector(self, guess: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Scaled decision vector and nominal durations from a guess in normalized-time units
        (``X`` with sigma-derivatives, ``J`` sigma-jerks, ``T`` phase durations in s)."""
        P, N = self.problem.phases, self.problem.settings.segments_per_phase
        tn = np.maximum(np.asarray(guess["T"], float).ravel(), 1e-3)
        col_t = np.repeat(tn, N + 1)
        X = np.array(guess["X"], float)
        X[6:12] /= col_t
        X[12:18] /= col_t**2
        J = np.array(guess["J"], float) / np.repeat(tn, N) ** 3
        return self.w_layout.pack({"Xh": X, "Jh": J, "tau": np.ones(P)}), tn

    def unscaled(self, w: np.ndarray, tnom: np.ndarray) -> dict[str, np.ndarray]:
        """The solution in normalized-time units (inverse of ``decision_vector``)."""
        N = self.problem.settings.segments_per_phase
        d = self.w_layout.unpack(w)
        col_t = np.repeat(tnom, N + 1)
        X = d["Xh"].copy()
        X[6:12] *= col_t
        X[12:18] *= col_t**2
        return {"X": X, "J": d["Jh"] * np.repeat(tnom, N) ** 3, "T": d["tau"].ravel() * tnom}

    def solve(self, params: np.ndarray, guess: Mapping[str, np.ndarray], deadline: float | None = None) -> "RawSolution":
        t0 = time.perf_counter()
        w0, tnom = self.decision_vector(guess)
        params = params.copy()
        params[self.tnom_slice] = tnom
        N = self.problem.settings.segments_per_phase
        lbx = np.full(self.w_layout.size, -np.inf)
        ubx = np.full(self.w_layout.size, np.inf)
        sl = self.w_layout.slice("tau")
        lbx[sl] = N * self.problem.settings.min_segment_s / tnom
        ubx[sl] = 1e4 / tnom
        solver = self.solver
        self._deadline.deadline = deadline
        with single_threaded():
            sol = solver(x0=w0, p=params, lbx=lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg)
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        w = np.asarray(sol["x"], float).ravel()
        g = np.asarray(sol["g"], float).ravel()
        return RawSolution(
            solution=self.unscaled(w, tnom),
            g=g,
            success=bool(stats.get("success", False)),
            return_status=str(stats.get("return_status", "")),
            iterations=int(stats.get("iter_count", -1)),
            solve_time_s=elapsed,
        )

    def violations(self, g: np.ndarray) -> list[tuple[str, float]]:
        """Largest violation per constraint family, worst first."""
        viol = np.maximum(self.lbg - g, 0) + np.maximum(g - self.ubg, 0)
        worst: dict[str, float] = {}
        for b in self.blocks:
            fam = b.name.split(" ")[0]
            worst[fam] = max(worst.get(fam, 0.0), float(viol[b.start : b.stop].max(initial=0.0)))
        return sorted(((k, v) for k, v in worst.items() if v > 1e-6), key=lambda kv: -kv[1])

    def active(self, g: np.ndarray, tol: float = 1e-4) -> list[str]:
        """Inequality constraint families with a row at its bound."""
        names = []
        for b in self.blocks:
            lo, hi, val = self.lbg[b.start : b.stop], self.ubg[b.start : b.stop], g[b.start : b.stop]
            ineq = lo != hi
            with np.errstate(invalid="ignore"):
                at_lo = np.isfinite(lo) & (np.abs(val - lo) <= tol * np.maximum(1, np.abs(lo)))
                at_hi = np.isfinite(hi) & (np.abs(val - hi) <= tol * np.maximum(1, np.abs(hi)))
            near = ineq & (at_lo | at_hi)
            fam = b.name.split(" ")[0]
            if near.any() and fam not in names:
                names.append(fam)
        return names

    def trajectory(self, d: Mapping[str, np.ndarray]) -> PiecewiseJerk:
        """The solved motion in physical time (s), from a solution in normalized-time units."""
        P, N = self.problem.phases, self.problem.settings.segments_per_phase
        T = d["T"].ravel()
        times, states, jerks = [], [], []
        t0 = 0.0
        for p in range(P):
            scale = np.repeat(np.array([1.0, 1.0 / T[p], 1.0 / T[p] ** 2]), 6)[:, None]
            block = d["X"][:, p * (N + 1) : (p + 1) * (N + 1)] * scale
            h = T[p] / N
            times += [t0 + h * n for n in range(N)]
            states.append(block[:, :N])
            jerks.append(d["J"][:, p * N : (p + 1) * N] / T[p] ** 3)
            t0 += T[p]
            if p == P - 1:
                states.append(block[:, N:])
        return PiecewiseJerk(np.array(times + [t0]), np.hstack(states), np.hstack(jerks))

    def phase_times(self, d: Mapping[str, np.ndarray]) -> list[dict[str, Any]]:
        T = np.asarray(d["T"]).ravel()
        ends = np.cumsum(T)
        return [{"region": p, "t0": float(ends[p] - T[p]), "t1": float(ends[p])} for p in range(len(T))]


@dataclass(frozen=True)
class RawSolution:
    solution: Mapping[str, np.ndarray]  # X, J, T in normalized-time units
    g: np.ndarray
    success: bool
    return_status: str
    iterations: int
    solve_time_s: float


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
    trajectory: PiecewiseJerk | None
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
    problem = NlpProblem.from_request(request, settings)
    tr, built = transcription_for(problem, cache)
    params = tr.parameters(request)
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
        problem = NlpProblem.from_request(request, settings)
        tr, built_again = transcription_for(problem, cache)
        built = built or built_again
        raw = tr.solve(tr.parameters(request), raw.solution, deadline)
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
