"""The elbow rate of the convex transcription once the reference is a feasible plan.

At the *rate points* (free knots and points inside the segments, ``rate_maps``) the link
directions nearest their limit at the reference are restricted by the linearization
``conic_constraints.elbow_rate_linearized`` (exact at the reference), the others by the
spectral norm of ``dQ/ds - omega_r J Q`` (conservative, the reference's rotation rate taken
out). ``excess`` is the dense check of a final plan: those restrictions hold at the rate
points, not between them.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from planner.solvers import conic_constraints as K
from planner.solvers.conic import ConeBlock
from planner.solvers.spline import PhaseSplines


def rate_maps(points: Sequence[tuple[int, int, float]], x0: int, v0: int, segments: int, nvar: int) -> tuple[K.PointMap, K.PointMap]:
    """Positions and s-velocities at ``points`` (phase, knot column c, fraction f of the segment
    from c): ``X[c] + (f - f^2 / 2) V[c] / N + f^2 V[c+1] / (2 N)`` and ``(1 - f) V[c] + f V[c+1]``;
    ``x0``, ``v0`` the first columns of X and V in the decision vector (6 per knot)."""
    N = segments
    cols = np.array([c for _, c, _ in points])
    f = np.array([f for _, _, f in points], float)[:, None]
    j = np.arange(6)[None, :]
    xi, vi = x0 + j + 6 * cols[:, None], v0 + j + 6 * cols[:, None]
    ones = np.ones((len(cols), 6))
    pos = K.PointMap(np.stack([xi, vi, vi + 6], axis=2), np.stack([ones, (f - f**2 / 2) / N * ones, f**2 / (2 * N) * ones], axis=2), nvar)
    vel = K.PointMap(np.stack([vi, vi + 6], axis=2), np.stack([(1 - f) * ones, f * ones], axis=2), nvar)
    return pos, vel


def _stretch(chan: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(n, D, 2) ``Q u`` for channels (n, 6) and unit directions (D, 2)."""
    return np.stack([chan[:, 0:1] * u[:, 0] + chan[:, 1:2] * u[:, 1], chan[:, 2:3] * u[:, 0] + chan[:, 3:4] * u[:, 1]], axis=2)


def _rates(qa: np.ndarray, qb: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """|d theta / ds| per point and direction from ``Q u``, ``Q' u`` (rad per unit s)."""
    s = np.linalg.norm(qa, axis=-1)
    return np.abs(np.sum(qa * qb, axis=-1)) / np.maximum(s, 1e-12) / np.sqrt(np.maximum(rho**2 - s**2 / 4, 1e-12))


def linearized_blocks(pos: K.PointMap, vel: K.PointMap, dirs: Sequence[K.RateDirection], dir_margin: np.ndarray, n_linear: tuple[int, int],
                      z_ref: np.ndarray, phase: np.ndarray, T_ref: np.ndarray, duration_hi: np.ndarray, limit: float,
                      rate_cols: np.ndarray, exact_cols: np.ndarray, duration_cols: np.ndarray,
                      knots: np.ndarray, near: float, all_near: float) -> tuple[list[ConeBlock], int, int]:
    """The blocks at the rate points about the reference ``z_ref`` (a decision vector with its
    X and V) and how many of the spectral auxiliaries ``rate_cols`` and of the linearization's
    ``exact_cols`` (2 per point and direction, room for ``n_linear[1]`` directions) they use (the
    first ones). ``phase`` (n,) of each point, ``T_ref`` (P,) the reference durations (s), ``limit``
    rad/s. The cheapest restriction that the reference does not approach (uses less than
    ``near`` of) is taken, as before the reference was feasible: the fixed spectral bound of
    dQ/ds at the ``knots`` (indices of the rate points that are knots); else that of
    ``dQ/ds - omega_r J Q`` at every rate point (the reference's rotation rate taken out); else
    the linearization of the ``n_linear[0]`` directions nearest their limit, the others under that
    spectral bound while the reference uses less than ``all_near`` of it, else the ``n_linear[1]``
    nearest linearized (a spectral bound that is active stays conservative at the solution;
    ``all_near`` near 1, since linearizing more directions makes the program twice the size or
    more)."""
    n_exact, n_wide = n_linear
    chan_a, chan_b = (pos.matrix() @ z_ref).reshape(-1, 6), (vel.matrix() @ z_ref).reshape(-1, 6)
    margin_all = float(np.min(dir_margin))
    allowance = limit * margin_all * T_ref[phase]
    if (_spectral(chan_b[knots]) / allowance[knots]).max() < near:
        return K.spectral_rate("elbow_rate", vel.take(knots), rate_cols[: len(knots)], duration_cols[knots], limit * margin_all), len(knots), 0
    alpha = (chan_a[:, 0] + chan_a[:, 3]) + 1j * (chan_a[:, 2] - chan_a[:, 1])
    dalpha = (chan_b[:, 0] + chan_b[:, 3]) + 1j * (chan_b[:, 2] - chan_b[:, 1])
    omega = np.imag(dalpha * np.conj(alpha)) / np.maximum(np.abs(alpha) ** 2, 1e-12)  # rad per unit s
    M = K.rotation_removed(vel, pos, omega)
    removed = _spectral((M.matrix() @ z_ref).reshape(-1, 6))  # per rate point, per unit s
    if (removed / allowance).max() < near:
        return K.spectral_rate("elbow_rate", M, rate_cols, duration_cols, limit * margin_all), len(rate_cols), 0
    u = np.array([d.u for d in dirs])
    qa, qb = _stretch(chan_a, u), _stretch(chan_b, u)
    # the reference's physical elbow rates: the directions nearest the limit are linearized
    share = (_rates(qa, qb, np.array([d.rho for d in dirs])) / T_ref[phase][:, None]).max(axis=0)
    pick = np.sort(np.argsort(-share, kind="stable")[:n_exact])
    rest = np.setdiff1d(np.arange(len(dirs)), pick)
    rest_limit = limit * float(np.asarray(dir_margin)[rest].min()) if len(rest) else 0.0
    if len(rest) and n_wide > n_exact and (removed / (rest_limit * T_ref[phase])).max() >= all_near:
        pick = np.sort(np.argsort(-share, kind="stable")[:n_wide])
        rest = np.setdiff1d(np.arange(len(dirs)), pick)
        rest_limit = limit * float(np.asarray(dir_margin)[rest].min()) if len(rest) else 0.0
    used = 2 * len(chan_a) * len(pick)
    blocks = K.elbow_rate_linearized("elbow_rate", pos, vel, [dirs[k] for k in pick], qa[:, pick], qb[:, pick], exact_cols[:used],
                                     duration_cols, duration_hi[phase], limit)
    if len(rest) == 0:
        return blocks, 0, used
    return blocks + K.spectral_rate("elbow_rate", M, rate_cols, duration_cols, rest_limit), len(rate_cols), used


def _spectral(chan: np.ndarray) -> np.ndarray:
    """``|alpha| + |beta|`` (the spectral norm) of the 2x2 parts of channels (n, 6)."""
    return np.abs((chan[:, 0] + chan[:, 3]) + 1j * (chan[:, 2] - chan[:, 1])) + np.abs((chan[:, 0] - chan[:, 3]) + 1j * (chan[:, 1] + chan[:, 2]))


def excess(splines: PhaseSplines, dirs: Sequence[K.RateDirection], limit: float, per_segment: int = 16) -> float:
    """The largest elbow rate of ``splines`` over ``limit`` (rad/s), on ``per_segment`` points
    of every segment and its knots."""
    if not dirs:
        return 0.0
    N, P = splines.segments, splines.phases
    f = np.linspace(0.0, 1.0, per_segment + 1)[None, None, :]
    X, V = splines.X.reshape(6, P, N + 1), splines.V.reshape(6, P, N + 1)
    x0, v0, v1 = X[:, :, :-1, None], V[:, :, :-1, None], V[:, :, 1:, None]
    x = (x0 + v0 * (f - f**2 / 2) / N + v1 * f**2 / (2 * N)).reshape(6, -1).T  # (P N F, 6)
    v = ((1 - f) * v0 + f * v1).reshape(6, -1).T
    u = np.array([d.u for d in dirs])
    rate = _rates(_stretch(x, u), _stretch(v, u), np.array([d.rho for d in dirs]))  # (P N F, D)
    T = np.repeat(splines.T, N * (per_segment + 1))
    return float((rate / T[:, None]).max() / limit)
