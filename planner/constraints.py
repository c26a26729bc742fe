"""What every transcription needs to know of the planning problem's constraints, solver-free.

The facts of the design note keep the count of constraints independent of the number of
cells: link lengths ``|Q u|`` depend only on a link's reference direction ``u``, so parallel
links merge into one ``LinkDirection`` with the tightest bounds (``link_directions``); and no
region narrower than ``narrowest_width`` (m) can hold the vehicle in any admissible shape,
whatever the solver. Each transcription turns these into its own constraints
(``planner.solvers.conic_constraints``, ``planner.solvers.nlp_constraints``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from planner.model.vehicle import Vehicle

INF = math.inf


@dataclass(frozen=True)
class LinkDirection:
    """Parallel links merged: reference direction ``u`` (unit) and the tightest bounds."""

    u: tuple[float, float]
    links: tuple[str, ...]
    stretch_min: float  # |Q u| >= stretch_min (elbow_min)
    stretch_max: float  # |Q u| <= stretch_max (elbow_max)
    rho: float  # min over the links of (L + r) / |a_i - a_j|
    rate_margin: float  # min over the links of rho cos(theta_hi / 2), for the conservative bound


def link_directions(vehicle: Vehicle, elbow_min: float, elbow_max: float, lambda_max: float) -> list[LinkDirection]:
    """Group the vehicle's links by reference direction (up to sign)."""
    groups: dict[tuple[float, float], list[Any]] = {}
    r = vehicle.cell_radius
    for link in vehicle.links:
        a = np.array(vehicle.cell(link.cell).reference)
        b = np.array(vehicle.cell(link.neighbor).reference)
        v = a - b
        n = float(np.hypot(*v))
        u = v / n
        if u[0] < -1e-12 or (abs(u[0]) <= 1e-12 and u[1] < 0):
            u = -u
        key = (round(float(u[0]), 9), round(float(u[1]), 9))
        groups.setdefault(key, []).append((link, n, link.reach(r)))
    out = []
    for key, items in groups.items():
        lo = max(2 * reach * math.sin(elbow_min / 2) / n for _, n, reach in items)
        hi = min(2 * reach * math.sin(elbow_max / 2) / n for _, n, reach in items)
        rho = min(reach / n for _, n, reach in items)
        margin = INF
        for _, n, reach in items:
            theta_hi = min(elbow_max, 2 * math.asin(min(1.0, lambda_max * n / (2 * reach))))
            margin = min(margin, reach / n * math.cos(theta_hi / 2))
        norm = math.hypot(*key)
        out.append(LinkDirection((key[0] / norm, key[1] / norm), tuple(l.name for l, _, _ in items), lo, hi, rho, margin))
    return out


MIN_SLACK_M = 1e-3  # m a region or overlap must exceed the vehicle's minimum width by


def narrowest_width(vehicle: Vehicle, clearance: float, directions: int = 1440, axes: int = 720) -> float:
    """A lower bound (m) on the width, in any direction, of the vehicle's disks grown by
    ``clearance`` over every admissible shape: no region narrower than this can hold it.

    The width along a world direction of the shape ``Q a + d`` (``Q = R U``) is ``|v|
    w_T(v/|v|)`` for a point ``v = U m`` of the ellipse ``U`` makes of the unit circle, where
    ``w_T(n)`` is the boundary triangle's reference width along ``n``; the point of that ellipse
    in direction ``n`` has ``|v| = 1 / |U^-1 n|``. So the width along ``n`` is at least
    ``w_T(n) / g(n)`` with ``g(n)^2 = max n^T P^-1 n`` over ``P = U^2`` whose eigenvalues lie in
    ``[lambda_min^2, lambda_max^2]`` and which keeps every link long enough for the elbow
    minimum: ``u^T P u >= s_min(u)^2`` for each link direction ``u`` (the elbow maximum is
    dropped: that only enlarges the set, the bound stays a bound). For a fixed eigen-axis
    angle the set of eigenvalue pairs is a polygon and the (convex) objective is largest at
    one of its vertices, which are enumerated exactly; the axis angle is sampled (``axes``
    over a half turn), and the bound is reduced by twice the change between the grid and a
    grid of half the density (the axis grid's possible miss), and by the direction grid's
    largest step (``directions`` over a turn). Without binding elbow limits it is
    ``lambda_min h + 2 (r + clearance)``, attained."""
    lim = vehicle.limits
    floor = vehicle.lambda_min * vehicle.min_altitude
    grow = 2 * (vehicle.cell_radius + clearance)
    binding = [(np.asarray(d.u, dtype=float), d.stretch_min**2)
               for d in link_directions(vehicle, lim.elbow_min, lim.elbow_max, lim.lambda_max)
               if d.stretch_min > vehicle.lambda_min]
    if not binding:
        return float(floor) + grow
    refs = vehicle.boundary_reference - vehicle.boundary_reference.mean(axis=0)
    least = _least_width(tuple(map(tuple, refs.tolist())), tuple((tuple(u.tolist()), s2) for u, s2 in binding),
                         vehicle.lambda_min, lim.lambda_max, directions, axes)
    return float(max(least, floor)) + grow


@lru_cache(maxsize=32)  # a pure function of the geometry: every request of a vehicle asks the same
def _least_width(refs: tuple[tuple[float, float], ...], binding: tuple[tuple[tuple[float, float], float], ...],
                 lambda_min: float, lambda_max: float, directions: int, axes: int) -> float:
    """The boundary triangle's least width over the admissible shapes (m), without the disks
    (see ``narrowest_width``)."""
    ref = np.asarray(refs)
    links = [(np.asarray(u), s2) for u, s2 in binding]
    phi = np.linspace(0.0, 2 * np.pi, directions, endpoint=False)
    w_t = np.ptp(ref @ np.stack([np.cos(phi), np.sin(phi)]), axis=0)

    def bound(n_axes: int) -> float:
        g2 = np.zeros(directions)
        thetas = np.linspace(0.0, np.pi, n_axes, endpoint=False)
        for start in range(0, n_axes, 64):  # 64 eigen-axes at a time (arrays of 64 x directions x vertices)
            chunk = thetas[start:start + 64]
            p1, p2, ok = _eigen_vertices(chunk, links, lambda_min**2, lambda_max**2)
            if not ok.any():
                continue  # no admissible shape with these eigen-axes
            keep = np.argsort(~ok, axis=1, kind="stable")[:, : int(ok.sum(axis=1).max())]  # each axis's vertices first
            p1, p2, ok = (np.take_along_axis(m, keep, axis=1) for m in (p1, p2, ok))
            c = np.stack([np.cos(phi - theta) ** 2 for theta in chunk])[:, None, :]  # (axes, 1, directions)
            f = np.where(ok[:, :, None], c / p1[:, :, None] + (1 - c) / p2[:, :, None], -np.inf)  # (axes, vertices, directions)
            g2 = np.maximum(g2, f.max(axis=(0, 1)))
        with np.errstate(divide="ignore"):
            widths = np.where(g2 > 0, w_t / np.sqrt(g2), np.inf)
        return float(widths.min())

    fine, coarse = bound(axes), bound(max(axes // 2, 1))
    step = np.abs(np.diff(np.concatenate([w_t, w_t[:1]]))).max() / lambda_min  # the direction grid's miss
    return fine - 2 * abs(coarse - fine) - step


def _eigen_vertices(thetas: np.ndarray, binding: list[tuple[np.ndarray, float]], lo: float,
                    hi: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (p1, p2) of ``{lo <= p1, p2 <= hi, a_k p1 + b_k p2 >= s_k}`` for each eigen-axis
    angle of ``thetas``, where ``a_k, b_k`` are ``cos^2, sin^2`` of link direction k to the axis:
    every pairwise intersection of the edges, (angles, pairs) each, and a mask of the vertices."""
    nt = len(thetas)
    a_lines = np.empty((nt, len(binding)))
    for i, theta in enumerate(thetas):
        e = np.array([math.cos(theta), math.sin(theta)])
        for k, (u, _s) in enumerate(binding):
            a_lines[i, k] = float(np.dot(u, e)) ** 2
    s_lines = np.array([s for _, s in binding], float)
    # the edges: p1 = lo, p1 = hi, p2 = lo, p2 = hi, then one line per link direction
    A = np.concatenate([np.tile([1.0, 1.0, 0.0, 0.0], (nt, 1)), a_lines], axis=1)
    B = np.concatenate([np.tile([0.0, 0.0, 1.0, 1.0], (nt, 1)), 1.0 - a_lines], axis=1)
    C = np.concatenate([[lo, hi, lo, hi], s_lines])
    e1, e2 = np.triu_indices(A.shape[1], 1)  # every pair of edges, in the order of a double loop
    a1, b1, a2, b2, c1, c2 = A[:, e1], B[:, e1], A[:, e2], B[:, e2], C[e1], C[e2]
    det = a1 * b2 - a2 * b1
    tol = 1e-12 * hi
    with np.errstate(divide="ignore", invalid="ignore"):  # parallel edges (det 0) are masked out
        p1 = (c1 * b2 - c2 * b1) / det
        p2 = (a1 * c2 - a2 * c1) / det
        ok = (np.abs(det) >= 1e-12) & (p1 >= lo - tol) & (p1 <= hi + tol) & (p2 >= lo - tol) & (p2 <= hi + tol)
        for k in range(len(binding)):
            a = a_lines[:, k:k + 1]
            ok &= a * p1 + (1.0 - a) * p2 >= s_lines[k] - tol
    return np.clip(p1, lo, hi), np.clip(p2, lo, hi), ok



__all__ = ["LinkDirection", "MIN_SLACK_M", "link_directions", "narrowest_width"]
