"""Link lengths over samples and midpoints, computed once for the elbow checks, a block of
points at a time (the temporaries stay in cache): the extremes of sin(theta / 2) for
``elbow_angle`` and the values at the samples for ``elbow_rate``."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class LinkRatios:
    """sin(theta / 2) = d_ij / (2 (L + r)) of every link (> 1 overstretched): the smallest and
    largest over samples and midpoints as (value, link, point), the first in (link, point)
    order among equals, and the values at the samples, (L, T)."""

    low: tuple[float, int, int]
    high: tuple[float, int, int]
    at_samples: np.ndarray


def link_ratios(x: np.ndarray, y: np.ndarray, li: np.ndarray, lj: np.ndarray, reach: np.ndarray, width: int = 256) -> LinkRatios:
    """From cell paths x, y (N, M), M = 2T - 1 (samples at even points); reach (L,) m. The same
    numbers as ``sqrt(dx * dx + dy * dy) * (0.5 / reach)`` on the whole (L, M) array."""
    m_all = x.shape[1]
    scale = (0.5 / np.asarray(reach, dtype=float))[:, None]
    at_samples = np.empty((len(li), (m_all + 1) // 2))
    low: tuple[float, int, int] = (math.inf, 0, 0)
    high: tuple[float, int, int] = (-math.inf, 0, 0)
    width += width % 2  # blocks start at samples
    for c0 in range(0, m_all, width):  # over blocks of points, not single samples
        c1 = min(c0 + width, m_all)
        dx = x[li, c0:c1] - x[lj, c0:c1]
        dy = y[li, c0:c1] - y[lj, c0:c1]
        dx *= dx
        dy *= dy
        dx += dy
        ratio = np.sqrt(dx, out=dx)
        ratio *= scale
        j, m = np.unravel_index(int(np.argmin(ratio)), ratio.shape)
        low = min(low, (float(ratio[j, m]), int(j), c0 + int(m)))
        j, m = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
        cand = (float(ratio[j, m]), int(j), c0 + int(m))
        if (-cand[0], cand[1], cand[2]) < (-high[0], high[1], high[2]):
            high = cand
        np.minimum(ratio[:, 0::2], 1.0, out=at_samples[:, c0 // 2:(c1 + 1) // 2])  # ratio >= 0: clipped to [0, 1]
    return LinkRatios(low, high, at_samples)


def fastest_elbow(ratio: np.ndarray, t: np.ndarray, width: int = 2048, clipped: bool = False) -> tuple[float, int, int]:
    """(rate rad/s, interval, link) of the largest |theta_{k+1} - theta_k| / dt, theta =
    2 asin(clip(ratio, 0, 1)) from ratio (L, T): the first in (interval, link) order among
    equals (``clipped``: ratio already in [0, 1]). asin is evaluated only where the bounds 2 |dr| / dt <= rate <= 2 |dr| / (dt sqrt(1 -
    r_max^2)) leave the interval a candidate."""
    r = ratio if clipped else np.clip(ratio, 0.0, 1.0)
    dt = np.diff(t)
    n_int = r.shape[1] - 1
    slack = 1e-13 / float(dt.min()) + 1e-12  # round-off of asin and of the bounds (rad/s), far above it
    low = 0.0  # the largest lower bound so far: a lower bound of the answer
    best = (-math.inf, 0, 0)  # (rate, interval, link), ties: first interval, then link
    for k0 in range(0, n_int, width):  # a block of intervals at a time
        k1 = min(k0 + width, n_int)
        a, b = r[:, k0:k1], r[:, k0 + 1:k1 + 1]
        step = np.abs(b - a) * (2.0 / dt[k0:k1])
        low = max(low, float(step.max()))
        top = np.maximum(a, b)
        with np.errstate(divide="ignore", invalid="ignore"):
            upper = step / np.sqrt(np.maximum(1.0 - top * top, 0.0))  # inf or nan where top = 1: a candidate
            jj, kk = np.nonzero(~(upper * (1 + 1e-9) + (slack + 1e-9 * low) < low * (1 - 1e-9)))
        if len(jj) == 0:
            continue
        kk = kk + k0
        theta0, theta1 = 2 * np.arcsin(r[jj, kk]), 2 * np.arcsin(r[jj, kk + 1])
        rate = np.abs(theta1 - theta0) / dt[kk]
        high = float(rate.max())
        if high >= best[0]:
            at = np.flatnonzero(rate == high)
            pick = at[np.lexsort((jj[at], kk[at]))[0]]
            cand = (high, int(kk[pick]), int(jj[pick]))
            if high > best[0] or cand[1:] < best[1:]:
                best = cand
    return best
