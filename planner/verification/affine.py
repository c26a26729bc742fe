"""The plan's affine motion as the verifier sees it: Q from the sampled coordinates, how far the
sampled cells are from ``Q a_i + d`` (measured), and the strains on samples and midpoints.

Shared by ``positions_match_q``, ``strain`` and the pruning of ``cell_distance`` so that each
is computed once. Everything comes from the plan's sampled numbers (q and the cell positions).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.verification import geometry as geo
from planner.verification.samples import SampledPlan


@dataclass(frozen=True, eq=False)
class Affine:
    """Q (T, 2, 2) from q; err (N, T) = |p_i - (Q a_i + d)| (m), cell by cell; on the M = 2T - 1 samples and
    midpoints: s1, s2 (M,) the singular values of Q (interpolated at midpoints), det (M,), and
    bound (M,) m, an upper bound of every cell's distance from ``Q a_i + d`` there."""

    q: np.ndarray
    err: np.ndarray
    s1: np.ndarray
    s2: np.ndarray
    det: np.ndarray
    times: np.ndarray
    bound: np.ndarray


def affine_of(reference: np.ndarray, s: SampledPlan, stencil: tuple[np.ndarray, np.ndarray]) -> Affine:
    """At a midpoint p = sum_k w_k p_k = (sum_k w_k Q_k) a + sum_k w_k d_k + sum_k w_k e_k: the
    interpolated Q with an error of at most sum_k |w_k| max_i |e_ik| (the stencil's weights)."""
    q = geo.q_from_coordinates(s.q[:, 0], s.q[:, 1], s.q[:, 2], s.q[:, 3])
    by_cell = s.cell_major()
    n, n_t = by_cell.shape[:2]
    err = np.empty((n, n_t))
    rows = max(1, (1 << 16) // n_t)
    for r0 in range(0, n, rows):  # a few cells at a time: temporaries that stay in cache
        ax, ay = reference[r0:r0 + rows, 0, None], reference[r0:r0 + rows, 1, None]
        dx = by_cell[r0:r0 + rows, :, 0] - (q[:, 0, 0] * ax + q[:, 0, 1] * ay + s.q[:, 4])
        dy = by_cell[r0:r0 + rows, :, 1] - (q[:, 1, 0] * ax + q[:, 1, 1] * ay + s.q[:, 5])
        np.hypot(dx, dy, out=err[r0:r0 + rows])
    qd, times = geo.with_midpoints(q.reshape(-1, 4), s.t, stencil)
    s1, s2, det = geo.singular_values(qd.reshape(-1, 2, 2))
    emax = err.max(axis=0)
    idx, w = stencil
    bound = np.empty(len(times))
    bound[0::2] = emax
    bound[1::2] = (np.abs(w) * emax[idx]).sum(axis=1)
    return Affine(q, err, s1, s2, det, times, bound)
