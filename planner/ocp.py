"""Optimal-control planner: problem description, its transcription, and the solve.

``OcpProblem`` describes the problem (vehicle, limits, phase structure, goal structure,
objective) independently of the numbers of one request; ``Transcription`` turns it into one
CasADi NLP with parameters (start, goal, corridor half-planes, duration) and builds the solver
once; ``solve_request`` plans a request with a cached transcription.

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

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import numpy as np

from planner import constraints as C
from planner.errors import Infeasible
from planner.feasibility import check_request
from planner.kinematics import Mat2, q_matrix
from planner.layout import VectorLayout
from planner.plan_file import PlanStatus, build_plan
from planner.request import Objective, PlanRequest
from planner.trajectory import Rescaled, evaluate, grid_duration, sample_times

N_STATE = 18  # channels, their rates and accelerations


@dataclass(frozen=True)
class OcpSettings:
    """Transcription and solver settings."""

    segments_per_phase: int = 10
    jerk_weight: float = 1e-3
    phase_weight: float = 1e-3  # s^-1, on sum T_p^2  # regularization of the minimum-time objective (s per (unit/s^3)^2 s)
    strain_smoothing: float = 1e-3  # of |z2| in the strain bounds; only tightens them
    rate_safety: float = 0.98  # fraction of elbow_rate_max imposed at checkpoints
    limit_safety: float = 0.999  # fraction of v_max and a_max imposed
    strain_margin: float = 2e-3  # relative margin on lambda_min and the elbow stretch bounds
    exact_rate_directions: int = 9
    max_iter: int = 1500
    max_refinements: int = 2  # re-solves with larger margins when sampled limits are exceeded
    retry_segments: tuple[int, ...] = (8,)  # segments per phase tried when the first solve fails
    tol: float = 1e-6
    min_segment_s: float = 0.02
    corridor_clearance: float = 0.05  # m kept between every cell's disk and the walls (tracking error)
    mu_strategy: str = "adaptive"
    print_level: int = 0
    ipopt_options: tuple[tuple[str, Any], ...] = ()
    disabled: tuple[str, ...] = ()  # constraint families left out (diagnostics and tests only)


@dataclass(frozen=True)
class GoalMask:
    lambdas: bool
    sigma_r: bool
    sigma_d: bool
    translation: bool
    isotropic: bool = False  # lambda1 = lambda2 given


@dataclass(frozen=True)
class OcpProblem:
    """The structure of one planning problem: what a cached solver depends on."""

    vehicle_key: str
    vehicle: Any = field(compare=False, hash=False)
    limits: tuple[float, ...]
    region_edges: tuple[int, ...]
    goal: GoalMask
    objective: Objective
    settings: OcpSettings

    @property
    def phases(self) -> int:
        return len(self.region_edges)

    @staticmethod
    def from_request(request: PlanRequest, settings: OcpSettings) -> "OcpProblem":
        v = request.vehicle
        key = repr((v.cell_radius, [(c.id, c.neighbors, c.arm_lengths, c.reference, c.powered) for c in v.cells]))
        g = request.goal
        mask = GoalMask(
            g.lambda1 is not None,
            g.sigma_r is not None,
            g.sigma_d is not None,
            g.d is not None,
            g.lambda1 is not None and g.lambda1 == g.lambda2 and g.sigma_d is None,
        )
        limits = tuple(v.limits.to_dict().values())
        return OcpProblem(key, v, limits, tuple(len(r.vertices) for r in request.corridor), mask, request.objective, settings)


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


class Transcription:
    """The NLP of one ``OcpProblem`` with its solver, built once and reused."""

    def __init__(self, problem: OcpProblem) -> None:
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
        regions = [C.corridor_region(p, e, v.cell_radius + s.corridor_clearance, refs) for p, e in enumerate(problem.region_edges)]
        gm = problem.goal
        goal = C.goal_conditions(gm.lambdas, gm.sigma_r, gm.sigma_d, gm.translation, gm.isotropic)
        goal_sign = C.goal_orientation_sign(problem.goal.sigma_r, problem.goal.lambdas)
        checkpoint = [c for c in (strain, elbow, rate) if c is not None]

        g, lbg, ubg, blocks = [], [], [], []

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
            **{f"ipopt.{k}": v for k, v in s.ipopt_options},
            "expand": True,
        }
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
        """Straight segments through the overlaps of consecutive regions, rest-to-rest timing at
        half the speed limit; in each region a shape that fits its narrowest width (a rotation
        and a squeeze across it, found by a small search), blended between phases."""
        import shapely

        v = request.vehicle
        P, N = self.problem.phases, self.problem.settings.segments_per_phase
        x0 = request.start.channels()
        from planner.baseline import completed_goal

        q_start = request.start.vector()
        g = request.goal
        qf = completed_goal(request.start, g)
        centroid = v.boundary_reference.mean(axis=0)
        c_start = np.array(Mat2(*x0[:4]).apply(*centroid)) + x0[4:6]
        way = [c_start]
        for a, b in zip(request.corridor, request.corridor[1:]):
            inter = shapely.Polygon(a.vertices).intersection(shapely.Polygon(b.vertices))
            way.append(np.array(inter.centroid.coords[0]))
        if g.d is not None:
            way.append(np.array(q_matrix(*qf[:4]).apply(*centroid)) + np.array(g.d))
        else:
            way.append(np.array(shapely.Polygon(request.corridor[-1].vertices).centroid.coords[0]))
        lengths = [max(float(np.linalg.norm(b - a)), 0.05) for a, b in zip(way, way[1:])]
        if request.objective is Objective.EFFORT:
            durations = [float(request.duration) * L / sum(lengths) for L in lengths]
        else:
            durations = [2.0 * L / v.limits.v_max + 1.0 for L in lengths]
        # shapes at the phase boundaries: fitting the overlap of the two regions
        bounds_q = [q_start]
        for p in range(P - 1):
            inter = shapely.Polygon(request.corridor[p].vertices).intersection(shapely.Polygon(request.corridor[p + 1].vertices))
            shape = fitting_shape(v, np.array(inter.exterior.coords[:-1]), bounds_q[-1][2])
            bounds_q.append(np.array([*shape, *(way[p + 1] - box_center(shape, v.boundary_reference))]))
        final = qf.copy()
        if g.d is not None:
            final[4:6] = g.d
        else:
            final[4:6] = way[-1] - np.array(q_matrix(*qf[:4]).apply(*centroid))
        bounds_q.append(final)
        # each phase: rest-to-rest, shape coordinates blended by a smoothstep while the centroid
        # of the boundary cells moves straight; timed by the paper's fastest duration
        from planner.baseline import fastest_duration, smoothstep

        refs = v.boundary_reference
        K = P * N
        X = np.zeros((N_STATE, P * (N + 1)))
        J = np.zeros((6, K))
        durations = []
        fine = 8 * N + 1
        for p in range(P):
            qa, qb = bounds_q[p], bounds_q[p + 1]
            ca_ = np.array(q_matrix(*qa[:4]).apply(*centroid)) + qa[4:6]
            cb_ = np.array(q_matrix(*qb[:4]).apply(*centroid)) + qb[4:6]
            if request.objective is Objective.EFFORT:
                Tp = float(request.duration) * lengths[p] / sum(lengths)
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

    def warm_guess(self, plan: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """An initial guess from a previous plan document of the same structure."""
        samples = plan["samples"]
        t = np.asarray(samples["t"], float)
        q = np.asarray(samples["q"], float)
        m = q_matrix(q[:, 0], q[:, 1], q[:, 2], q[:, 3])
        ch = np.column_stack([*m, q[:, 4], q[:, 5]])
        phases = plan.get("phases") or []
        P, N = self.problem.phases, self.problem.settings.segments_per_phase
        if len(phases) != P:
            raise ValueError("warm start: phase count differs")
        bounds = [0.0] + [float(ph["t1"]) for ph in phases]
        vel = np.gradient(ch, t, axis=0)
        acc = np.gradient(vel, t, axis=0)
        cols, jerks = [], []
        for p in range(P):
            Tp = bounds[p + 1] - bounds[p]
            knots = np.linspace(bounds[p], bounds[p + 1], N + 1)
            blockx = np.vstack([np.array([np.interp(knots, t, arr[:, i]) for i in range(6)]) * Tp**e for e, arr in enumerate((ch, vel, acc))])
            cols.append(blockx)
            jerks.append(np.diff(blockx[12:18], axis=1) * N)
        return {"X": np.hstack(cols), "J": np.hstack(jerks), "T": np.diff(bounds)}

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

    def solve(self, params: np.ndarray, guess: Mapping[str, np.ndarray]) -> "RawSolution":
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
        sol = self.solver(x0=w0, p=params, lbx=lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg)
        elapsed = time.perf_counter() - t0
        stats = self.solver.stats()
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


def box_center(shape: np.ndarray, refs: np.ndarray) -> np.ndarray:
    """Centre (m) of the bounding box of the points Q(shape) refs."""
    m = q_matrix(*shape)
    pts = np.array([m.apply(*a) for a in refs])
    return (pts.min(axis=0) + pts.max(axis=0)) / 2


def fitting_shape(vehicle: Any, region: np.ndarray, sigma_r0: float) -> np.ndarray:
    """(lambda1, lambda2, sigma_r, sigma_d) of a shape whose disks fit the convex ``region``
    in every edge direction: the least squeeze (one strain below 1, across one of the edge
    normals) over a grid of rotations, nearest to ``sigma_r0`` among equals. Elbow-angle limits
    are respected; falls back to the reference shape."""
    lim = vehicle.limits
    lo = vehicle.lambda_min
    edges = np.roll(region, -1, axis=0) - region
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1) / np.linalg.norm(edges, axis=1, keepdims=True)
    widths = np.ptp(region @ normals.T, axis=0)
    r = vehicle.cell_radius
    refs = vehicle.boundary_reference
    link_vecs = np.array([np.subtract(vehicle.cell(l.cell).reference, vehicle.cell(l.neighbor).reference) for l in vehicle.links])
    reach = np.array([l.reach(r) for l in vehicle.links])
    dmin = 2 * reach * math.sin(lim.elbow_min / 2) * 1.02
    dmax = 2 * reach * math.sin(lim.elbow_max / 2)
    best = None
    for lam in np.linspace(1.0, lo * 1.01, 17):
        for rot in sigma_r0 + np.concatenate([[0.0], np.linspace(-math.pi / 2, math.pi / 2, 19)]):
            for n in normals if lam < 1.0 else normals[:1]:
                q = np.array([lam, 1.0, rot, math.atan2(n[1], n[0]) - rot])  # squeezed across n
                m = q_matrix(*q)
                pts = np.array([m.apply(*a) for a in refs])
                if np.any(np.ptp(pts @ normals.T, axis=0) + 2 * r > 0.97 * widths):
                    continue
                dist = np.hypot(*m.apply(link_vecs[:, 0], link_vecs[:, 1]))
                if np.any(dist < dmin) or np.any(dist > dmax):
                    continue
                best = q
                break
            if best is not None:
                return best
    return np.array([1.0, 1.0, sigma_r0, 0.0])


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
    from planner.kinematics import singular_values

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


def transcription_for(problem: OcpProblem, cache: dict[Any, Any] | None) -> tuple[Transcription, bool]:
    """The cached transcription of ``problem`` (built on first use); True when just built."""
    if cache is not None and problem in cache:
        return cache[problem], False
    tr = Transcription(problem)
    if cache is not None:
        cache[problem] = tr
    return tr, True


def solve_request(
    request: PlanRequest,
    *,
    rate_hz: float = 50.0,
    cache: dict[Any, Any] | None = None,
    warm_start: Mapping[str, Any] | None = None,
    settings: OcpSettings | None = None,
) -> "PlanResult":
    """Plan ``request`` by optimal control. Returns a ``PlanResult`` (see planner.api).

    When IPOPT fails (or reports local infeasibility) on the first transcription, the request
    is tried once more on a transcription with other segment counts (``retry_segments``): the
    problem is nonconvex and another grid often converges where the first did not.
    """
    settings = settings or OcpSettings()
    result = _solve_once(request, rate_hz, cache, warm_start, settings)
    if result.status is PlanStatus.OPTIMAL or result.info.get("stage") == "precheck":
        return result
    for segments in settings.retry_segments:
        retry = _solve_once(request, rate_hz, cache, None, replace(settings, segments_per_phase=segments))
        if retry.status is PlanStatus.OPTIMAL:
            retry.plan["solver"]["retried_after"] = result.message
            return retry
    return result


def _solve_once(
    request: PlanRequest,
    rate_hz: float,
    cache: dict[Any, Any] | None,
    warm_start: Mapping[str, Any] | None,
    settings: OcpSettings,
) -> "PlanResult":
    from planner.api import PlanResult

    try:
        check_request(request, clearance=settings.corridor_clearance)
    except Infeasible as exc:
        return PlanResult(PlanStatus.INFEASIBLE, str(exc), None, {"stage": "precheck"})
    problem = OcpProblem.from_request(request, settings)
    tr, built = transcription_for(problem, cache)
    params = tr.parameters(request)
    guess = tr.initial_guess(request)
    if warm_start is not None:
        try:
            guess = tr.warm_guess(warm_start)
        except (KeyError, ValueError, TypeError):
            pass  # a plan of another structure: fall back to the default guess
    raw = tr.solve(params, guess)
    total_iterations, total_time, refinements = raw.iterations, raw.solve_time_s, 0
    while True:
        violations = tr.violations(raw.g)
        traj = tr.trajectory(raw.solution)
        duration = grid_duration(traj.duration, rate_hz)
        grid = Rescaled(traj, duration)
        excess = sampled_excess(grid, request, 2 * rate_hz)
        if not (raw.success and not violations and excess) or refinements >= settings.max_refinements:
            break
        # the nonlinear limits hold at the checkpoints but not everywhere between them: solve
        # again with larger margins, from this solution
        refinements += 1
        settings = replace(
            settings,
            strain_margin=settings.strain_margin * 3,
            rate_safety=1 - (1 - settings.rate_safety) * 2,
        )
        problem = OcpProblem.from_request(request, settings)
        tr, built_again = transcription_for(problem, cache)
        built = built or built_again
        raw = tr.solve(tr.parameters(request), raw.solution)
        total_iterations += raw.iterations
        total_time += raw.solve_time_s
    samples = evaluate(grid, request.vehicle, sample_times(duration, rate_hz), request.start.vector())
    solver_info = {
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
        status, message = PlanStatus.OPTIMAL, "optimal"
    elif raw.success and not violations:
        status = PlanStatus.FAILED
        message = "limits exceeded between checkpoints after refinement: " + ", ".join(f"{k} ({v:.3g})" for k, v in excess.items())
    elif "Infeasible" in raw.return_status:
        status = PlanStatus.INFEASIBLE
        message = "solver found the problem locally infeasible; most violated: " + ", ".join(
            f"{n} ({v:.3g})" for n, v in violations[:3]
        )
    else:
        status = PlanStatus.FAILED
        message = f"solver stopped ({raw.return_status}); most violated: " + (
            ", ".join(f"{n} ({v:.3g})" for n, v in violations[:3]) or "none"
        )
    doc = build_plan(
        request,
        samples,
        status=status,
        method="ocp",
        rate_hz=rate_hz,
        solver=solver_info,
        phases=[{**ph, "t0": ph["t0"] * duration / traj.duration, "t1": ph["t1"] * duration / traj.duration} for ph in tr.phase_times(raw.solution)],
        active_constraints=tr.active(raw.g),
        message=message,
    )
    return PlanResult(status, message, doc, {"solve_time_s": raw.solve_time_s, "built": built})
