"""The verifier's own affine geometry (numpy, vectorized over samples).

Written independently of ``planner.model.kinematics``: Q from the six coordinates, singular values
of 2x2 matrices, polar decomposition, a least-squares fit of (Q, d) to cell positions, and
the interpolation of samples at midpoints. Matrices are (..., 2, 2) arrays.
"""

from __future__ import annotations

import numpy as np


def rotation(angle: np.ndarray | float) -> np.ndarray:
    """(..., 2, 2) rotation matrices by ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def q_from_coordinates(lam1, lam2, sigma_r, sigma_d) -> np.ndarray:
    """Q = R(sigma_r) R(sigma_d) diag(lam1, lam2) R(sigma_d)^T, shape (..., 2, 2)."""
    rd = rotation(sigma_d)
    lam = np.stack([np.asarray(lam1, float), np.asarray(lam2, float)], -1)  # (..., 2)
    u = (rd * lam[..., None, :]) @ np.swapaxes(rd, -1, -2)
    return rotation(sigma_r) @ u


def apply(q: np.ndarray, d: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Positions Q a_i + d: (T, 2, 2), (T, 2), (N, 2) -> (T, N, 2)."""
    ax, ay = reference[:, 0], reference[:, 1]
    x = q[:, 0, 0, None] * ax + q[:, 0, 1, None] * ay + d[:, 0, None]
    y = q[:, 1, 0, None] * ax + q[:, 1, 1, None] * ay + d[:, 1, None]
    return np.stack([x, y], axis=-1)


def singular_values(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(largest, smallest, det) of (..., 2, 2) matrices; closed form for 2x2."""
    a, b, c, d = m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1]
    n1 = np.hypot(a + d, c - b)  # = s1 + s2
    n2 = np.hypot(a - d, b + c)  # = s1 - s2
    return (n1 + n2) / 2, np.abs(n1 - n2) / 2, a * d - b * c


def polar(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Q = R U with R a rotation and U symmetric (positive definite when det Q > 0)."""
    angle = np.arctan2(m[..., 1, 0] - m[..., 0, 1], m[..., 0, 0] + m[..., 1, 1])
    r = rotation(angle)
    return r, np.swapaxes(r, -1, -2) @ m


def fit_affine(points: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares (Q, d) with points_i ~ Q a_i + d, for (N, 2) points."""
    a_mean = reference.mean(0)
    p_mean = points.mean(0)
    a0, p0 = reference - a_mean, points - p_mean
    qt, *_ = np.linalg.lstsq(a0, p0, rcond=None)  # a0 @ Q^T = p0
    q = qt.T
    return q, p_mean - q @ a_mean


def _lagrange(x: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """(K, n) Lagrange weights at (K,) points for (K, n) nodes."""
    n = nodes.shape[1]
    w = np.ones_like(nodes)
    for j in range(n):  # over the 3 or 4 nodes of the stencil, not over samples
        for m in range(n):
            if m != j:
                w[:, j] *= (x - nodes[:, m]) / (nodes[:, j] - nodes[:, m])
    return w


def midpoint_weights(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stencils (K, 4) of sample indices and weights giving the values at the K = T - 1
    interval midpoints: the cubic through the four samples around each interval (Lagrange,
    any spacing); the quadratic through three samples at the two end intervals; the chord for
    T = 2. Built from positions only (the plan's velocities are not used)."""
    n = len(t)
    k = n - 1
    x = (t[:-1] + t[1:]) / 2
    idx = np.zeros((k, 4), dtype=int)
    w = np.zeros((k, 4))
    if n == 2:
        idx[0, :2] = (0, 1)
        w[0, :2] = 0.5
        return idx, w
    if n == 3:
        idx[:, :3] = (0, 1, 2)
        w[:, :3] = _lagrange(x, np.broadcast_to(t[:3], (k, 3)).copy())
        return idx, w
    inner = np.arange(1, k - 1)
    idx[inner] = inner[:, None] + np.arange(-1, 3)
    idx[0] = (0, 1, 2, 0)
    idx[k - 1] = (n - 3, n - 2, n - 1, n - 1)
    steps = np.diff(t)
    if np.ptp(steps) <= 1e-12 * steps.mean():  # uniform: the classic (-1, 9, 9, -1) / 16
        w[inner] = np.array([-1.0, 9.0, 9.0, -1.0]) / 16
    else:
        w[inner] = _lagrange(x[inner], t[idx[inner]])
    w[0, :3] = _lagrange(x[:1], t[idx[:1, :3]])[0]
    w[k - 1, :3] = _lagrange(x[-1:], t[idx[-1:, :3]])[0]
    return idx, w


def with_midpoints(values: np.ndarray, t: np.ndarray, stencil=None) -> tuple[np.ndarray, np.ndarray]:
    """Samples (T, ...) interleaved with interpolated midpoints: (2T - 1, ...) and times.
    ``stencil`` is ``midpoint_weights(t)`` when already computed."""
    idx, w = stencil if stencil is not None else midpoint_weights(t)
    extra = (1,) * (values.ndim - 1)
    mids = sum(w[:, s].reshape(-1, *extra) * values[idx[:, s]] for s in range(4))
    out = np.empty((2 * len(t) - 1,) + values.shape[1:])
    out[0::2] = values
    out[1::2] = mids
    times = np.empty(2 * len(t) - 1)
    times[0::2] = t
    times[1::2] = (t[:-1] + t[1:]) / 2
    return out, times


def interleave_midpoints(values: np.ndarray, stencil: tuple[np.ndarray, np.ndarray], rows_per_block: int = 0) -> np.ndarray:
    """Rows (K, T) of samples -> (K, 2T - 1): each row's samples interleaved with its interval
    midpoints, the same numbers as ``with_midpoints`` of the transposed values (the same
    products summed in the same order). The interior's four-sample stencils are computed on
    slices, a few rows at a time (temporaries that stay in cache)."""
    idx, w = stencil
    k, n = values.shape
    out = np.empty((k, 2 * n - 1))
    inner = np.arange(1, n - 2)
    banded = n >= 4 and bool((idx[inner] == inner[:, None] + np.arange(-1, 3)).all())
    ends = (np.array([0, n - 2]) if banded else np.arange(n - 1))
    if banded:
        step = min(k, rows_per_block or max(1, (1 << 16) // n))
        acc = np.empty((step, n - 3))
        tmp = np.empty_like(acc)
        wi = [np.ascontiguousarray(w[inner, s]) for s in range(4)]
        for r0 in range(0, k, step):
            v = values[r0:r0 + step]
            a, b = acc[:len(v)], tmp[:len(v)]
            np.multiply(wi[0], v[:, 0:n - 3], out=a)
            for s in range(1, 4):
                np.multiply(wi[s], v[:, s:n - 3 + s], out=b)
                a += b
            out[r0:r0 + step, 3:2 * n - 4:2] = a
    e = w[ends, 0] * values[:, idx[ends, 0]]
    for s in range(1, 4):
        e += w[ends, s] * values[:, idx[ends, s]]
    out[:, 2 * ends + 1] = e
    out[:, 0::2] = values
    return out
