"""A region grown around a pose's cells: the start's (or a complete goal's) own region on a map.

The chain's first region grows from the start's translation (``planner.maps.regions``); near
a wall or a table its planes can cut a cell's disk although the pose is free of the map's
obstacles with its clearance (``planner.maps.poses``), and the request was then refused with
``start: cell 1 is outside corridor[0] by 0.015 m`` — a corridor the user never gave.
``grow_around`` grows the region from the convex hull of the cells instead (the same rule as
``grow_region`` with a polygon for the segment: each plane passes through a blocked square's
corner nearest the hull and faces it, so every plane is as far from the hull as its square).
When the hull keeps the cells' radius plus clearance from every blocked square
(``hull_gap``) the cells' disks fit (``disks_inside`` checks); when it does not, no convex
region can hold them (it would hold their hull, grown by that radius).
Units: m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class EndCells:
    """The cell centres (N, 2) (m) of the start and of a complete goal (None: only its
    translation is known), and the radius (m) their disks need: cell radius plus clearance."""

    start: np.ndarray | None
    goal: np.ndarray | None
    pad: float


def on_polygon(poly: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The points of the convex polygon ``poly`` (V, 2; V >= 1) nearest each row of ``q``
    (K, 2): the point itself inside, else the nearest point of its boundary."""
    if len(poly) == 1:
        return np.broadcast_to(poly[0], q.shape).copy()
    a = poly
    d = np.roll(poly, -1, axis=0) - poly  # (E, 2) edges
    dd = np.maximum(np.einsum("ej,ej->e", d, d), 1e-24)
    t = np.clip(np.einsum("kej,ej->ke", q[:, None, :] - a[None], d) / dd, 0.0, 1.0)
    foot = a[None] + t[..., None] * d[None]  # (K, E, 2)
    dist = np.linalg.norm(foot - q[:, None, :], axis=2)
    best = foot[np.arange(len(q)), np.argmin(dist, axis=1)]
    if len(poly) >= 3:
        cross = d[None, :, 0] * (q[:, None, 1] - a[None, :, 1]) - d[None, :, 1] * (q[:, None, 0] - a[None, :, 0])
        inside = np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)
        best[inside] = q[inside]
    return best


def hull_of(points: np.ndarray) -> np.ndarray:
    """Vertices (V, 2) of the convex hull of ``points`` (fewer than three, or collinear: the points)."""
    from scipy.spatial import ConvexHull, QhullError

    pts = np.unique(np.asarray(points, dtype=float), axis=0)
    if len(pts) < 3:
        return pts
    try:
        return pts[ConvexHull(pts).vertices]
    except QhullError:  # collinear: its two ends
        u = pts[-1] - pts[0]
        s = pts @ u
        return pts[[int(np.argmin(s)), int(np.argmax(s))]]


def grow_around(points: np.ndarray, squares: np.ndarray, half: float, bbox: tuple[float, float, float, float],
                reach_m: float = 12.0) -> tuple[np.ndarray, np.ndarray] | None:
    """Half-planes (A (m, 2), b (m,)), ``A x <= b``, of a convex region holding the hull of
    ``points`` (m) and no axis-aligned square (centres ``squares``, half side ``half``), within
    ``bbox`` and ``reach_m`` of the hull; None when a square touches the hull."""
    hull = hull_of(points)
    lo, hi = hull.min(axis=0), hull.max(axis=0)
    x0, y0 = max(bbox[0], lo[0] - reach_m), max(bbox[1], lo[1] - reach_m)
    x1, y1 = min(bbox[2], hi[0] + reach_m), min(bbox[3], hi[1] + reach_m)
    planes_a = [np.array([-1.0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, -1.0]), np.array([0.0, 1.0])]
    planes_b = [-x0, x1, -y0, y1]
    near = squares[np.all((squares >= np.array([x0, y0]) - half) & (squares <= np.array([x1, y1]) + half), axis=1)]
    if len(near):
        p = on_polygon(hull, near)
        for _ in range(4):  # alternating projections between square and hull
            closest = np.clip(p, near - half, near + half)
            p = on_polygon(hull, closest)
        closest = np.clip(p, near - half, near + half)
        gap = np.linalg.norm(closest - p, axis=1)
        if gap.min() <= 1e-12:
            return None
        alive = np.ones(len(near), dtype=bool)
        for i in np.argsort(gap, kind="stable"):
            if not alive[i]:
                continue
            n = (closest[i] - p[i]) / gap[i]
            b = float(n @ near[i]) - half * (abs(n[0]) + abs(n[1]))
            if float((hull @ n).max()) >= b:
                return None
            planes_a.append(n)
            planes_b.append(b)
            alive &= near @ n - half * (abs(n[0]) + abs(n[1])) < b - 1e-12
    return np.array(planes_a), np.array(planes_b)


def hull_gap(points: np.ndarray, squares: np.ndarray, half: float) -> tuple[float, int] | None:
    """(distance m, index) of the square (centres ``squares``, half side ``half``) nearest the
    convex hull of ``points``; None without squares."""
    if len(squares) == 0:
        return None
    hull = hull_of(points)
    p = on_polygon(hull, squares)
    for _ in range(6):
        closest = np.clip(p, squares - half, squares + half)
        p = on_polygon(hull, closest)
    gap = np.linalg.norm(np.clip(p, squares - half, squares + half) - p, axis=1)
    i = int(np.argmin(gap))
    return float(gap[i]), i


def disks_inside(poly: np.ndarray, centres: np.ndarray, radius: float) -> bool:
    """Whether every disk (``centres`` (N, 2), ``radius`` m) lies in the convex
    counter-clockwise polygon ``poly``."""
    e = np.roll(poly, -1, axis=0) - poly
    outward = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.linalg.norm(e, axis=1)[:, None]
    dist = np.einsum("ej,kej->ke", outward, centres[:, None, :] - poly[None])
    return bool(np.all(dist <= -radius + 1e-9))


__all__ = ["EndCells", "disks_inside", "grow_around", "hull_gap", "hull_of", "on_polygon"]
