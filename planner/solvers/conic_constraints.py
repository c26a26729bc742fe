"""Constraint factories of the convex (SOCP) transcription.

Each factory checks its inputs and returns a ``ConeBlock`` (``F z + g`` in a cone) over the
decision vector, from a *point map*: a sparse matrix that gives the six channels
``(Q11, Q12, Q21, Q22, d1, d2)`` (or their s-derivatives) at ``n`` points of the trajectory,
rows ``6 q + j``. Where they apply is the caller's choice of points (Bernstein control points
for positions and strains, knots for velocities, segments for accelerations); each docstring
says why the points suffice. Complex form of ``Q``: ``Q z = alpha z + beta conj(z)`` with
``alpha = ((Q11 + Q22) + i (Q21 - Q12)) / 2``, ``beta = ((Q11 - Q22) + i (Q12 + Q21)) / 2``;
the singular values are ``|alpha| +- |beta|``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import scipy.sparse as sp

from planner.errors import BadInput
from planner.solvers.conic import Cone, ConeBlock

# channel coefficients of alpha and beta (real, imaginary)
ALPHA = np.array([[0.5, 0.0, 0.0, 0.5, 0.0, 0.0], [0.0, -0.5, 0.5, 0.0, 0.0, 0.0]])
BETA = np.array([[0.5, 0.0, 0.0, -0.5, 0.0, 0.0], [0.0, 0.5, 0.5, 0.0, 0.0, 0.0]])


def _positive(value: float, name: str) -> float:
    if not (math.isfinite(value) and value > 0):
        raise BadInput(f"{name}: must be a positive finite number, got {value!r}")
    return float(value)


def cell_rows(refs: np.ndarray) -> np.ndarray:
    """(K, 2, 6) channel coefficients of the positions ``Q a + d`` of reference points ``refs``."""
    refs = np.asarray(refs, float)
    if refs.ndim != 2 or refs.shape[1] != 2 or not np.isfinite(refs).all():
        raise BadInput(f"reference points: expected (K, 2) finite values, got shape {refs.shape}")
    out = np.zeros((len(refs), 2, 6))
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 4] = refs[:, 0], refs[:, 1], 1.0
    out[:, 1, 2], out[:, 1, 3], out[:, 1, 5] = refs[:, 0], refs[:, 1], 1.0
    return out


def direction_rows(u: np.ndarray) -> np.ndarray:
    """(D, 2, 6) channel coefficients of ``Q u`` for unit directions ``u`` (no translation)."""
    c = cell_rows(u)
    c[:, :, 4:] = 0.0
    return c


@dataclass(frozen=True, eq=False)
class PointMap:
    """The six channels at ``n`` points of the trajectory as linear maps of the decision
    vector: channel j of point q is ``sum_k vals[q, j, k] z[cols[q, j, k]]``."""

    cols: np.ndarray  # (n, 6, K) variable indices
    vals: np.ndarray  # (n, 6, K) weights
    nvar: int

    @property
    def n(self) -> int:
        return self.cols.shape[0]

    def take(self, index: np.ndarray) -> "PointMap":
        return PointMap(self.cols[index], self.vals[index], self.nvar)

    def rows(self, coeffs: np.ndarray) -> sp.csr_matrix:
        """Rows ``coeffs[q] @ channels(q)`` for every point: (n, r, 6) coefficients (or (r, 6)
        for all points alike) -> a sparse (n r, nvar) matrix, rows ordered (point, row)."""
        n = self.n
        coeffs = np.asarray(coeffs, float)
        if coeffs.ndim == 2:
            coeffs = np.broadcast_to(coeffs, (n,) + coeffs.shape)
        r = coeffs.shape[1]
        vals = coeffs[:, :, :, None] * self.vals[:, None, :, :]  # (n, r, 6, terms per channel)
        rows = np.broadcast_to((np.arange(n)[:, None] * r + np.arange(r)[None, :])[:, :, None, None], vals.shape)
        cols = np.broadcast_to(self.cols[:, None, :, :], vals.shape)
        keep = vals != 0
        return sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(n * r, self.nvar))

    def matrix(self) -> sp.csr_matrix:
        """The (6 n, nvar) map itself."""
        return self.rows(np.eye(6))


def per_point(coeffs: np.ndarray, point_map: PointMap) -> sp.csr_matrix:
    """``point_map.rows(coeffs)``."""
    return point_map.rows(coeffs)


def column(nvar: int, rows: int, entries: Sequence[tuple[Any, Any, Any]]) -> sp.csr_matrix:
    """A sparse (rows, nvar) matrix from (row indices, variable indices, values) triplets."""
    if not entries:
        return sp.csr_matrix((rows, nvar))
    r = np.concatenate([np.broadcast_to(e[0], np.broadcast(*e).shape).ravel() for e in entries])
    c = np.concatenate([np.broadcast_to(e[1], np.broadcast(*e).shape).ravel() for e in entries])
    v = np.concatenate([np.broadcast_to(np.asarray(e[2], float), np.broadcast(*e).shape).ravel() for e in entries])
    return sp.csr_matrix((v, (r, c)), shape=(rows, nvar))


def halfplanes_inside(name: str, point_map: PointMap, refs: np.ndarray, normals: np.ndarray, offsets: np.ndarray,
                      inset: float, slack: int | None = None) -> ConeBlock:
    """``n_e . (Q a_i + d) <= b_e - inset (+ slack)`` for every point, reference point a_i and
    edge e. Applied to Bernstein control points and the boundary cells, it holds on the whole
    segment for every cell (positions are affine in the channels and in a_i)."""
    normals, offsets = np.asarray(normals, float), np.asarray(offsets, float)
    if normals.ndim != 2 or normals.shape[1] != 2 or len(normals) != len(offsets) or len(normals) < 3:
        raise BadInput(f"{name}: expected (E >= 3, 2) normals and (E,) offsets, got {normals.shape} and {offsets.shape}")
    if not (math.isfinite(inset) and inset >= 0):
        raise BadInput(f"{name}: inset must be >= 0 m, got {inset}")
    cells = cell_rows(refs)  # (K, 2, 6)
    coeff = -np.einsum("ed,kdj->kej", normals, cells).reshape(-1, 6)  # rows (cell, edge)
    F = per_point(coeff, point_map)
    n = point_map.n
    g = np.tile(np.tile(offsets - inset, len(cells)), n)
    if slack is not None:
        F = F + column(F.shape[1], F.shape[0], [(np.arange(F.shape[0]), np.array(slack), 1.0)])
    return ConeBlock(name, Cone.NONNEG, F.tocsr(), g)


def norm_bounded_by_duration(name: str, rate_map: PointMap | None, rows6: np.ndarray, duration_cols: np.ndarray,
                             limit: float, tangent_at: np.ndarray | None = None, base: sp.csr_matrix | None = None) -> ConeBlock:
    """``|C_i x'(point)| <= limit T`` (first order: a speed) or, with ``tangent_at`` = T_r,
    ``|C_i x''(point)| <= limit (2 T_r T - T_r^2)`` (a conservative restriction of
    ``limit T^2``: the tangent of T^2 at T_r lies below it; exact at T = T_r).

    ``rows6`` is (K, 2, 6): one cone per point and K-row group (e.g. the boundary cells; their
    bound bounds every cell by convexity); ``duration_cols`` gives each point's T variable.
    ``base`` (optional) is the block without its duration column, precomputed."""
    limit = _positive(limit, name)
    K = rows6.shape[0]
    if base is None:  # ``base`` is this function's F without the duration column, when known
        if rate_map is None:
            raise BadInput(f"{name}: give a rate map or the precomputed block")
        coeff = np.zeros((K, 3, 6))
        coeff[:, 1:, :] = rows6
        base = per_point(coeff.reshape(-1, 6), rate_map)
    F = base
    n = F.shape[0] // (3 * K)
    cone_rows = (np.arange(n)[:, None] * K + np.arange(K)[None, :]) * 3  # axis row of each cone
    Tcol = np.repeat(np.asarray(duration_cols, int), K)
    g = np.zeros(F.shape[0])
    if tangent_at is None:
        scale = np.full(n * K, limit)
    else:
        Tr = np.repeat(np.asarray(tangent_at, float), K)
        scale = 2.0 * limit * Tr
        g[cone_rows.ravel()] = -limit * Tr**2
    F = F + column(F.shape[1], F.shape[0], [(cone_rows.ravel(), Tcol, scale)])
    return ConeBlock(name, Cone.SOC, F.tocsr(), g, 3)


def _alpha_plus_beta(name: str, point_map: PointMap, aux_cols: np.ndarray, bound: float,
                     duration_cols: np.ndarray | None = None) -> list[ConeBlock]:
    """``|alpha| + |beta| <= bound`` (times T when ``duration_cols`` are given) per point, with
    one auxiliary t per point: ``|alpha| <= t`` and ``|beta| <= bound (T) - t``."""
    n = point_map.n
    aux_cols = np.asarray(aux_cols, int)
    if len(aux_cols) != n:
        raise BadInput(f"{name}: need one auxiliary variable per point ({n}), got {len(aux_cols)}")
    axis = np.arange(n) * 3
    coeff = np.zeros((3, 6))
    coeff[1:] = ALPHA
    Fa = per_point(coeff, point_map) + column(point_map.nvar, 3 * n, [(axis, aux_cols, 1.0)])
    coeff[1:] = BETA
    rhs = [(axis, aux_cols, -1.0)]
    gb = np.zeros(3 * n)
    if duration_cols is None:
        gb[axis] = bound
    else:
        rhs.append((axis, np.asarray(duration_cols, int), bound))
    Fb = per_point(coeff, point_map) + column(point_map.nvar, 3 * n, rhs)
    return [ConeBlock(name, Cone.SOC, Fa.tocsr(), np.zeros(3 * n), 3), ConeBlock(name, Cone.SOC, Fb.tocsr(), gb, 3)]


def strain_max(name: str, point_map: PointMap, aux_cols: np.ndarray, lambda_max: float) -> list[ConeBlock]:
    """``|alpha| + |beta| <= lambda_max`` (largest strain), exact. Convex, so control points
    suffice."""
    return _alpha_plus_beta(name, point_map, aux_cols, _positive(lambda_max, name))


def strain_min_restricted(name: str, point_map: PointMap, theta: np.ndarray, lambda_min: float,
                          slack: int | None = None) -> ConeBlock:
    """``Re(alpha e^{-i theta}) - |beta| >= lambda_min`` (a convex restriction of the smaller
    strain ``|alpha| - |beta| >= lambda_min``: ``Re(alpha e^{-i theta}) <= |alpha|``, equal when
    ``theta = arg alpha``). ``theta`` (rad) per point; convex, so the control points of a
    segment, all with the segment's theta, bound the whole segment."""
    lam = _positive(lambda_min, name)
    n = point_map.n
    theta = np.broadcast_to(np.asarray(theta, float), (n,))
    coeff = np.zeros((n, 3, 6))
    coeff[:, 0, :] = np.cos(theta)[:, None] * ALPHA[0] + np.sin(theta)[:, None] * ALPHA[1]
    coeff[:, 1:, :] = BETA
    F = per_point(coeff, point_map)
    axis = np.arange(n) * 3
    if slack is not None:
        F = F + column(F.shape[1], F.shape[0], [(axis, np.array(slack), 1.0)])
    g = np.zeros(3 * n)
    g[axis] = -lam
    return ConeBlock(name, Cone.SOC, F.tocsr(), g, 3)


def stretch_min_restricted(name: str, point_map: PointMap, u: np.ndarray, eta: np.ndarray, stretch_min: np.ndarray,
                           slack: int | None = None) -> ConeBlock:
    """``e(eta) . (Q u) >= s_min`` for link directions ``u`` (D, 2): a convex (linear)
    restriction of ``|Q u| >= s_min`` (elbow minimum), exact when e is the direction of Q u.
    ``eta`` is (n, D) rad; rows (point, direction)."""
    n = point_map.n
    rows = direction_rows(u)  # (D, 2, 6)
    eta = np.broadcast_to(np.asarray(eta, float), (n, len(rows)))
    coeff = np.cos(eta)[:, :, None] * rows[None, :, 0, :] + np.sin(eta)[:, :, None] * rows[None, :, 1, :]
    F = per_point(coeff, point_map)
    g = -np.tile(np.asarray(stretch_min, float), n)
    if slack is not None:
        F = F + column(F.shape[1], F.shape[0], [(np.arange(F.shape[0]), np.array(slack), 1.0)])
    return ConeBlock(name, Cone.NONNEG, F.tocsr(), g)


def stretch_max(name: str, point_map: PointMap, u: np.ndarray, limit: np.ndarray) -> ConeBlock:
    """``|Q u| <= s_max`` per link direction (elbow maximum); convex: control points suffice."""
    n = point_map.n
    rows = direction_rows(u)
    coeff = np.zeros((len(rows), 3, 6))
    coeff[:, 1:, :] = rows
    F = per_point(coeff.reshape(-1, 6), point_map)
    g = np.zeros(F.shape[0])
    g[np.arange(n * len(rows)) * 3] = np.tile(np.asarray(limit, float), n)
    return ConeBlock(name, Cone.SOC, F.tocsr(), g, 3)


def spectral_rate(name: str, rate_map: PointMap, aux_cols: np.ndarray, duration_cols: np.ndarray, limit: float) -> list[ConeBlock]:
    """``|alpha'| + |beta'| <= limit T`` at knots: the spectral norm of ``dQ/ds`` bounds
    ``|Q' u|`` for every unit direction u; with limit = w min(rho cos(theta_hi / 2)) it bounds
    every elbow rate (``|theta'| <= |Q' u| |a_i - a_j| / ((L + r) cos(theta / 2))``).
    Linear per segment in s, so knots suffice."""
    return _alpha_plus_beta(name, rate_map, aux_cols, _positive(limit, name), duration_cols)
