"""The closest pair of cells over samples and midpoints, measured, with the pairs that the
strain bound proves far apart skipped.

With every cell within e of ``Q a_i + d`` (measured, ``affine.Affine.bound``), a pair's distance
is at least ``s2 |a_i - a_j| - 2 e`` (s2 the smaller singular value of Q). U, the smallest
measured distance of the pairs closest in the reference, bounds the answer from above; only the
pairs whose bound is not above U are measured, at each sample or midpoint (a prefix of the
pairs sorted by reference distance). The answer is the one of measuring every pair: the
smallest squared distance, the first in (sample, pair) order among equals.
"""

from __future__ import annotations

import math

import numpy as np


def closest_pair_bounded(x: np.ndarray, y: np.ndarray, reference: np.ndarray, s2: np.ndarray, bound: np.ndarray,
                         ii: np.ndarray, jj: np.ndarray, budget: int = 40_000_000,
                         chunk: int = 1 << 21) -> tuple[float, int, int] | None:
    """(distance m, point index, pair index) of the closest pair; x, y (N, M) positions, s2 and
    bound (M,); None when more than ``budget`` distances would be measured (the caller measures
    them its own way)."""
    n_pts = x.shape[1]
    ra = np.hypot(*(reference[ii] - reference[jj]).T)
    order = np.argsort(ra, kind="stable")
    ra_sorted = ra[order]
    first = order[:16]
    d2 = (x[ii[first]] - x[jj[first]]) ** 2 + (y[ii[first]] - y[jj[first]]) ** 2  # (16, M)
    u = math.sqrt(float(d2.min()))
    slack = 1e-9 * (1.0 + u)  # round-off of the bound's terms, far above it
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = np.where(s2 > 0, (u + 2 * bound + slack) / s2, np.inf)
    counts = np.searchsorted(ra_sorted, reach, side="right")
    total = int(counts.sum())
    if total > budget:
        return None
    ends = np.cumsum(counts)
    cuts = np.searchsorted(ends, np.arange(chunk, total, chunk), side="left")
    xf, yf = x.ravel(), y.ravel()
    best = (math.inf, 0, 0)  # (d2, m, k)
    for m0, m1 in zip(np.r_[0, cuts + 1], np.r_[cuts + 1, n_pts], strict=True):  # groups of points, about ``chunk`` pairs each
        if m1 <= m0:
            continue
        c = counts[m0:m1]
        m = np.repeat(np.arange(m0, m1), c)
        if len(m) == 0:
            continue
        k = order[np.arange(len(m)) - np.repeat(np.cumsum(c) - c, c)]
        a, b = ii[k] * n_pts + m, jj[k] * n_pts + m
        dx, dy = xf[a] - xf[b], yf[a] - yf[b]
        dd = dx * dx + dy * dy
        low = float(dd.min())
        if low <= best[0]:
            at = np.flatnonzero(dd == low)
            pick = at[np.lexsort((k[at], m[at]))[0]]
            best = min(best, (low, int(m[pick]), int(k[pick])))
    return math.sqrt(best[0]), best[1], best[2]


def closest_pair_all(x: np.ndarray, y: np.ndarray, ii: np.ndarray, jj: np.ndarray, chunk: int = 1 << 20) -> tuple[float, int, int]:
    """Every pair measured at every point, from x, y (N, M): (distance m, point, pair), the
    smallest squared distance, the first in (point, pair) order among equals."""
    n_pts = x.shape[1]
    step = max(1, chunk // len(ii))
    best = (math.inf, 0, 0)  # (d2, m, k)
    for m0 in range(0, n_pts, step):  # blocks of points bound the memory
        dx = x[ii, m0:m0 + step] - x[jj, m0:m0 + step]
        dy = y[ii, m0:m0 + step] - y[jj, m0:m0 + step]
        dd = dx * dx + dy * dy  # (K, points)
        low = float(dd.min())
        if low <= best[0]:
            k, m = np.nonzero(dd == low)
            pick = np.lexsort((k, m))[0]
            best = min(best, (low, m0 + int(m[pick]), int(k[pick])))
    return math.sqrt(best[0]), best[1], best[2]
