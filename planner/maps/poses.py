"""Start and goal poses checked against the map before any route is sought.

A cell's disk that overlaps a blocked pixel, or leaves the map, is bad input (exit 2) naming
the pose, the cell, by how much and which obstacle (its extent: the 8-connected blocked
pixels it belongs to); a disk closer to one than the clearance is infeasible (exit 3), as for
a corridor's walls (``planner.request.feasibility``). A goal with free strains or rotation has
only its translation checked (its cells are not known yet). Units: m.
"""

from __future__ import annotations

import numpy as np

from planner.errors import BadInput, Infeasible
from planner.maps.occupancy import OccupancyGrid
from planner.model.kinematics import cell_positions, q_matrix
from planner.model.pose import Pose
from planner.model.vehicle import Vehicle


def _extent_words(grid: OccupancyGrid) -> str:
    x0, y0, x1, y1 = grid.extent
    return f"x {x0:.2f}-{x1:.2f} m, y {y0:.2f}-{y1:.2f} m"


def obstacle_words(grid: OccupancyGrid, row: int, col: int) -> str:
    """'the obstacle at x .. y .. m' of the 8-connected blocked pixels holding pixel (row, col)
    (``a wall at the map's border`` when they reach it)."""
    from scipy import ndimage

    h, w = grid.shape
    labels, _ = ndimage.label(grid.occupied, structure=np.ones((3, 3), bool))
    rows, cols = np.nonzero(labels == labels[row, col])
    lo = grid.center(rows.max(), cols.min()) - grid.resolution / 2
    hi = grid.center(rows.min(), cols.max()) + grid.resolution / 2
    kind = "the wall" if rows.min() == 0 or cols.min() == 0 or rows.max() == h - 1 or cols.max() == w - 1 else "the obstacle"
    return f"{kind} spanning x {lo[0]:.2f}-{hi[0]:.2f} m, y {lo[1]:.2f}-{hi[1]:.2f} m"


def point_problem(grid: OccupancyGrid, x: float, y: float) -> str | None:
    """Why point (x, y) (m) is not free: outside the map, or inside which obstacle; None when free."""
    row, col = grid.pixel(x, y)
    h, w = grid.shape
    if not (0 <= row < h and 0 <= col < w):
        return f"outside the map {grid.source} ({_extent_words(grid)})"
    if grid.occupied[row, col]:
        return f"inside {obstacle_words(grid, row, col)} on the map {grid.source}"
    return None


def _nearest_blocked(grid: OccupancyGrid, p: np.ndarray, within: float) -> tuple[float, int, int] | None:
    """(distance m from ``p`` to the nearest blocked pixel square, its row, col) among those
    within ``within`` m along each axis; None when there is none."""
    res = grid.resolution
    h, w = grid.shape
    r, c = grid.pixel(float(p[0]), float(p[1]))
    k = int(np.ceil(within / res)) + 1
    r0, r1, c0, c1 = max(0, r - k), min(h, r + k + 1), max(0, c - k), min(w, c + k + 1)
    if r0 >= r1 or c0 >= c1:
        return None
    rows, cols = np.nonzero(grid.occupied[r0:r1, c0:c1])
    if len(rows) == 0:
        return None
    rows, cols = rows + r0, cols + c0
    centres = grid.center(rows, cols)
    nearest = np.clip(p, centres - res / 2, centres + res / 2)
    dist = np.linalg.norm(nearest - p, axis=1)
    i = int(np.argmin(dist))
    return float(dist[i]), int(rows[i]), int(cols[i])


def check_pose_on_map(grid: OccupancyGrid, vehicle: Vehicle, pose: Pose, name: str) -> None:
    """``BadInput`` when ``pose``'s translation is not free, or (a complete pose) a cell's disk
    overlaps a blocked pixel or leaves the map; ``Infeasible`` when a disk is closer to one than
    ``vehicle.limits.clearance``. ``name``: "start" or "goal"."""
    assert pose.d is not None
    x, y = pose.d
    why = point_problem(grid, x, y)
    if why is not None:
        raise BadInput(f"{name}.d ({x:.3f}, {y:.3f}): {why}")
    if not pose.is_complete:
        return
    assert pose.lambda1 is not None and pose.lambda2 is not None and pose.sigma_r is not None and pose.sigma_d is not None
    m = q_matrix(pose.lambda1, pose.lambda2, pose.sigma_r, pose.sigma_d)
    cells = cell_positions(m, np.array(x), np.array(y), vehicle.reference)
    r, clearance = vehicle.cell_radius, vehicle.limits.clearance
    x0, y0, x1, y1 = grid.extent
    worst: tuple[float, int, np.ndarray, tuple[int, int] | None] | None = None  # (overlap m, cell k, centre, pixel)
    tight: tuple[float, int, np.ndarray, tuple[int, int]] | None = None  # (distance m, cell k, centre, pixel)
    for k, p in enumerate(cells):
        out = max(x0 - (p[0] - r), (p[0] + r) - x1, y0 - (p[1] - r), (p[1] + r) - y1)
        if out > 1e-9 and (worst is None or out > worst[0]):
            worst = (out, k, p, None)
        near = _nearest_blocked(grid, p, r + clearance)
        if near is None:
            continue
        dist, row, col = near
        if dist < r - 1e-9 and (worst is None or r - dist > worst[0]):
            worst = (r - dist, k, p, (row, col))
        elif dist < r + clearance - 1e-9 and (tight is None or dist < tight[0]):
            tight = (dist - r, k, p, (row, col))
    cid = vehicle.cells
    if worst is not None:
        by, k, p, px = worst
        where = f"leaves the map {grid.source} ({_extent_words(grid)})" if px is None else f"overlaps {obstacle_words(grid, *px)}"
        inside = px is not None and by >= r - 1e-9
        raise BadInput(f"{name}: cell {cid[k].id} at ({p[0]:.3f}, {p[1]:.3f}) {where} by {'at least ' if inside else ''}{by:.3f} m "
                       f"(its disk of radius {r:g} m{', centre inside' if inside else ''}; move the {name} or change its shape)")
    if tight is not None:
        gap, k, p, px = tight
        raise Infeasible(f"{name}: cell {cid[k].id} at ({p[0]:.3f}, {p[1]:.3f}) is {gap:.3f} m from {obstacle_words(grid, *px)}; "
                         f"the clearance is {clearance:.3f} m (limits.clearance; lower it or move the {name})")


__all__ = ["check_pose_on_map", "obstacle_words", "point_problem"]
