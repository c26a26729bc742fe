"""The convex transcription: one second-order cone program around a reference trajectory.

Built in named steps — ``variables`` (the layout), ``constraints``, ``objective`` — into a
``ConicProgram`` (``planner.solvers.conic``). The trajectory model is ``planner.solvers.spline``: per phase
(one per corridor region) ``N`` quadratic segments in normalized time, free duration ``T_p``.
Every constraint is a convex *inner* restriction imposed on Bernstein control points, so it
holds on the whole trajectory (docs/planner.md lists each and why it is conservative). The
only references the restrictions need are

- the phase durations ``T_r`` (acceleration ``|x''| <= a T^2`` by the tangent of ``T^2``; the
  velocity continuity between phases, linearized),
- one rotation ``theta`` per segment (smaller strain) and one direction ``eta`` per segment and
  link direction (elbow minimum),
- the free goal angles (rotation ``psi``, strain axis ``phi``), linearized on their circles.

Modes: ``FREE`` (durations free in a trust region, slack on the geometric restrictions with an
exact penalty, or without slack about a feasible reference) and ``FIXED_RATIO`` (the durations a common multiple ``tau`` of given ones, so
continuity is exact; no slack) — the polish, and with ``tau = 1`` the minimum-effort solve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np
import scipy.sparse as sp

from planner.constraints import link_directions
from planner.model.vehicle import Vehicle
from planner.ocp import GoalMask, ProblemData
from planner.request.parse import Objective
from planner.settings import SocpSettings
from planner.solvers import conic_constraints as K
from planner.solvers import elbow_rate as ER
from planner.solvers.conic import Cone, ConeBlock, ConicProgram, SolverReuse
from planner.solvers.layout import VectorLayout
from planner.solvers.sparse_rows import SparseRows
from planner.solvers.spline import PhaseSplines


class Mode(str, Enum):
    FREE = "free"
    FIXED_RATIO = "fixed_ratio"


SLACK_FAMILIES = ("corridor", "strain_min", "elbow_min")
NOT_LIMITS = ("duration_trust", "tau_range", "slack", "goal_angle_trust", "goal_orientation", "rate_aux")  # blocks that are not physical limits


@dataclass(frozen=True, eq=False)
class Reference:
    """Where the restrictions are taken: a trajectory and the angles derived from it."""

    splines: PhaseSplines
    theta: np.ndarray  # (P N,) rad, reference rotation per segment
    eta: np.ndarray  # (P N, D) rad, reference direction per segment and elbow-minimum direction
    goal_angles: np.ndarray  # (2,) rad: psi (rotation), phi (strain axis)
    exact_rates: bool = False  # the elbow rate linearized about this (feasible) trajectory, not the fixed restriction
    rate_scale: float = 1.0  # share of the elbow-rate limit the linearized restriction plans to (< 1 after an excess between points)


@dataclass(frozen=True, eq=False)
class SocpSolution:
    splines: PhaseSplines
    goal_angles: np.ndarray
    slack: dict[str, float]  # largest slack per family
    tau: float
    z: np.ndarray  # the whole decision vector


class SocpTranscription:
    """The SOCP of one problem structure (vehicle with limits, phases, goal mask, objective)."""

    def __init__(self, vehicle: Vehicle, phases: int, region_edges: tuple[int, ...], mask: GoalMask, settings: SocpSettings,
                 *, moving_start: bool = False) -> None:
        self.vehicle = vehicle
        self.moving_start = moving_start  # the start's velocity is given, not zero: its first mid point is free
        self.P = phases
        self.N = settings.segments_per_phase
        self.region_edges = region_edges
        self.mask = mask
        self.settings = settings
        lim = vehicle.limits
        dirs = link_directions(vehicle, lim.elbow_min, lim.elbow_max, lim.lambda_max)
        lam_min = vehicle.lambda_min
        self.min_dirs = [d for d in dirs if d.stretch_min > lam_min]
        self.max_dirs = [d for d in dirs if d.stretch_max < lim.lambda_max]
        rate_dirs = link_directions(vehicle, 1e-6, lim.elbow_max, lim.lambda_max)
        self.rate_margin = min(d.rate_margin for d in rate_dirs)
        self.rate_dirs = [K.RateDirection(d.u, d.rho, min(d.stretch_max, lim.lambda_max)) for d in rate_dirs]
        self.rate_dir_margin = np.array([d.rate_margin for d in rate_dirs])
        self.n_exact = (min(settings.rate_directions, len(rate_dirs)), min(settings.rate_directions_max, len(rate_dirs)))
        self.refs = vehicle.boundary_reference
        self._variables()
        self._points()
        self._maps()
        self._static: tuple[ProblemData, list[ConeBlock]] | None = None  # the reference-free blocks of one request
        self.reuse = SolverReuse()  # the conic solver of the last program, for the next of the same structure

    # ---- variables ------------------------------------------------------------------------
    def _variables(self) -> None:
        P, N = self.P, self.N
        self.K = P * (N + 1)  # knot columns
        self.n_rate_points = P * (N + 1) - 2 + P * N * self.settings.rate_points
        self.n_pos_points = 0
        self.layout = VectorLayout.of(
            ("X", 6, self.K), ("V", 6, self.K), ("T", P), ("tau", 1), ("goal", 2),
            ("slack", len(SLACK_FAMILIES) * P), ("smax", P * (2 * N + 1)), ("rate", self.n_rate_points),
            ("erate", 2 * self.n_exact[1] * self.n_rate_points),  # room for the most directions linearized; unused columns are left out
        )
        self.n = self.layout.size
        self._x0 = self.layout.slice("X").start
        self._v0 = self.layout.slice("V").start

    def col(self, name: str, index: int = 0) -> int:
        return self.layout.slice(name).start + index

    def slack_col(self, family: str, phase: int) -> int:
        return self.col("slack", SLACK_FAMILIES.index(family) * self.P + phase)

    def _map(self, cols: np.ndarray, vweights: np.ndarray, xweight: float = 1.0) -> K.PointMap:
        """Point map: channels X[:, c] * xweight + V[:, c] * w for each (c, w)."""
        cols = np.asarray(cols, int)
        return self._combination(cols, xweight, [(cols, vweights)])

    def _hull_map(self, cols: np.ndarray, a: np.ndarray, b: np.ndarray) -> K.PointMap:
        """Point map: channels X[:, c] + a V[:, c] + b V[:, c + 1] for each (c, a, b)."""
        cols = np.asarray(cols, int)
        return self._combination(cols, 1.0, [(cols, a), (np.minimum(cols + 1, self.K - 1), b)])  # (weight 0 at the last knot)

    def _combination(self, cols: np.ndarray, xweight: float, vterms: list[tuple[np.ndarray, np.ndarray]]) -> K.PointMap:
        """Point map: X[:, c] * xweight plus V[:, c_k] * w_k for each term (c_k, w_k) of ``vterms``."""
        n = len(cols)
        j = np.arange(6)[None, :]
        index = [self._x0 + j + 6 * cols[:, None]] + [self._v0 + j + 6 * np.asarray(c, int)[:, None] for c, _ in vterms]
        weight = [np.full((n, 6), float(xweight))] + [np.broadcast_to(np.asarray(w, float)[:, None], (n, 6)) for _, w in vterms]
        return K.PointMap(np.stack(index, axis=2), np.stack(weight, axis=2), self.n)

    def _vel_map(self, cols: np.ndarray) -> K.PointMap:
        return self._map(cols, np.ones(len(cols)), xweight=0.0)

    def _acc_map(self, cols: np.ndarray) -> K.PointMap:
        """s-accelerations N (V[:, c + 1] - V[:, c]) of the segments starting at columns ``cols``."""
        cols = np.asarray(cols, int)
        n = len(cols)
        j = np.arange(6)[None, :]
        v0 = self._v0 + j + 6 * cols[:, None]
        return K.PointMap(np.stack([v0 + 6, v0], axis=2), np.stack([np.full((n, 6), float(self.N)), np.full((n, 6), -float(self.N))], axis=2), self.n)

    def _subdivided_hull(self, pieces: int = 4) -> list[tuple[float, float]]:
        """The first segment from a moving start as ``pieces`` Bernstein pieces: (a, b) of the
        points ``X[0] + a V[0] + b V[1]`` whose hull contains the segment. Its own control
        polygon reaches out along the given start velocity by half the segment: where that
        velocity heads into a bound the plan turns away from (a replan inside a squeeze), that
        one point left no feasible program (issue 23 §4: the door replanned from 28-30 %)."""
        N = self.N

        def x(f: float) -> tuple[float, float]:
            return (f - f * f / 2) / N, f * f / (2 * N)

        out = [(0.0, 0.0)]
        for j in range(pieces):
            lo, hi = j / pieces, (j + 1) / pieces
            a, b = x(lo)
            half = (hi - lo) / (2 * N)
            out += [(a + half * (1 - lo), b + half * lo), x(hi)]
        return out

    # ---- points where constraints apply ----------------------------------------------------
    def _points(self) -> None:
        P, N = self.P, self.N
        m = self.mask
        last = P - 1
        # unique position control points per phase: knots 0..N and mids 0..N-1; the first
        # phase's knot 0 and mid 0 are the start, the last phase's mid N-1 equals knot N (rest)
        pts = []  # (phase, column, v-weight, kind) kind: "start", "goal", ""
        for p in range(P):
            base = p * (N + 1)
            for k in range(N + 1):
                if p > 0 and k == 0:
                    continue  # the previous phase's last knot (position continuity)
                kind = "start" if (p == 0 and k == 0) else ("goal" if (p == last and k == N) else "")
                pts.append((p, base + k, 0.0, kind))
            for k in range(N):
                if (p == 0 and k == 0 and not self.moving_start) or (p == last and k == N - 1):
                    continue
                pts.append((p, base + k, 1.0 / (2 * N), ""))
        self.points = pts
        # segment hull points for the reference-dependent restrictions
        seg = []  # (segment index, phase, column c, weight of V[c], weight of V[c+1], kind): X[c] + a V[c] + b V[c+1]
        for p in range(P):
            base = p * (N + 1)
            for k in range(N):
                s = p * N + k
                if p == 0 and k == 0 and self.moving_start:
                    seg += [(s, p, base, a, b, "start" if (a, b) == (0.0, 0.0) else "") for a, b in self._subdivided_hull()]
                    continue
                for c, w, kind in ((base + k, 0.0, "start" if (p == 0 and k == 0) else ""),
                                   (base + k, 1.0 / (2 * N), "start" if (p == 0 and k == 0 and not self.moving_start)
                                    else ("goal" if (p == last and k == N - 1) else "")),
                                   (base + k + 1, 0.0, "goal" if (p == last and k == N - 1) else "")):
                    seg.append((s, p, c, w, 0.0, kind))
        self.hull = seg
        # knots whose velocity is free (not the start or the final rest)
        self.vel_knots = [(p, p * (N + 1) + k) for p in range(P) for k in range(N + 1)
                          if not (p == 0 and k == 0) and not (p == last and k == N)]
        self.segments = [(p, p * (N + 1) + k) for p in range(P) for k in range(N)]
        # where the linearized elbow rate applies: the free knots and ``rate_points`` evenly
        # spaced points inside every segment (fraction of the segment)
        inner = self.settings.rate_points
        self.rate_points = [(p, c, 0.0) for p, c in self.vel_knots] + [
            (p, c, j / (inner + 1)) for p, c in self.segments for j in range(1, inner + 1)]
        self.skip = {
            "corridor": {"start"} | ({"goal"} if m.complete else set()),
            "strain": {"start"} | ({"goal"} if m.lambdas else set()),
            "elbow": {"start"} | ({"goal"} if m.shape_fixed else set()),
        }

    def _select(self, items, family: str):
        return [it for it in items if it[-1] not in self.skip[family]]

    # ---- the program ------------------------------------------------------------------------
    def program(self, data: ProblemData, ref: Reference, mode: Mode, *, trust: float = 0.3, angle_trust: float = 0.3,
                objective: Objective = Objective.TIME, slack: bool = True) -> ConicProgram:
        """The SOCP about ``ref``; without ``slack`` the free mode has none either (the restrictions
        hold exactly: an interior-point solver needs a third fewer iterations without the exact
        penalty, and a reference that is a feasible plan keeps the program feasible)."""
        prog = ConicProgram(self.n)
        self.constraints(prog, data, ref, mode, trust, angle_trust, fixed_tau=objective is Objective.EFFORT, slack=slack)
        self.objective(prog, ref, mode, objective)
        return prog

    def constraints(self, prog: ConicProgram, data: ProblemData, ref: Reference, mode: Mode, trust: float, angle_trust: float,
                    fixed_tau: bool = False, slack: bool = True) -> None:
        """Every constraint: the blocks that do not depend on the reference (built once per
        request and mode, then reused) and those that do."""
        if self._static is None or self._static[0] is not data:
            static = ConicProgram(self.n)
            self._reference_free(static, data)
            self._static = (data, static.blocks)
        for block in self._static[1]:
            prog.add(block)
        self._mode_rows(prog, mode, fixed_tau, slack)
        self._reference_dependent(prog, data, ref, mode, trust, angle_trust, fixed_tau)

    def _maps(self) -> None:
        """Point maps of every constraint family, built once."""
        N = self.N
        cols = np.array([c for _, c in self.segments])
        self.dynamics_F = self._map(cols + 1, np.full(len(cols), -0.5 / N)).matrix() - self._map(cols, np.full(len(cols), 0.5 / N)).matrix()
        self.hull_maps: dict[str, list[tuple[K.PointMap, np.ndarray, int]]] = {}
        for family in ("strain", "elbow"):
            hull = self._select(self.hull, family)
            per_phase = []
            for p in range(self.P):
                mine = [h for h in hull if h[1] == p]
                if mine:
                    per_phase.append((self._hull_map(np.array([h[2] for h in mine]), np.array([h[3] for h in mine]),
                                                     np.array([h[4] for h in mine])), np.array([h[0] for h in mine]), p))
            self.hull_maps[family] = per_phase
        self.seg_cols = np.array([c for _, c in self.segments])
        self.seg_phase = np.array([p for p, _ in self.segments])
        self.acc_rows = K.cell_rows(self.refs)
        coeff = np.zeros((3, 3, 6))
        coeff[:, 1:, :] = self.acc_rows
        self.acc_F = self._acc_map(self.seg_cols).rows(coeff.reshape(-1, 6))
        self.rate_pos, self.rate_vel = ER.rate_maps(self.rate_points, self._x0, self._v0, self.N, self.n)
        self.rate_phase = np.array([p for p, _, _ in self.rate_points])

    def _mode_rows(self, prog: ConicProgram, mode: Mode, fixed_tau: bool, slack: bool) -> None:
        """The common factor ``tau`` and the slack: free (tau = 1; slack >= 0, or 0 without
        ``slack``) or fixed ratio (slack = 0; tau in its range, or 1)."""
        nslack = len(SLACK_FAMILIES) * self.P
        slack_rows = K.column(self.n, nslack, [(np.arange(nslack), self.col("slack") + np.arange(nslack), 1.0)])
        tau_row = K.column(self.n, 1, [(np.array([0]), np.array(self.col("tau")), 1.0)])
        if mode is Mode.FREE or fixed_tau:
            prog.add(ConeBlock("tau", Cone.ZERO, tau_row, np.array([-1.0])))
        else:
            lo, hi = self.settings.tau_range
            prog.add(ConeBlock("tau_range", Cone.NONNEG, SparseRows.stack([tau_row, -tau_row]), np.array([-lo, hi])))
        if mode is Mode.FREE and slack:
            prog.add(ConeBlock("slack", Cone.NONNEG, slack_rows, np.zeros(nslack)))
        else:
            prog.fix_zero(self.col("slack") + np.arange(nslack))

    def _reference_free(self, prog: ConicProgram, data: ProblemData) -> None:
        """The blocks that depend neither on the reference nor on the mode (the slack columns
        are in every mode; the fixed-ratio mode pins them at 0)."""
        s, v = self.settings, self.vehicle
        lim = v.limits
        P, N = self.P, self.N
        # dynamics: X[k+1] - X[k] - (V[k] + V[k+1]) / (2N) = 0 on every segment
        prog.add(ConeBlock("dynamics", Cone.ZERO, self.dynamics_F, np.zeros(self.dynamics_F.shape[0])))
        # the start, at rest or at the given channel rates: V[:, 0] = T_0 x'(0) (exact, linear)
        F = self._map(np.array([0]), np.zeros(1)).matrix()
        prog.add(ConeBlock("start", Cone.ZERO, F, -np.asarray(data.start, float)))
        F = self._vel_map(np.array([0])).matrix()
        if data.start_moving:
            F = F - K.column(self.n, 6, [(np.arange(6), np.full(6, self.col("T", 0)), data.start_rate)])
        prog.add(ConeBlock("start_rest" if not data.start_moving else "start_velocity", Cone.ZERO, F, np.zeros(6)))
        # phase continuity of positions
        for p in range(1, P):
            a, b = p * (N + 1) - 1, p * (N + 1)
            F = self._map(np.array([b]), np.zeros(1)).matrix() - self._map(np.array([a]), np.zeros(1)).matrix()
            prog.add(ConeBlock(f"continuity {p}", Cone.ZERO, F, np.zeros(6)))
        slack = self.slack_col

        # corridor: control points of the boundary cells inside the phase's region
        inset = v.cell_radius + data.clearance + s.corridor_margin
        pts = self._select(self.points, "corridor")
        for p in range(P):
            mine = [pt for pt in pts if pt[0] == p]
            # the first knot of a phase is the last of the previous one: both regions hold there
            if p > 0:
                mine = [(p, p * (N + 1) - 1, 0.0, "")] + mine
            if not mine:
                continue
            M = self._map(np.array([c for _, c, _, _ in mine]), np.array([w for _, _, w, _ in mine]))
            normals, offsets = data.halfplanes[p]
            prog.add(K.halfplanes_inside(f"corridor[{p}]", M, self.refs, normals, offsets, inset, slack("corridor", p)))

        # the largest strain (exact, convex) at unique control points
        pts = self._select(self.points, "strain")
        if pts:
            M = self._map(np.array([c for _, c, _, _ in pts]), np.array([w for _, _, w, _ in pts]))
            idx = [self.points.index(pt) for pt in pts]
            aux = self.col("smax") + np.array(idx)
            for block in K.strain_max("strain_max", M, aux, lim.lambda_max * (1 - s.strain_margin / 10)):
                prog.add(block)
            self._unused(prog, "smax", np.setdiff1d(np.arange(self.layout.block("smax").size), idx))
        else:
            self._unused(prog, "smax", np.arange(self.layout.block("smax").size))
        # elbow maximum as a stretch bound of the link directions
        if self.max_dirs:
            pts = self._select(self.points, "elbow")
            if pts:
                M = self._map(np.array([c for _, c, _, _ in pts]), np.array([w for _, _, w, _ in pts]))
                u = np.array([d.u for d in self.max_dirs])
                smax = np.array([d.stretch_max for d in self.max_dirs]) * (1 - s.stretch_margin)
                prog.add(K.stretch_max("elbow_max", M, u, smax))
        # speed of the boundary cells at knots (linear per segment)
        safety = 1 - s.limit_margin
        knots = np.array([c for _, c in self.vel_knots])
        kphase = np.array([p for p, _ in self.vel_knots])
        prog.add(K.norm_bounded_by_duration("speed", self._vel_map(knots), self.acc_rows, self.col("T") + kphase, lim.v_max * safety))

    def _elbow_rate(self, prog: ConicProgram, ref: Reference, duration_hi: np.ndarray) -> None:
        """The elbow rate: by the spectral norm of dQ/ds at knots (fixed, conservative) until the
        reference is a feasible plan; then, at the rate points, linearized about the reference
        (exact there) for the ``n_exact[0]`` link directions nearest their limit, and for the others
        by the spectral norm of ``dQ/ds - omega_r J Q`` (the reference's rotation rate taken out)
        until the reference approaches that bound, then for up to ``n_exact[1]`` directions."""
        lim, s = self.vehicle.limits, self.settings
        limit = lim.elbow_rate_max * (1 - s.limit_margin)
        if ref.exact_rates:
            limit *= ref.rate_scale
        nrate, nexact = self.layout.block("rate").size, self.layout.block("erate").size
        if not ref.exact_rates:
            knots = np.array([c for _, c in self.vel_knots])
            kphase = np.array([p for p, _ in self.vel_knots])
            nk = len(knots)
            for block in K.spectral_rate("elbow_rate", self._vel_map(knots), self.col("rate") + np.arange(nk), self.col("T") + kphase,
                                         limit * self.rate_margin):
                prog.add(block)
            self._unused(prog, "rate", np.arange(nk, nrate))
            self._unused(prog, "erate", np.arange(nexact))
            return
        z = np.zeros(self.n)
        z[self.layout.slice("X")] = ref.splines.X.T.ravel()
        z[self.layout.slice("V")] = ref.splines.V.T.ravel()
        blocks, rate_used, exact_used = ER.linearized_blocks(self.rate_pos, self.rate_vel, self.rate_dirs, self.rate_dir_margin, self.n_exact, z,
                                                self.rate_phase, ref.splines.T, duration_hi, limit, self.col("rate") + np.arange(nrate),
                                                self.col("erate") + np.arange(nexact), self.col("T") + self.rate_phase,
                                                np.arange(len(self.vel_knots)), near=s.rate_near, all_near=s.rate_all_near)
        for block in blocks:
            prog.add(block)
        self._unused(prog, "rate", np.arange(rate_used, nrate))
        self._unused(prog, "erate", np.arange(exact_used, nexact))

    def _reference_dependent(self, prog: ConicProgram, data: ProblemData, ref: Reference, mode: Mode, trust: float,
                             angle_trust: float, fixed_tau: bool = False) -> None:
        s, v = self.settings, self.vehicle
        lim = v.limits
        P, N = self.P, self.N
        free = mode is Mode.FREE
        Tr = ref.splines.T
        Tcol = lambda p: self.col("T", p)  # noqa: E731
        # velocity continuity between phases: V_b T_a = V_a T_b (physical velocities equal)
        for p in range(1, P):
            a, b = p * (N + 1) - 1, p * (N + 1)
            Va, Vb = self._vel_map(np.array([a])).matrix(), self._vel_map(np.array([b])).matrix()
            F = Tr[p - 1] * Vb - Tr[p] * Va
            if free:  # linearized at the reference; exact in the fixed-ratio mode (T = tau T_r)
                var_a, var_b = ref.splines.V[:, a], ref.splines.V[:, b]
                F = F + K.column(self.n, 6, [(np.arange(6), np.array(Tcol(p - 1)), var_b), (np.arange(6), np.array(Tcol(p)), -var_a)])
                g = -var_b * Tr[p - 1] + var_a * Tr[p]
            else:
                g = np.zeros(6)
            prog.add(ConeBlock(f"continuity_rate {p}", Cone.ZERO, F, g))
        self._goal(prog, data, ref, mode, angle_trust)
        rows = np.arange(P)
        if free:
            lo = np.maximum((1 - trust) * Tr, N * s.min_segment_s)
            hi = np.maximum((1 + trust) * Tr, lo * 1.01)
            F = K.column(self.n, 2 * P, [(rows, self.col("T") + rows, 1.0), (P + rows, self.col("T") + rows, -1.0)])
            prog.add(ConeBlock("duration_trust", Cone.NONNEG, F, np.concatenate([-lo, hi])))
        else:
            F = K.column(self.n, P, [(rows, self.col("T") + rows, 1.0), (rows, np.array(self.col("tau")), -Tr)])
            prog.add(ConeBlock("duration_ratio", Cone.ZERO, F, np.zeros(P)))
            hi = Tr * (1.0 if fixed_tau else self.settings.tau_range[1])
        self._elbow_rate(prog, ref, hi)
        slack = self.slack_col  # pinned at 0 in the fixed-ratio mode
        # the smaller strain, restricted by each segment's reference rotation at its control points
        lam_min = v.lambda_min * (1 + s.strain_margin)
        for M, seg, p in self.hull_maps["strain"]:
            prog.add(K.strain_min_restricted(f"strain_min[{p}]", M, ref.theta[seg], lam_min, slack("strain_min", p)))
        # the elbow minimum, restricted by each segment's reference link directions
        if self.min_dirs:
            u = np.array([d.u for d in self.min_dirs])
            smin = np.array([d.stretch_min for d in self.min_dirs]) * (1 + s.stretch_margin)
            for M, seg, p in self.hull_maps["elbow"]:
                prog.add(K.stretch_min_restricted(f"elbow_min[{p}]", M, u, ref.eta[seg], smin, slack("elbow_min", p)))
        # acceleration per segment (constant), with the tangent of T^2 at the reference
        prog.add(K.norm_bounded_by_duration("acceleration", None, self.acc_rows, self.col("T") + self.seg_phase,
                                            lim.a_max * (1 - s.limit_margin), tangent_at=Tr[self.seg_phase], base=self.acc_F))

    def _unused(self, prog: ConicProgram, block: str, index: np.ndarray) -> None:
        """Auxiliary variables that no constraint uses are fixed at 0 (the solver does not see them)."""
        prog.fix_zero(self.col(block) + np.asarray(index, np.int64))

    def _goal(self, prog: ConicProgram, data: ProblemData, ref: Reference, mode: Mode, angle_trust: float) -> None:
        """Final rest, translation, and the given goal shape; free goal angles are variables
        linearized on their circles (a trust region in FREE mode, fixed at the reference in
        the fixed-ratio mode, where the linearization is exact)."""
        m = self.mask
        L = self.K - 1
        prog.add(ConeBlock("goal_rest", Cone.ZERO, self._vel_map(np.array([L])).matrix(), np.zeros(6)))
        X = self._map(np.array([L]), np.zeros(1)).matrix()  # (6, n)
        if m.translation:
            prog.add(ConeBlock("goal", Cone.ZERO, X.take([4, 5]), -np.array(data.goal[4:6])))
        l1, l2, sr, sd = data.goal[:4]
        mag, dev = (l1 + l2) / 2, (l1 - l2) / 2
        alpha = X.left(K.ALPHA)
        beta = X.left(K.BETA)
        used = [False, False]
        psi, phi = self.col("goal", 0), self.col("goal", 1)

        def on_circle(name: str, expr: SparseRows, radius: float, offset: float, var: int | None, var_ref: float) -> None:
            """expr (2 rows: re, im) = radius e^{i (var + offset)}, or radius e^{i offset}
            without a variable; linearized at var_ref."""
            a = var_ref + offset if var is not None else offset
            c, s_ = math.cos(a), math.sin(a)
            F = expr
            g = -np.array([radius * c, radius * s_])
            if var is not None:
                F = F + K.column(self.n, 2, [(np.array([0, 1]), np.array(var), np.array([radius * s_, -radius * c]))])
                g = g - np.array([radius * s_, -radius * c]) * var_ref
            prog.add(ConeBlock(name, Cone.ZERO, F, g))

        if m.lambdas:
            if m.sigma_r:
                on_circle("goal", alpha, mag, sr, None, 0.0)
            else:
                on_circle("goal", alpha, mag, 0.0, psi, ref.goal_angles[0])
                used[0] = True
            if m.isotropic:
                prog.add(ConeBlock("goal", Cone.ZERO, beta, np.zeros(2)))
            elif m.sigma_d:
                if m.sigma_r:
                    on_circle("goal", beta, dev, sr + 2 * sd, None, 0.0)
                else:
                    on_circle("goal", beta, dev, 2 * sd, psi, ref.goal_angles[0])
            else:
                on_circle("goal", beta, abs(dev), 0.0, phi, ref.goal_angles[1])
                used[1] = True
        elif m.sigma_r:
            c, s_ = math.cos(sr), math.sin(sr)
            re, im = alpha.take([0]), alpha.take([1])
            prog.add(ConeBlock("goal", Cone.ZERO, -s_ * re + c * im, np.zeros(1)))
            prog.add(ConeBlock("goal_orientation", Cone.NONNEG, c * re + s_ * im, np.zeros(1)))
        for k, var in enumerate((psi, phi)):
            row = K.column(self.n, 1, [(np.array([0]), np.array(var), 1.0)])
            if used[k] and mode is Mode.FREE:
                F = SparseRows.stack([row, -row])
                prog.add(ConeBlock("goal_angle_trust", Cone.NONNEG, F, np.array([-(ref.goal_angles[k] - angle_trust), ref.goal_angles[k] + angle_trust])))
            else:
                prog.add(ConeBlock("goal_angle", Cone.ZERO, row, -np.array([ref.goal_angles[k] if used[k] else 0.0])))

    def objective(self, prog: ConicProgram, ref: Reference, mode: Mode, objective: Objective) -> None:
        """Minimum time: sum T_p (+ the exact penalty on slack in FREE mode) + a small
        integral of the squared channel accelerations. Minimum effort (durations fixed): the
        integral of the summed squared accelerations of every cell."""
        s, N = self.settings, self.N
        Tr = ref.splines.T
        segs = np.array([c for _, c in self.segments])
        sphase = np.array([p for p, _ in self.segments])
        Am = self._acc_map(segs).matrix().tocsr()  # (6 S, n)
        w = 1.0 / (N * Tr[sphase] ** 3)  # physical a = A / T^2, dt = T / N
        if objective is Objective.TIME:
            prog.q[self.layout.slice("T")] = 1.0
            if mode is Mode.FREE:
                prog.q[self.layout.slice("slack")] = s.slack_weight
            W = sp.diags(np.repeat(w * s.accel_weight, 6))
        else:
            cells = K.cell_rows(self.vehicle.reference)  # (N_cells, 2, 6)
            S6 = np.einsum("kri,krj->ij", cells, cells)
            W = sp.kron(sp.diags(w), sp.csr_matrix(S6))
        prog.P = (2.0 * (Am.T @ W @ Am)).tocsc()

    # ---- solution ---------------------------------------------------------------------------
    def unpack(self, z: np.ndarray) -> SocpSolution:
        d = self.layout.unpack(np.asarray(z, float))
        slack_vals = d["slack"].ravel().reshape(len(SLACK_FAMILIES), self.P)
        slack = {fam: float(np.maximum(slack_vals[k], 0).max()) for k, fam in enumerate(SLACK_FAMILIES)}
        return SocpSolution(PhaseSplines(d["X"], d["V"], d["T"].ravel(), self.N), d["goal"].ravel(), slack, float(d["tau"].ravel()[0]),
                            np.asarray(z, float))

    # ---- references -------------------------------------------------------------------------
    def reference(self, splines: PhaseSplines, previous: Reference | None = None, goal_angles: np.ndarray | None = None,
                  exact_rates: bool | None = None) -> Reference:
        """The reference angles for a trajectory: per segment the rotation (and link
        directions) that keep the largest margin over its three control points, starting from
        ``previous`` (so the margin never shrinks and the trajectory stays feasible)."""
        cp = splines.control_points()  # (6, P, N, 3)
        flat = cp.reshape(6, -1, 3)  # (6, S, 3)
        alpha = 0.5 * ((flat[0] + flat[3]) + 1j * (flat[2] - flat[1]))
        beta = 0.5 * ((flat[0] - flat[3]) + 1j * (flat[1] + flat[2]))
        prev_theta = previous.theta if previous is not None else np.angle(alpha[:, 1])
        theta = best_angles(alpha, np.abs(beta), prev_theta)
        if self.min_dirs:
            u = np.array([d.u for d in self.min_dirs])
            qu = ((flat[0][:, :, None] * u[:, 0] + flat[1][:, :, None] * u[:, 1])
                  + 1j * (flat[2][:, :, None] * u[:, 0] + flat[3][:, :, None] * u[:, 1]))  # (S, 3, D)
            prev_eta = previous.eta if previous is not None else np.angle(qu[:, 1, :])
            eta = np.stack([best_angles(qu[:, :, k], np.zeros(qu.shape[:2]), prev_eta[:, k]) for k in range(len(u))], axis=1)
        else:
            eta = np.zeros((flat.shape[1], 0))
        if goal_angles is None:
            x = splines.X[:, -1]
            a = 0.5 * ((x[0] + x[3]) + 1j * (x[2] - x[1]))
            b = 0.5 * ((x[0] - x[3]) + 1j * (x[1] + x[2]))
            base = previous.goal_angles if previous is not None else np.zeros(2)
            goal_angles = np.array([_near(np.angle(a), base[0]), _near(np.angle(b), base[1]) if abs(b) > 1e-9 else base[1]])
        if exact_rates is None:
            exact_rates = previous.exact_rates if previous is not None else False
        scale = previous.rate_scale if previous is not None else 1.0
        return Reference(splines, theta, eta, np.asarray(goal_angles, float), exact_rates, scale)

    def elbow_rate_excess(self, splines: PhaseSplines, per_segment: int = 16) -> float:
        """The largest elbow rate of ``splines`` over the limit planned to, on ``per_segment``
        points of every segment (the linearized restriction holds at its rate points only)."""
        return ER.excess(splines, self.rate_dirs, self.vehicle.limits.elbow_rate_max * (1 - self.settings.limit_margin), per_segment)


def _near(angle: float, to: float) -> float:
    return float(to + (angle - to + math.pi) % (2 * math.pi) - math.pi)


def best_angles(vectors: np.ndarray, offsets: np.ndarray, previous: np.ndarray, grid: int = 9) -> np.ndarray:
    """Per row, the angle t maximizing min_j (Re(v_j e^{-i t}) - offset_j) over candidates:
    ``previous``, the arguments of the v_j and a grid between them (rad)."""
    turned = vectors * np.exp(-1j * previous)[:, None]
    rel = np.angle(turned)  # (S, J) relative to previous
    lo, hi = rel.min(axis=1), rel.max(axis=1)
    frac = np.linspace(0.0, 1.0, grid)
    cands = np.concatenate([np.zeros((len(previous), 1)), rel, lo[:, None] + (hi - lo)[:, None] * frac], axis=1)
    margin = (np.real(turned[:, None, :] * np.exp(-1j * cands)[:, :, None]) - offsets[:, None, :]).min(axis=2)
    best = np.argmax(margin, axis=1)
    return previous + cands[np.arange(len(previous)), best]
