"""Cells' speeds and accelerations by divided differences, a few cells at a time (temporaries
that stay in cache): the largest of each, with where it is."""

from __future__ import annotations

import math

import numpy as np


def first_max(values: np.ndarray, r0: int) -> tuple[float, int, int]:
    """(largest, time index, cell) of values (cells, times); the first in (time, cell) order
    among equals; cells counted from r0."""
    top = float(values.max())
    c, m = np.nonzero(values == top)
    k = int(np.lexsort((c, m))[0])
    return top, int(m[k]), r0 + int(c[k])


def _better(a: tuple[float, int, int], b: tuple[float, int, int]) -> bool:
    return (-a[0], a[1], a[2]) < (-b[0], b[1], b[2])


def fastest_cells(by_cell: np.ndarray, t: np.ndarray, rows: int = 0) -> tuple[tuple[float, int, int], tuple[float, int, int] | None]:
    """From positions (N, T, 2): the largest speed |p_{k+1} - p_k| / dt_k as (m/s, interval,
    cell), and the largest acceleration 2 (v_k - v_{k-1}) / (t_{k+1} - t_{k-1}) as (m/s^2,
    interior sample - 1, cell), None with fewer than 3 samples."""
    n, n_t, _ = by_cell.shape
    dt = np.diff(t)[None, :, None]
    span = (t[2:] - t[:-2])[None, :, None]
    rows = rows or max(1, (1 << 18) // max(n_t, 1))
    speed: tuple[float, int, int] = (-math.inf, 0, 0)
    acc: tuple[float, int, int] | None = None
    for r0 in range(0, n, rows):  # over blocks of cells, not samples
        v = np.diff(by_cell[r0:r0 + rows], axis=1) / dt
        cand = first_max(np.hypot(v[..., 0], v[..., 1]), r0)
        if _better(cand, speed):
            speed = cand
        if n_t >= 3:
            a = 2 * np.diff(v, axis=1) / span
            cand = first_max(np.hypot(a[..., 0], a[..., 1]), r0)
            if acc is None or _better(cand, acc):
                acc = cand
    return speed, acc
