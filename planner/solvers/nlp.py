"""The nonlinear transcription, solved by IPOPT through CasADi (the fallback and the polish).

``NlpProblem`` is the structure a built solver depends on (vehicle, limits, phase structure,
goal mask, objective); ``NlpTranscription`` turns it into one CasADi NLP with parameters
(start, goal, corridor half-planes, duration) and builds the solver once; ``solve_nlp`` runs it
on a request with the refinement and retry policy and returns an ``NlpOutcome``. IPOPT runs
with pinned BLAS threads and fixed MUMPS orderings (``NlpSettings.tuned``) so its path does
not depend on the machine's load.

Transcription: the convex planner's trajectory model (``planner.solvers.spline``): the six
channels (Q11, Q12, Q21, Q22, d1, d2) are C1 piecewise quadratics (piecewise-constant
acceleration), one phase per corridor region with free duration and ``N`` equal segments. The
polish and the fallback run on the convex plan's own grid (its segments), so the convex plan
is a point of this NLP and the polish starts from it. Per segment
- corridor half-planes on the three Bernstein points of the three boundary cells hold on the
  whole segment, for every cell (positions are convex combinations of the boundary cells'),
- speeds (linear per segment) hold on the whole segment when they hold at knots,
- accelerations are constant per segment,
- the nonlinear conditions (strain, elbow angles and rates) are imposed at knots and segment
  midpoints, with a small conservative margin, and checked afterwards on the sample grid.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from planner.ocp import OcpStructure, ProblemData
from planner.request.parse import Objective, PlanRequest
from planner.settings import NlpSettings
from planner.solvers import nlp_constraints as C
from planner.solvers.layout import VectorLayout
from planner.solvers.nlp_guess import N_STATE, default_guess
from planner.solvers.spline import PhaseSplines
from planner.threads import single_threaded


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
    """What a built IPOPT solver depends on: the vehicle, its limits, the problem's structure
    (``planner.ocp.OcpStructure``) and the transcription's settings."""

    vehicle_key: str
    vehicle: Any = field(compare=False, hash=False)
    limits: tuple[float, ...]
    structure: OcpStructure
    settings: NlpSettings

    @property
    def phases(self) -> int:
        return self.structure.phases

    @staticmethod
    def of(request: PlanRequest, data: ProblemData, settings: NlpSettings) -> "NlpProblem":
        v = request.vehicle
        key = repr((v.cell_radius, [(c.id, c.neighbors, c.arm_lengths, c.reference, c.powered) for c in v.cells]))
        return NlpProblem(key, v, tuple(v.limits.to_dict().values()), data.structure, settings)

    @staticmethod
    def from_request(request: PlanRequest, settings: NlpSettings) -> "NlpProblem":
        return NlpProblem.of(request, ProblemData.of(request), settings)


@dataclass(frozen=True)
class ConstraintBlock:
    """A named run of constraint rows in the NLP's g vector (for diagnostics)."""

    name: str
    start: int
    stop: int


class _Rows:
    """The NLP's constraint rows as they are added: expressions, bounds, named blocks."""

    def __init__(self, disabled: tuple[str, ...] | frozenset[str]) -> None:
        self.g: list[Any] = []
        self.lbg: list[float] = []
        self.ubg: list[float] = []
        self.blocks: list[ConstraintBlock] = []
        self._disabled = disabled
        self._n = 0
        self._functions: dict[tuple[int, bool, int], Any] = {}

    def add(self, name: str, exprs: list[Any], lo: Any, hi: Any) -> None:
        import casadi as ca

        ex = ca.vertcat(*exprs)
        m = int(ex.numel())
        self.g.append(ex)
        self.lbg.extend(np.broadcast_to(np.asarray(lo, float), (m,)).tolist())
        self.ubg.extend(np.broadcast_to(np.asarray(hi, float), (m,)).tolist())
        self.blocks.append(ConstraintBlock(name, self._n, self._n + m))
        self._n += m

    def add_c(self, con: C.Constraint, x: Any, xd: Any = None, params: Any = None, tag: str = "") -> None:
        if con.name.split("[")[0] in self._disabled:
            return
        n_params = -1 if params is None else int(params.numel())
        self.add(con.name + tag, [self._function(con, xd is not None, n_params)(*[a for a in (x, xd, params) if a is not None])],
                 con.lower, con.upper)

    def _function(self, con: C.Constraint, with_xd: bool, n_params: int) -> Any:
        """``con`` as one CasADi function of symbolic inputs, built once per constraint: each
        checkpoint is then one call (inlined into the graph by CasADi) instead of the same
        scalar expressions rebuilt operation by operation in Python (most of the NLP's build)."""
        import casadi as ca

        key = (id(con), with_xd, n_params)  # every add_c runs while its families live: no id is reused
        if key not in self._functions:
            x = ca.SX.sym("x", 6)
            xd = ca.SX.sym("xd", 6) if with_xd else None
            par = ca.SX.sym("par", n_params) if n_params >= 0 else None
            inputs = [a for a in (x, xd, par) if a is not None]
            name = "atugv_" + "".join(c if c.isalnum() else "_" for c in con.name)
            self._functions[key] = ca.Function(name, inputs, [ca.vertcat(*con(x, xd, par))])
        return self._functions[key]


@dataclass(frozen=True)
class _Families:
    strain: Any
    strain_inner: Any
    speed: Any
    accel: Any
    elbow: Any
    rate: Any
    regions: list[Any]
    goal: Any
    goal_sign: Any


class NlpTranscription:
    """The NLP of one ``NlpProblem`` with its solver, built once and reused."""

    def __init__(self, problem: NlpProblem) -> None:
        import casadi as ca

        t0 = time.perf_counter()
        self.problem = problem
        P, N = problem.phases, problem.settings.segments_per_phase
        # Per phase p: N segments in normalized time sigma in [0, 1] (step 1/N); states are the
        # channels and their sigma-derivatives at the knots (``PhaseSplines``' X and V), so the
        # dynamics are linear and the phase duration T_p enters only the limits (physical rate =
        # x' / T_p, acceleration N (x'_{k+1} - x'_k) / T_p^2). Decision variables are scaled by
        # nominal phase durations Tn (parameters, from the initial guess) so that all are of the
        # order of physical values: x' = Tn xh', T = Tn tau.
        self.w_layout = VectorLayout.of(("Xh", N_STATE, P * (N + 1)), ("tau", P))
        self.p_layout = VectorLayout.of(
            ("start", 6), ("goal", 7), ("duration", 1), ("tnom", P),
            *[(f"region{p}", 3 * e) for p, e in enumerate(problem.structure.region_edges)],
        )
        w = ca.SX.sym("w", self.w_layout.size)
        par = ca.SX.sym("p", self.p_layout.size)
        dv = self.w_layout.unpack(w)
        pv = {b.name: par[self.p_layout.slice(b.name)] for b in self.p_layout.blocks}
        tnom = pv["tnom"]
        T = dv["tau"] * tnom
        X = ca.horzcat(*[ca.vertcat(dv["Xh"][0:6, c], dv["Xh"][6:12, c] * tnom[c // (N + 1)]) for c in range(P * (N + 1))])
        rows = _Rows(problem.settings.disabled)
        self._constraints(rows, X, T, pv)
        f = self._objective(rows, X, T, pv)
        gg = ca.vertcat(*rows.g)
        self.lbg, self.ubg = np.array(rows.lbg), np.array(rows.ubg)
        self.blocks = rows.blocks
        self._deadline = DeadlineCallback(self.w_layout.size, int(gg.numel()), self.p_layout.size)
        self.solver = ca.nlpsol("atugv_ocp", "ipopt", {"x": w, "p": par, "f": f, "g": gg}, self._options())
        self._g = ca.Function("atugv_g", [w, par], [gg])  # constraint rows at a point (diagnostics)
        self.tnom_slice = self.p_layout.slice("tnom")
        self.build_time_s = time.perf_counter() - t0

    def _families(self) -> _Families:
        """The constraint families of ``planner.ocp``'s problem as this transcription imposes them
        (the limits with its margins)."""
        problem, s = self.problem, self.problem.settings
        v, lim = problem.vehicle, problem.vehicle.limits
        refs = v.boundary_reference
        lam_min = v.lambda_min * (1 + s.strain_margin)
        gm = problem.structure.mask
        return _Families(
            strain=C.strain_bounds(lam_min, lim.lambda_max, s.strain_smoothing),
            # inside the trajectory the upper bound gets the margin too; the first and last segment
            # keep the plain bound, since start and goal may sit on it (lambda = lambda_max = 1)
            strain_inner=C.strain_bounds(lam_min, lim.lambda_max * (1 - s.strain_margin), s.strain_smoothing),
            speed=C.cell_speed(lim.v_max * s.limit_safety, refs),
            accel=C.cell_acceleration(lim.a_max * s.limit_safety, refs),
            elbow=C.elbow_angle_limits(v, lim.elbow_min * (1 + s.strain_margin), lim.elbow_max * (1 - s.strain_margin),
                                       v.lambda_min, lim.lambda_max),
            rate=C.elbow_rate_limits(v, lim.elbow_rate_max * s.rate_safety, lim.elbow_max, lim.lambda_max, s.exact_rate_directions),
            regions=[C.corridor_region(p, e, v.cell_radius + lim.clearance, refs) for p, e in enumerate(problem.structure.region_edges)],
            goal=C.goal_conditions(gm.lambdas, gm.sigma_r, gm.sigma_d, gm.translation, gm.isotropic),
            goal_sign=C.goal_orientation_sign(gm.sigma_r, gm.lambdas),
        )

    def _constraints(self, rows: "_Rows", X: Any, T: Any, pv: Mapping[str, Any]) -> None:
        """Start, phase continuity, dynamics, corridor, speed, acceleration, the nonlinear
        limits at segment midpoints and knots, goal: rows of the NLP's g vector."""
        fam = self._families()
        P, N = self.problem.phases, self.problem.settings.segments_per_phase
        K = P * N
        checkpoint = [c for c in (fam.strain, fam.elbow, fam.rate) if c is not None]
        ds = 1.0 / N
        col = lambda p, n: p * (N + 1) + n  # noqa: E731  column of knot n of phase p
        rows.add("start", [X[0:6, 0] - pv["start"], X[6:12, 0]], 0.0, 0.0)
        for p in range(P):
            Tp, region, rp = T[p], fam.regions[p], pv[f"region{p}"]
            if p > 0:
                a, b, Tq = col(p - 1, N), col(p, 0), T[p - 1]
                rows.add(f"phase_continuity {p}", [X[0:6, b] - X[0:6, a], X[6:12, b] / Tp - X[6:12, a] / Tq], 0.0, 0.0)
                rows.add_c(region, X[0:6, b], params=rp, tag=f" phase {p} start")
            for n in range(N):
                k = p * N + n
                c0, c1 = col(p, n), col(p, n + 1)
                x, v0, v1 = X[0:6, c0], X[6:12, c0], X[6:12, c1]
                acc = (v1 - v0) * N  # the segment's sigma-acceleration
                rows.add("dynamics", [X[0:6, c1] - x - (v0 + v1) * ds / 2], 0.0, 0.0)
                # Bernstein control points of the quadratic position (the first segment's middle
                # one is the start itself, at rest: checked before solving, without the clearance)
                hull = [x + v0 * ds / 2] if k > 0 else []
                for pt in hull + [X[0:6, c1]]:
                    rows.add_c(region, pt, params=rp, tag=f" segment {k}")
                # the velocity is linear per segment: its knots bound it; those that the start and
                # goal fix at rest are left out (a constraint whose gradient vanishes there only
                # hurts the solver)
                if k + 1 < K:
                    rows.add_c(fam.speed, v1 / Tp, tag=f" knot {k + 1}")
                rows.add_c(fam.accel, acc / Tp**2, tag=f" segment {k}")
                xm = x + v0 * ds / 2 + acc * ds**2 / 8
                vm = (v0 + v1) / 2
                final = k + 1 == K
                edge = k == 0 or k >= K - 2
                for con in checkpoint:
                    if con is fam.strain and not edge:
                        con = fam.strain_inner
                    rows.add_c(con, xm, vm / Tp, tag=f" segment {k}")
                    if not (final and con is fam.strain and self.problem.structure.mask.lambdas):
                        rows.add_c(con, X[0:6, c1], v1 / Tp, tag=f" knot {k + 1}")
        last = col(P - 1, N)
        rows.add_c(fam.goal, X[0:6, last], params=pv["goal"])
        if fam.goal_sign is not None:
            rows.add_c(fam.goal_sign, X[0:6, last], params=pv["goal"])
        rows.add("goal_rest", [X[6:12, last]], 0.0, 0.0)

    def _accelerations(self, X: Any) -> list[Any]:
        """The sigma-acceleration of every segment (6-vectors), in order."""
        P, N = self.problem.phases, self.problem.settings.segments_per_phase
        return [(X[6:12, p * (N + 1) + n + 1] - X[6:12, p * (N + 1) + n]) * N for p in range(P) for n in range(N)]

    def _objective(self, rows: "_Rows", X: Any, T: Any, pv: Mapping[str, Any]) -> Any:
        """Minimum time (with small smoothing and phase-split terms) or minimum effort over the
        requested duration (a row of ``rows``)."""
        import casadi as ca

        s = self.problem.settings
        P, N = self.problem.phases, s.segments_per_phase
        ds = 1.0 / N
        accs = self._accelerations(X)
        tnom = pv["tnom"]
        # the change of acceleration between segments of a phase over the segment's nominal length
        # (~ physical jerk, units of x / s^3), squared and integrated: a small smoothing term that
        # keeps the optimum isolated
        jerk_sq = 0
        for p in range(P):
            h = tnom[p] * ds
            for n in range(N - 1):
                jerk_sq += ca.sumsqr((accs[p * N + n + 1] - accs[p * N + n]) / tnom[p] ** 2 / h) * h
        if self.problem.structure.objective is Objective.TIME:
            # the split between phases is not unique where consecutive regions overlap widely: a
            # small quadratic term on the phase durations makes the optimum isolated
            return ca.sum1(T) + s.jerk_weight * jerk_sq + s.phase_weight * ca.sumsqr(T)
        rows.add("duration", [ca.sum1(T) - pv["duration"]], 0.0, 0.0)
        # integral of the summed squared accelerations of all cells, exact for the constant
        # acceleration of each segment: sum_i |A_i|^2 = tr(C S C^T) with S the second
        # moments of [a_i, 1] and C the channel accelerations per axis.
        S = np.zeros((3, 3))
        for ax, ay in self.problem.vehicle.reference:
            phi = np.array([ax, ay, 1.0])
            S += np.outer(phi, phi)
        Sx = ca.DM(S)

        def quad(c: Any) -> Any:
            rx, ry = ca.vertcat(c[0], c[1], c[4]), ca.vertcat(c[2], c[3], c[5])
            return ca.bilin(Sx, rx, rx) + ca.bilin(Sx, ry, ry)

        f = 0
        for p in range(P):
            acc = sum(quad(accs[p * N + n]) for n in range(N))
            f += acc * ds / T[p] ** 3  # physical acceleration x'' / T^2, dt = T dsigma
        return f + 1e-6 * jerk_sq

    def _options(self) -> dict[str, Any]:
        s = self.problem.settings
        return {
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
            "iteration_callback": self._deadline,
        }

    # -------------------------------------------------------------------------------------
    def parameters(self, data: ProblemData) -> np.ndarray:
        """The parameter vector of one request's numbers (``planner.ocp.ProblemData``)."""
        values = {"start": data.start, "goal": [*data.goal, 0.0], "duration": [data.duration or 0.0],
                  "tnom": np.ones(self.problem.phases)}
        for p, (normals, offsets) in enumerate(data.halfplanes):
            values[f"region{p}"] = np.column_stack([normals, offsets]).reshape(-1)
        return self.p_layout.pack(values)

    def initial_guess(self, request: PlanRequest) -> dict[str, np.ndarray]:
        """The default guess (``planner.solvers.nlp_guess.default_guess``) on this grid."""
        return default_guess(request, self.problem.phases, self.problem.settings.segments_per_phase)

    def guess_from(self, traj: Any) -> dict[str, np.ndarray]:
        """An initial guess from a trajectory with the same phases (``channels(t)`` and
        ``phase_bounds()``), e.g. the convex planner's solution or a previous plan; a
        ``PhaseSplines`` on this grid is taken as it is (the convex plan is a point of this NLP)."""
        bounds = np.asarray(traj.phase_bounds(), float)
        P, N = self.problem.phases, self.problem.settings.segments_per_phase
        if len(bounds) != P + 1:
            raise ValueError(f"guess: {len(bounds) - 1} phases, the transcription has {P}")
        if isinstance(traj, PhaseSplines) and traj.segments == N:
            return {"X": np.vstack([traj.X, traj.V]), "T": np.array(traj.T, float)}
        cols = []
        for p in range(P):
            Tp = bounds[p + 1] - bounds[p]
            knots = np.linspace(bounds[p], bounds[p + 1], N + 1)
            x, xd, _ = traj.channels(knots)
            cols.append(np.vstack([x.T, xd.T * Tp]))
        X = np.hstack(cols)
        X[6:, 0] = 0.0
        X[6:, -1] = 0.0
        return {"X": X, "T": np.diff(bounds)}

    def decision_vector(self, guess: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Scaled decision vector and nominal durations from a guess in normalized-time units
        (``X``: channels over their sigma-derivatives, ``T`` phase durations in s)."""
        P, N = self.problem.phases, self.problem.settings.segments_per_phase
        tn = np.maximum(np.asarray(guess["T"], float).ravel(), 1e-3)
        X = np.array(guess["X"], float)
        X[6:12] /= np.repeat(tn, N + 1)
        return self.w_layout.pack({"Xh": X, "tau": np.ones(P)}), tn

    def unscaled(self, w: np.ndarray, tnom: np.ndarray) -> dict[str, np.ndarray]:
        """The solution in normalized-time units (inverse of ``decision_vector``)."""
        N = self.problem.settings.segments_per_phase
        d = self.w_layout.unpack(w)
        X = d["Xh"].copy()
        X[6:12] *= np.repeat(tnom, N + 1)
        return {"X": X, "T": d["tau"].ravel() * tnom}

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

    def violations_at(self, params: np.ndarray, guess: Mapping[str, np.ndarray]) -> list[tuple[str, float]]:
        """``violations`` of the rows at a guess (e.g. how far the convex plan is from this NLP's
        feasible set: its margins)."""
        w0, tnom = self.decision_vector(guess)
        params = params.copy()
        params[self.tnom_slice] = tnom
        return self.violations(np.asarray(self._g(w0, params), float).ravel())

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

    def trajectory(self, d: Mapping[str, np.ndarray]) -> PhaseSplines:
        """The solved motion (``PhaseSplines``: physical time, s) from a solution in
        normalized-time units."""
        N = self.problem.settings.segments_per_phase
        return PhaseSplines(d["X"][0:6].copy(), d["X"][6:12].copy(), np.asarray(d["T"], float).ravel().copy(), N)

    def phase_times(self, d: Mapping[str, np.ndarray]) -> list[dict[str, Any]]:
        T = np.asarray(d["T"]).ravel()
        ends = np.cumsum(T)
        return [{"region": p, "t0": float(ends[p] - T[p]), "t1": float(ends[p])} for p in range(len(T))]


@dataclass(frozen=True)
class RawSolution:
    solution: Mapping[str, np.ndarray]  # X (channels over sigma-derivatives), T (s) in normalized-time units
    g: np.ndarray
    success: bool
    return_status: str
    iterations: int
    solve_time_s: float


__all__ = ["N_STATE", "NlpProblem", "NlpTranscription", "RawSolution"]
