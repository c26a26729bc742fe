"""Regions through the narrow passages of a route (doorways): the whole width, and the approach.

A route's region chain (``planner.maps.regions``) grows each region from a stretch of the
route; where the route squeezes through a doorway that stretch runs obliquely (8-connected
pixel steps) and the region through the doorway is a tilted strip narrower than the doorway,
ending where the route bends. With a few centimetres of slack that left the vehicle no
room: the convex planner stalled with slack left in the corridor (issue 23).

A passage's region grows (``planner.maps.regions.grow_region``) from ``passage_segment``: a
segment through the passage's middle along its direction, extended on both sides while it
keeps ``margin`` from the blocked pixels. For a doorway the region is then the strip between the jambs' own faces (the doorway's
whole width), reaching into both rooms, so the vehicle squeezes and turns in the room's
region and enters the strip anywhere along the overlap. ``with_passages`` puts such a region
in the chain at each narrow place of the route, in place of the regions it makes redundant.
Units: m.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from planner.maps.occupancy import OccupancyGrid


def narrow_places(clearance_on_route: np.ndarray, along: np.ndarray, below: float, spacing: float) -> list[int]:
    """Route indices of the local minima of the route's clearance (m) below ``below`` (m), at
    least ``spacing`` (m of route) apart, narrowest first; the route's ends are left out."""
    cl = clearance_on_route
    if len(cl) < 3:
        return []
    inner = np.arange(1, len(cl) - 1)
    cand = inner[cl[inner] < below]
    picked: list[int] = []
    for k in cand[np.argsort(cl[cand], kind="stable")]:
        if all(abs(along[k] - along[j]) >= spacing for j in picked):
            picked.append(int(k))
    return picked


def passage_axis(grid: OccupancyGrid, squares: np.ndarray, at: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(middle (2,), direction (2,) unit) of the passage at point ``at``: the middle of the
    nearest points of the nearest blocked square and of the nearest one on the other side, and
    the direction across the line joining them; None without blocked squares on two sides."""
    half = grid.resolution / 2
    if len(squares) < 2:
        return None
    nearest = np.clip(at, squares - half, squares + half)
    gap = np.linalg.norm(nearest - at, axis=1)
    i = int(np.argmin(gap))
    if gap[i] <= 1e-12:
        return None
    n = (nearest[i] - at) / gap[i]
    other = (nearest - at) @ n < -1e-9
    if not other.any():
        return None
    j = int(np.flatnonzero(other)[np.argmin(gap[other])])
    a, b = nearest[i], nearest[j]
    u = a - b
    if float(np.linalg.norm(u)) <= 1e-12:
        return None
    u /= np.linalg.norm(u)
    return (a + b) / 2, np.array([-u[1], u[0]])


def passage_seed(grid: OccupancyGrid, clearance: np.ndarray, mid: np.ndarray, t: np.ndarray, margin: float,
                 max_each: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The segment through ``mid`` along ``t``, extended on each side (up to ``max_each`` m, in
    half-pixel steps) while its points keep ``margin`` (m) from the blocked pixels (a pixel
    centre's clearance less half its diagonal); None when ``mid`` itself does not."""
    res = grid.resolution
    h, w = grid.shape

    def ok(p: np.ndarray) -> bool:
        r, c = grid.pixel(float(p[0]), float(p[1]))
        return 0 <= r < h and 0 <= c < w and float(clearance[r, c]) - res * 0.7072 >= margin - 1e-9

    if not ok(mid):
        return None
    ends = []
    for sign in (-1.0, 1.0):
        s = 0.0
        step = res / 2
        while s + step <= max_each and ok(mid + sign * (s + step) * t):
            s += step
        ends.append(mid + sign * s * t)
    return ends[0], ends[1]


def passage_segment(grid: OccupancyGrid, clearance: np.ndarray, squares: np.ndarray, at: np.ndarray, margin: float,
                    max_each: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The seed segment of the passage at route point ``at`` (``passage_axis``,
    ``passage_seed``), or None when none fits there or it is a point."""
    axis = passage_axis(grid, squares, at)
    if axis is None:
        return None
    seed = passage_seed(grid, clearance, axis[0], axis[1], margin, max_each)
    if seed is None or float(np.linalg.norm(seed[1] - seed[0])) <= 1e-9:
        return None
    return seed


def with_passages(regions: list[np.ndarray], passages: list[np.ndarray], need: float,
                  overlap_width: Callable[[np.ndarray, np.ndarray], float]) -> list[np.ndarray]:
    """The chain ``regions`` with each passage region put in: after the earliest region it
    overlaps by ``need`` (m) and before the latest one it overlaps by ``need``, the regions
    between dropped, when its two overlaps are at least as wide as the narrowest overlap of the
    regions it replaces (measured on the random maps of bench/map_bench.py: a diagonal passage
    that replaced a wider overlap by a 2 cm wider-than-needed one stalled the planner). A
    passage that joins one region only, or narrows the way, is left out. ``overlap_width(p,
    q)``: the width (m) of two regions' overlap."""
    out = list(regions)
    for p in passages:
        widths = [overlap_width(r, p) for r in out]
        joins = [w >= need for w in widths]
        if not any(joins):
            continue
        i = joins.index(True)
        j = len(joins) - 1 - joins[::-1].index(True)
        if i >= j:
            continue  # joins a single region only: it adds no way through
        replaced = min(overlap_width(a, b) for a, b in zip(out[i:j], out[i + 1:j + 1], strict=True))
        if min(widths[i], widths[j]) + 1e-9 < replaced:
            continue
        out = out[:i + 1] + [p] + out[j:]
    return out


def vehicle_length(reference: np.ndarray, pad: float) -> float:
    """The vehicle's largest distance between two cells plus ``pad`` (m) on each side."""
    extent = float(np.max(np.linalg.norm(reference[:, None] - reference[None], axis=-1))) if len(reference) > 1 else 0.0
    return extent + 2 * pad


__all__ = ["narrow_places", "passage_axis", "passage_segment", "passage_seed", "vehicle_length", "with_passages"]
