"""Affine kinematics of the ATUGV, one definition for numpy arrays and CasADi expressions.

The six generalized coordinates are ``q = (lambda1, lambda2, sigma_r, sigma_d, d1, d2)``;
``Q = R(sigma_r) U``, ``U = R(sigma_d) diag(lambda1, lambda2) R(sigma_d)^T`` and cell ``i`` is at
``p_i = Q a_i + d`` (m). A 2x2 matrix is carried as its four entries ``(q11, q12, q21, q22)`` so
the same arithmetic works on floats, numpy arrays (broadcast over time) and CasADi symbols.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import numpy as np

COORD_NAMES = ("lambda1", "lambda2", "sigma_r", "sigma_d", "d1", "d2")


@dataclass(frozen=True)
class Backend:
    """Elementary functions of one array library."""

    cos: Callable[[Any], Any]
    sin: Callable[[Any], Any]
    sqrt: Callable[[Any], Any]


NUMPY = Backend(np.cos, np.sin, np.sqrt)


def casadi_backend() -> Backend:
    import casadi as ca

    return Backend(ca.cos, ca.sin, ca.sqrt)


class Mat2(NamedTuple):
    """A 2x2 matrix by entries; each entry may be a float, an array or a symbol."""

    m11: Any
    m12: Any
    m21: Any
    m22: Any

    def apply(self, x: Any, y: Any) -> tuple[Any, Any]:
        """The image of the vector (x, y)."""
        return self.m11 * x + self.m12 * y, self.m21 * x + self.m22 * y

    def det(self) -> Any:
        return self.m11 * self.m22 - self.m12 * self.m21


def channels_of(q: np.ndarray) -> np.ndarray:
    """(N, 6) channels (Q11, Q12, Q21, Q22, d1, d2) of (N, 6) coordinates (lambda1, lambda2,
    sigma_r rad, sigma_d rad, d1 m, d2 m)."""
    m = q_matrix(q[:, 0], q[:, 1], q[:, 2], q[:, 3])
    return np.column_stack([*m, q[:, 4], q[:, 5]])


def q_matrix(lam1: Any, lam2: Any, sigma_r: Any, sigma_d: Any, be: Backend = NUMPY) -> Mat2:
    """Q = R(sigma_r) R(sigma_d) diag(lam1, lam2) R(sigma_d)^T."""
    c, s = be.cos(sigma_d), be.sin(sigma_d)
    u11 = lam1 * c * c + lam2 * s * s
    u12 = (lam1 - lam2) * c * s
    u22 = lam1 * s * s + lam2 * c * c
    cr, sr = be.cos(sigma_r), be.sin(sigma_r)
    return Mat2(cr * u11 - sr * u12, cr * u12 - sr * u22, sr * u11 + cr * u12, sr * u12 + cr * u22)


def conformal_parts(m: Mat2) -> tuple[tuple[Any, Any], tuple[Any, Any]]:
    """z1 = (m11 + m22, m21 - m12), z2 = (m11 - m22, m12 + m21).

    |z1| = lambda1 + lambda2 and |z2| = |lambda1 - lambda2| for Q = R U with U positive definite:
    the singular values are (|z1| +- |z2|) / 2.
    """
    return (m.m11 + m.m22, m.m21 - m.m12), (m.m11 - m.m22, m.m12 + m.m21)


def singular_values(m: Mat2, be: Backend = NUMPY) -> tuple[Any, Any]:
    """(largest, smallest) singular value of a 2x2 matrix."""
    (a, b), (c, d) = conformal_parts(m)
    n1 = be.sqrt(a * a + b * b)
    n2 = be.sqrt(c * c + d * d)
    return (n1 + n2) / 2, (n1 - n2) / 2


def polar_coordinates(m11: Any, m12: Any, m21: Any, m22: Any) -> np.ndarray:
    """Inverse of ``q_matrix`` by polar decomposition (numpy, broadcast over arrays).

    Returns ``(..., 4)`` with (lambda1, lambda2, sigma_r, sigma_d): lambda1 >= lambda2 > 0,
    sigma_r in (-pi, pi], sigma_d in (-pi/2, pi/2]; sigma_d = 0 where lambda1 = lambda2.
    Requires det Q > 0.
    """
    m11, m12, m21, m22 = (np.asarray(x, dtype=float) for x in (m11, m12, m21, m22))
    sigma_r = np.arctan2(m21 - m12, m11 + m22)
    cr, sr = np.cos(sigma_r), np.sin(sigma_r)
    # U = R(sigma_r)^T Q, symmetric positive definite.
    u11 = cr * m11 + sr * m21
    u12 = cr * m12 + sr * m22
    u22 = -sr * m12 + cr * m22
    mean = (u11 + u22) / 2
    half = np.hypot((u11 - u22) / 2, u12)
    lam1, lam2 = mean + half, mean - half
    with np.errstate(invalid="ignore"):
        two_sd = np.arctan2(2 * u12, u11 - u22)
    sigma_d = np.where(half > 1e-12 * np.maximum(mean, 1e-300), two_sd / 2, 0.0)
    sigma_d = np.where(sigma_d <= -np.pi / 2, sigma_d + np.pi, sigma_d)
    return np.stack([lam1, lam2, sigma_r, sigma_d], axis=-1)


def coordinates_series(m: Mat2, d1: np.ndarray, d2: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """(T, 6) coordinates of a sampled motion, continuous in time.

    sigma_r is unwrapped; lambda1/lambda2 are kept in the branch that follows from the previous
    sample (swapping them turns sigma_d by pi/2), and sigma_d is held where lambda1 = lambda2.
    ``start``, when given, fixes the branch at t = 0 (e.g. the requested start coordinates).
    """
    pc = polar_coordinates(*m)
    lam1, lam2, sr, sd = (pc[:, k].copy() for k in range(4))
    sr = np.unwrap(sr)
    if start is not None:
        sr += 2 * np.pi * np.round((start[2] - sr[0]) / (2 * np.pi))
    prev_sd = start[3] if start is not None else sd[0]
    prev_swapped = bool(start is not None and start[0] < start[1])
    sd, swapped = _follow_branches(lam1, lam2, sd, float(prev_sd), prev_swapped)
    lam1, lam2 = np.where(swapped, lam2, lam1), np.where(swapped, lam1, lam2)
    return np.stack([lam1, lam2, sr, sd, np.asarray(d1, float), np.asarray(d2, float)], axis=-1)


def _follow_branches(lam1: np.ndarray, lam2: np.ndarray, sd: np.ndarray, prev_sd: float,
                     prev_swapped: bool) -> tuple[np.ndarray, np.ndarray]:
    """(sigma_d, swapped) per sample: each sample's sigma_d moved by whole quarter turns to the
    value closest to the previous one (an odd number of quarter turns swaps lambda1 and
    lambda2); where lambda1 = lambda2 the previous value and branch are held. Vectorized: the
    quarter turns are a cumulative sum of rounded steps, the values computed as
    ``base + pi * round((prev - base) / pi)`` with base = sigma_d or sigma_d + pi/2."""
    n = len(sd)
    keep = np.abs(lam1 - lam2) > 1e-9
    ks = np.flatnonzero(keep)
    out_sd = np.empty(n)
    out_sw = np.empty(n, dtype=bool)
    if len(ks):
        s = sd[ks]
        half = np.pi / 2
        turns = np.empty(len(ks))
        turns[0] = np.round((prev_sd - s[0]) / half)
        turns[1:] = np.round((s[:-1] - s[1:]) / half)
        quarters = np.cumsum(turns)  # whole numbers, exact in float
        odd = np.mod(quarters, 2) == 1
        m = (quarters - odd) / 2
        out_sd[ks] = np.where(odd, (s + np.pi / 2) + np.pi * m, s + np.pi * m)
        out_sw[ks] = odd
    # degenerate samples: the last chosen value and branch before them (or the start's)
    last = np.maximum.accumulate(np.where(keep, np.arange(n), -1))
    held = ~keep
    out_sd[held] = np.where(last[held] >= 0, out_sd[np.maximum(last[held], 0)], prev_sd)
    out_sw[held] = np.where(last[held] >= 0, out_sw[np.maximum(last[held], 0)], prev_swapped)
    return out_sd, out_sw


def cell_positions(m: Mat2, d1: Any, d2: Any, reference: np.ndarray) -> np.ndarray:
    """(T, N, 2) positions p_i = Q a_i + d for (T,) entries and (N, 2) reference positions."""
    ax, ay = reference[:, 0], reference[:, 1]
    m11, m12, m21, m22 = (np.asarray(x, float)[..., None] for x in m)
    x = m11 * ax + m12 * ay + np.asarray(d1, float)[..., None]
    y = m21 * ax + m22 * ay + np.asarray(d2, float)[..., None]
    return np.stack([x, y], axis=-1)


def elbow_angles(distance: Any, reach: Any) -> Any:
    """theta = 2 asin(d / (2 (L + r))) (rad), clipped at pi for d beyond full stretch."""
    return 2.0 * np.arcsin(np.clip(np.asarray(distance) / (2.0 * np.asarray(reach)), -1.0, 1.0))


def elbow_rates(distance: Any, distance_rate: Any, reach: Any) -> Any:
    """theta' = d' / ((L + r) cos(theta / 2)) (rad/s)."""
    ratio = np.clip(np.asarray(distance) / (2.0 * np.asarray(reach)), -1.0, 1.0)
    cos_half = np.sqrt(np.maximum(1.0 - ratio**2, 1e-300))
    return np.asarray(distance_rate) / (np.asarray(reach) * cos_half)
