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

from planner.errors import BadInput
from planner.solvers.conic import Cone, ConeBlock
from planner.solvers.sparse_rows import SparseRows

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

    def rows(self, coeffs: np.ndarray) -> SparseRows:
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
        return SparseRows.of(vals[keep], rows[keep], cols[keep], (n * r, self.nvar))

    def matrix(self) -> SparseRows:
        """The (6 n, nvar) map itself."""
        return self.rows(np.eye(6))


def per_point(coeffs: np.ndarray, point_map: PointMap) -> SparseRows:
    """``point_map.rows(coeffs)``."""
    return point_map.rows(coeffs)


def column(nvar: int, rows: int, entries: Sequence[tuple[Any, Any, Any]]) -> SparseRows:
    """A sparse (rows, nvar) matrix from (row indices, variable indices, values) triplets."""
    if not entries:
        return SparseRows.empty(rows, nvar)
    r = np.concatenate([np.broadcast_to(e[0], np.broadcast(*e).shape).ravel() for e in entries])
    c = np.concatenate([np.broadcast_to(e[1], np.broadcast(*e).shape).ravel() for e in entries])
    v = np.concatenate([np.broadcast_to(np.asarray(e[2], float), np.broadcast(*e).shape).ravel() for e in entries])
    return SparseRows.of(v, r, c, (rows, nvar))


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
    return ConeBlock(name, Cone.NONNEG, F, g)


def norm_bounded_by_duration(name: str, rate_map: PointMap | None, rows6: np.ndarray, duration_cols: np.ndarray,
                             limit: float, tangent_at: np.ndarray | None = None, base: SparseRows | None = None) -> ConeBlock:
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
    return ConeBlock(name, Cone.SOC, F, g, 3)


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
    return [ConeBlock(name, Cone.SOC, Fa, np.zeros(3 * n), 3), ConeBlock(name, Cone.SOC, Fb, gb, 3)]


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
    return ConeBlock(name, Cone.SOC, F, g, 3)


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
    return ConeBlock(name, Cone.NONNEG, F, g)


def stretch_max(name: str, point_map: PointMap, u: np.ndarray, limit: np.ndarray) -> ConeBlock:
    """``|Q u| <= s_max`` per link direction (elbow maximum); convex: control points suffice."""
    n = point_map.n
    rows = direction_rows(u)
    coeff = np.zeros((len(rows), 3, 6))
    coeff[:, 1:, :] = rows
    F = per_point(coeff.reshape(-1, 6), point_map)
    g = np.zeros(F.shape[0])
    g[np.arange(n * len(rows)) * 3] = np.tile(np.asarray(limit, float), n)
    return ConeBlock(name, Cone.SOC, F, g, 3)


def spectral_rate(name: str, rate_map: PointMap, aux_cols: np.ndarray, duration_cols: np.ndarray, limit: float) -> list[ConeBlock]:
    """``|alpha'| + |beta'| <= limit T`` at knots: the spectral norm of ``dQ/ds`` bounds
    ``|Q' u|`` for every unit direction u; with limit = w min(rho cos(theta_hi / 2)) it bounds
    every elbow rate (``|theta'| <= |Q' u| |a_i - a_j| / ((L + r) cos(theta / 2))``).
    Linear per segment in s, so knots suffice."""
    return _alpha_plus_beta(name, rate_map, aux_cols, _positive(limit, name), duration_cols)


def rotation_removed(vel_map: PointMap, pos_map: PointMap, omega: np.ndarray) -> PointMap:
    """The channels of ``dQ/ds - omega J Q`` (``J`` the quarter turn, ``omega`` (n,) rad per
    unit s) at the points of both maps. A rotation changes no link length, so
    ``d|Q u|/ds = e . (dQ/ds - omega J Q) u`` for every ``omega`` (``e`` the unit of ``Q u``):
    its spectral norm bounds every stretch rate, and with the reference's rotation rate taken
    out it no longer counts the rotation itself."""
    omega = np.asarray(omega, float)
    if omega.shape != (vel_map.n,) or pos_map.n != vel_map.n:
        raise BadInput(f"rotation rates: expected ({vel_map.n},) for maps of {vel_map.n} and {pos_map.n} points, got {omega.shape}")
    perm = np.array([2, 3, 0, 1, 4, 5])  # (J Q)_11 = -Q21, _12 = -Q22, _21 = Q11, _22 = Q12
    sign = np.array([1.0, 1.0, -1.0, -1.0, 0.0, 0.0])  # of -omega (J Q); no d channels
    cols = np.concatenate([vel_map.cols, pos_map.cols[:, perm, :]], axis=2)
    vals = np.concatenate([vel_map.vals, pos_map.vals[:, perm, :] * (sign[None, :, None] * omega[:, None, None])], axis=2)
    return PointMap(cols, vals, vel_map.nvar)


@dataclass(frozen=True)
class RateDirection:
    """One link direction of the elbow rate: unit ``u``, ``rho`` = min (L + r) / |a_i - a_j| over
    its links and ``s_cap`` (the largest stretch |Q u| any admissible shape has)."""

    u: tuple[float, float]
    rho: float
    s_cap: float


def elbow_rate_linearized(name: str, pos_map: PointMap, vel_map: PointMap, dirs: Sequence[RateDirection],
                          ref_a: np.ndarray, ref_b: np.ndarray, aux_cols: np.ndarray, duration_cols: np.ndarray,
                          duration_hi: np.ndarray, limit: float) -> list[ConeBlock]:
    """The elbow rate ``|theta'| <= limit`` at the given points, restricted about a reference.

    With ``a = Q u``, ``b = dQ/ds u`` (rows of ``pos_map`` and ``vel_map``) the elbow angle
    ``theta = 2 asin(|a| / (2 rho))`` moves at ``theta' = (e_a . b) / (T h(|a|))`` with
    ``h(s) = sqrt(rho^2 - s^2 / 4)`` and ``e_a = a / |a|``. About the reference ``(a_r, b_r)``
    (``ref_a``, ``ref_b`` (n, D, 2); ``s_r = |a_r|``, ``e = a_r / s_r``), for every ``a``, ``b``:

    - ``|e_a - e| <= 2 |a - a_r| / s_r`` and ``|b| <= |b_r| + |b - b_r|``, so
      ``|e_a . b| <= |e . b| + (2 / s_r) (|b_r| y + (k y^2 + |b - b_r|^2 / k) / 2)``, ``y >= |a - a_r|``;
    - ``h`` is concave and decreasing up to ``s_cap``, so ``h(|a|) >= h(s_r) - m y`` with ``m``
      the chord slope from ``s_r`` to ``s_cap``; and ``T <= duration_hi`` in the program.

    So ``|e . b| + c y + q <= limit h(s_r) T`` with ``q >= |(c1 (a - a_r), c2 (b - b_r))|^2``
    (``c = 2 |b_r| / s_r + limit T_hi m``) is a convex inner restriction (a linear pair, a
    cone for ``y`` and a rotated cone for ``q``) that is exact at ``a = a_r``, ``b = b_r``: a
    converged plan touches the true bound. ``aux_cols`` (2 n D): ``y`` then ``q`` per (point,
    direction). Sound at the points only: the caller picks them dense (knots and mid-segments)."""
    limit = _positive(limit, name)
    n, D = pos_map.n, len(dirs)
    if ref_a.shape != (n, D, 2) or ref_b.shape != (n, D, 2):
        raise BadInput(f"{name}: references must be ({n}, {D}, 2), got {ref_a.shape} and {ref_b.shape}")
    aux_cols = np.asarray(aux_cols, int)
    if len(aux_cols) != 2 * n * D:
        raise BadInput(f"{name}: need 2 auxiliary variables per point and direction ({2 * n * D}), got {len(aux_cols)}")
    rows = direction_rows(np.array([d.u for d in dirs]))  # (D, 2, 6)
    A = pos_map.rows(rows.reshape(-1, 6))  # (n D 2, nvar), rows (point, direction, component)
    B = vel_map.rows(rows.reshape(-1, 6))
    nv = pos_map.nvar
    rho = np.array([d.rho for d in dirs])[None, :]
    cap = np.array([d.s_cap for d in dirs])[None, :]
    s_r = np.maximum(np.linalg.norm(ref_a, axis=2), 1e-3)  # (n, D)
    e = ref_a / s_r[:, :, None]
    h2 = lambda s: np.maximum(rho**2 - s**2 / 4, 1e-12)  # noqa: E731
    h_r, h_cap = np.sqrt(h2(s_r)), np.sqrt(h2(np.minimum(cap, 2 * rho)))
    tangent = s_r / (4 * h_r)
    gap = cap - s_r
    chord = np.where(gap > 1e-6, (h_r - h_cap) / np.where(gap > 1e-6, gap, 1.0), tangent)
    m = np.maximum(chord, tangent)
    nb = np.linalg.norm(ref_b, axis=2)
    k = np.maximum(nb / s_r, 1e-2)
    Thi = np.broadcast_to(np.asarray(duration_hi, float)[:, None], (n, D))
    c_lin = 2 * nb / s_r + limit * Thi * m
    c1, c2 = np.sqrt(k / s_r), np.sqrt(1.0 / (k * s_r))
    y = aux_cols[: n * D]
    q = aux_cols[n * D:]
    pd = np.arange(n * D)
    # y >= |a - a_r|: cones [y; a - a_r]
    Fy = SparseRows.stack([column(nv, n * D, [(pd, y, 1.0)]), A])
    order = np.concatenate([pd[:, None], n * D + 2 * pd[:, None] + np.arange(2)[None, :]], axis=1).ravel()
    Fy = Fy.take(order)
    gy = np.concatenate([np.zeros((n * D, 1)), -ref_a.reshape(-1, 2)], axis=1).ravel()
    # q >= |(c1 da, c2 db)|^2: [q + 1; 2 c1 da; 2 c2 db; q - 1]
    C1, C2 = np.repeat(c1.ravel(), 2), np.repeat(c2.ravel(), 2)
    Fa = A.scaled(2 * C1)
    Fb = B.scaled(2 * C2)
    Fq = SparseRows.stack([column(nv, n * D, [(pd, q, 1.0)]), Fa, Fb, column(nv, n * D, [(pd, q, 1.0)])])
    idx = np.empty((n * D, 6), int)
    idx[:, 0] = pd
    idx[:, 1:3] = n * D + 2 * pd[:, None] + np.arange(2)[None, :]
    idx[:, 3:5] = 3 * n * D + 2 * pd[:, None] + np.arange(2)[None, :]
    idx[:, 5] = 5 * n * D + pd
    Fq = Fq.take(idx.ravel())
    gq = np.concatenate([np.ones((n * D, 1)), -2 * C1.reshape(-1, 2) * ref_a.reshape(-1, 2),
                         -2 * C2.reshape(-1, 2) * ref_b.reshape(-1, 2), -np.ones((n * D, 1))], axis=1).ravel()
    # +-(e . b) + c y + q <= limit h_r T
    eb = B.scaled(e.reshape(-1)).grouped(np.arange(2 * n * D) // 2, n * D)  # (n D, nvar): e . b, rows (point, direction)
    Tcols = np.repeat(np.asarray(duration_cols, int), D)
    lin = column(nv, n * D, [(pd, Tcols, (limit * h_r).ravel()), (pd, y, -c_lin.ravel()), (pd, q, -1.0)])
    Fl = SparseRows.stack([lin - eb, lin + eb])
    return [ConeBlock(name, Cone.NONNEG, Fl, np.zeros(2 * n * D)),
            ConeBlock("rate_aux", Cone.SOC, Fy, gy, 3),
            ConeBlock("rate_aux", Cone.SOC, Fq, gq, 6)]
