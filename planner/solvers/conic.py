"""A small conic program: affine maps into cones, assembled for and solved by Clarabel.

Every constraint is ``F z + g in K`` for a cone ``K`` (zero, nonnegative orthant, second-order
cones of one dimension); ``ConicProgram`` orders the blocks as Clarabel wants them
(``A z + s = b, s in K`` with ``A = -F``, ``b = g``) and ``solve`` returns a ``ConicResult``
with a status enum. The solver runs single-threaded, so two runs of one program take the
same path.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import Enum
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp

from planner.solvers.sparse_rows import SparseRows


class Cone(str, Enum):
    ZERO = "zero"
    NONNEG = "nonneg"
    SOC = "soc"


@dataclass(frozen=True, eq=False)
class ConeBlock:
    """Rows ``F z + g`` in ``kind``; for SOC, consecutive runs of ``dim`` rows are one cone
    (the first row of each run is the cone's axis)."""

    name: str
    kind: Cone
    F: SparseRows | sp.csr_matrix
    g: np.ndarray
    dim: int = 1

    def __post_init__(self) -> None:
        rows = self.F.shape[0]
        if rows != len(self.g):
            raise ValueError(f"{self.name}: F has {rows} rows, g has {len(self.g)}")
        if self.kind is Cone.SOC and (self.dim < 2 or rows % self.dim):
            raise ValueError(f"{self.name}: {rows} rows are not cones of dimension {self.dim}")

    @property
    def rows(self) -> int:
        return self.F.shape[0]

    @cached_property
    def triplets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows, cols, values) of F, computed once (a block is reused across programs)."""
        if isinstance(self.F, SparseRows):
            return self.F.r, self.F.c, self.F.v
        F = self.F.tocsr()  # rows from the row pointers: no COO matrix (scipy's checks cost more than the copy)
        rows = np.repeat(np.arange(F.shape[0], dtype=np.int64), np.diff(F.indptr))
        return rows, F.indices.astype(np.int64), F.data

RETRIED = ("NumericalError", "InsufficientProgress")  # Clarabel statuses worth one retry with other settings


class ConicStatus(str, Enum):
    SOLVED = "solved"
    INFEASIBLE = "infeasible"
    FAILED = "failed"


@dataclass(frozen=True, eq=False)
class ConicResult:
    status: ConicStatus
    x: np.ndarray
    objective: float
    iterations: int
    solve_time_s: float
    solver_status: str


class SolverReuse:
    """The Clarabel solvers of a sequence of programs (one transcription's SCP iterations, one
    plan call), the last ``keep`` structures, each kept for the next program of the same
    structure: same cones, same sparsity of P and A. Such a program's data go into it
    (``DefaultSolver.update``): no new equilibration, KKT assembly or symbolic factorization
    (door: about 1 ms instead of 10 ms of setup); the equilibration of the first program's data
    is kept, so the iterates differ from a fresh solver's in the last digits (within one plan
    call the sequence is the same every time: plans stay reproducible). Never share one
    between threads."""

    def __init__(self, keep: int = 4) -> None:
        self.keep = keep
        self.solvers: dict[tuple[Any, ...], Any] = {}  # by structure, oldest first
        self.reused = 0  # programs solved by an updated solver

    def get(self, key: tuple[Any, ...]) -> Any:
        solver = self.solvers.get(key)
        return solver if solver is not None and solver.is_data_update_allowed() else None

    def put(self, key: tuple[Any, ...], solver: Any) -> None:
        self.solvers.pop(key, None)
        self.solvers[key] = solver
        while len(self.solvers) > self.keep:
            self.solvers.pop(next(iter(self.solvers)))

    @staticmethod
    def key_of(P: sp.csc_matrix, A: sp.csc_matrix, cones: list[tuple[Cone, int, int]]) -> tuple[Any, ...]:
        return (A.shape, tuple(cones), A.indptr.tobytes(), A.indices.tobytes(), P.indptr.tobytes(), P.indices.tobytes())


@dataclass
class ConicProgram:
    """``min 1/2 z'Pz + q'z`` over the blocks; ``n`` variables."""

    n: int
    q: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (n,); zeros when left out
    P: sp.csc_matrix | None = None
    blocks: list[ConeBlock] = field(default_factory=list)
    fixed: list[np.ndarray] = field(default_factory=list)  # columns of variables fixed at 0 (see fix_zero)

    def __post_init__(self) -> None:
        if self.q.size == 0:
            self.q = np.zeros(self.n)

    def add(self, block: ConeBlock) -> None:
        if block.F.shape[1] != self.n:
            raise ValueError(f"{block.name}: F has {block.F.shape[1]} columns, the program {self.n} variables")
        if block.rows:
            self.blocks.append(block)

    def fix_zero(self, columns: np.ndarray) -> None:
        """Variables ``columns`` are 0: substituted out of the program the solver sees (their
        columns dropped, no equality rows for them), 0 in its solution."""
        if len(columns):
            self.fixed.append(np.asarray(columns, np.int64))

    def ordered(self) -> list[ConeBlock]:
        rank = {Cone.ZERO: 0, Cone.NONNEG: 1, Cone.SOC: 2}
        return sorted(self.blocks, key=lambda b: (rank[b.kind], b.dim))

    def residuals(self, z: np.ndarray) -> dict[str, float]:
        """Largest violation per block name at ``z`` (0 where satisfied)."""
        out: dict[str, float] = {}
        for b in self.blocks:
            s = b.F @ z + b.g
            if b.kind is Cone.ZERO:
                v = float(np.abs(s).max(initial=0.0))
            elif b.kind is Cone.NONNEG:
                v = float(np.maximum(-s, 0).max(initial=0.0))
            else:
                c = s.reshape(-1, b.dim)
                v = float(np.maximum(np.linalg.norm(c[:, 1:], axis=1) - c[:, 0], 0).max(initial=0.0))
            name = b.name.split(" ")[0]
            out[name] = max(out.get(name, 0.0), v)
        return out

    def active(self, z: np.ndarray, tol: float = 1e-5, skip: tuple[str, ...] = ()) -> list[str]:
        """Names (up to the first space) of inequality blocks with a row or cone at its bound."""
        out: list[str] = []
        for b in self.blocks:
            name = b.name.split(" ")[0]
            if b.kind is Cone.ZERO or name in out or name in skip:
                continue
            s = b.F @ z + b.g
            if b.kind is Cone.NONNEG:
                near = s <= tol * np.maximum(1.0, np.abs(b.g))
            else:
                c = s.reshape(-1, b.dim)
                near = c[:, 0] - np.linalg.norm(c[:, 1:], axis=1) <= tol * np.maximum(1.0, np.abs(c[:, 0]))
            if near.any():
                out.append(name)
        return out

    def solve(self, *, time_limit_s: float = 10.0, max_iter: int = 200, tol: float = 1e-8, reuse: SolverReuse | None = None) -> ConicResult:
        """Solve within ``time_limit_s``; with ``reuse``, in its solver when the structure is the
        same (its time limit then kept by a termination callback), and the solver kept there."""
        import clarabel

        blocks = self.ordered()
        offsets = np.cumsum([0] + [b.rows for b in blocks])
        parts = [b.triplets for b in blocks]
        A = sp.csc_matrix((-np.concatenate([p[2] for p in parts]),
                           (np.concatenate([p[0] + o for p, o in zip(parts, offsets[:-1], strict=True)]), np.concatenate([p[1] for p in parts]))),
                          shape=(int(offsets[-1]), self.n))
        bvec = np.concatenate([b.g for b in blocks])
        runs = _runs(blocks)
        cones = []
        for kind, dim, rows in runs:
            if kind is Cone.ZERO:
                cones.append(clarabel.ZeroConeT(rows))
            elif kind is Cone.NONNEG:
                cones.append(clarabel.NonnegativeConeT(rows))
            else:
                cones += [clarabel.SecondOrderConeT(dim)] * (rows // dim)
        P = self.P if self.P is not None else sp.csc_matrix((self.n, self.n))
        q = self.q
        keep = None
        if self.fixed:
            keep = np.ones(self.n, bool)
            keep[np.concatenate(self.fixed)] = False
            A, P, q = A[:, keep], P[keep][:, keep], q[keep]
        P = sp.triu(P, format="csc")
        P.sort_indices()
        t0 = time.perf_counter()
        deadline = t0 + float(time_limit_s)
        iterations = 0
        key = SolverReuse.key_of(P, A, runs) if reuse is not None else None
        for retry in (False, True):
            kept = reuse.get(key) if reuse is not None and key is not None and not retry else None
            if kept is not None and reuse is not None:
                solver = kept
                solver.update(P=P.data, q=q, A=A.data, b=bvec)
                reuse.reused += 1
            else:
                solver = clarabel.DefaultSolver(P, q, A, bvec, cones, _settings(time_limit_s - (time.perf_counter() - t0), max_iter, tol, retry))
                if reuse is not None and key is not None and not retry:
                    reuse.put(key, solver)
            if reuse is not None and not retry:  # a kept solver has the time limit of its first program: this one's, here
                solver.set_termination_callback(lambda _info: time.perf_counter() >= deadline)
            sol = solver.solve()
            iterations += int(sol.iterations)
            name = str(sol.status).split(".")[-1]
            name = "MaxTime" if name == "CallbackTerminated" else name
            if name not in RETRIED or time.perf_counter() - t0 >= time_limit_s:
                break
        elapsed = time.perf_counter() - t0
        if name in ("Solved", "AlmostSolved"):
            status = ConicStatus.SOLVED
        elif name in ("PrimalInfeasible", "AlmostPrimalInfeasible"):
            status = ConicStatus.INFEASIBLE
        else:
            status = ConicStatus.FAILED
        x = np.asarray(sol.x, float)
        if keep is not None:
            x = np.zeros(self.n)
            x[keep] = sol.x
        return ConicResult(status, x, float(sol.obj_val), iterations, elapsed, name)


def _settings(time_limit_s: float, max_iter: int, tol: float, retry: bool) -> Any:
    import clarabel

    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.max_threads = 1
    settings.time_limit = max(float(time_limit_s), 1e-3)
    settings.max_iter = max_iter
    settings.tol_feas = tol
    settings.tol_gap_abs = tol
    settings.tol_gap_rel = tol
    # without iterative refinement of the KKT solves an interior-point iteration takes about
    # 60 % of the time (door: 1.2 ms instead of 2.0 ms), the same iterations, objectives within
    # 3e-7 (bench/replan_bench.py); the retry refines, as it did before
    settings.iterative_refinement_enable = retry
    if retry:  # more regularization and shorter steps: what rescues the few ill-conditioned programs
        settings.static_regularization_constant = 1e-7
        settings.max_step_fraction = 0.95
    return settings


def _runs(blocks: list[ConeBlock]):
    """(kind, dim, rows) of consecutive blocks of the same cone kind and dimension."""
    out: list[list] = []
    for b in blocks:
        if out and out[-1][0] is b.kind and out[-1][1] == b.dim:
            out[-1][2] += b.rows
        else:
            out.append([b.kind, b.dim, b.rows])
    return [tuple(r) for r in out]
