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
    """Q (T, 2, 2) from q; err (T, N) = |p_i - (Q a_i + d)| (m); on the M = 2T - 1 samples and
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
    ax, ay = reference[:, 0], reference[:, 1]
    px, py = s.positions[..., 0], s.positions[..., 1]
    dx = px - (q[:, 0, 0, None] * ax + q[:, 0, 1, None] * ay + s.q[:, 4, None])
    dy = py - (q[:, 1, 0, None] * ax + q[:, 1, 1, None] * ay + s.q[:, 5, None])
    err = np.hypot(dx, dy)
    qd, times = geo.with_midpoints(q.reshape(-1, 4), s.t, stencil)
    s1, s2, det = geo.singular_values(qd.reshape(-1, 2, 2))
    emax = err.max(axis=1)
    idx, w = stencil
    bound = np.empty(len(times))
    bound[0::2] = emax
    bound[1::2] = (np.abs(w) * emax[idx]).sum(axis=1)
    return Affine(q, err, s1, s2, det, times, bound)
