"""Start and goal poses checked against the map before any route is sought.

A cell's disk that overlaps a blocked pixel, or leaves the map, is bad input (exit 2) naming
the pose, the cell, by how much and which obstacle (its extent: the 8-connected blocked
pixels it belongs to); a disk closer to one (or to the map's edge) than the clearance is
infeasible (exit 3), as for a corridor's walls (``planner.request.feasibility``), and so is a
pose whose cells' hull passes closer than radius plus clearance to one: the planner's regions
are convex, and a convex region holding the disks holds that hull grown by their radius. A goal with free strains or rotation has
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


def pose_cells(vehicle: Vehicle, pose: Pose) -> np.ndarray | None:
    """(N, 2) cell centres (m) of a complete ``pose``; None when its shape is free."""
    if not pose.is_complete or pose.d is None:
        return None
    assert pose.lambda1 is not None and pose.lambda2 is not None and pose.sigma_r is not None and pose.sigma_d is not None
    m = q_matrix(pose.lambda1, pose.lambda2, pose.sigma_r, pose.sigma_d)
    return cell_positions(m, np.array(pose.d[0]), np.array(pose.d[1]), vehicle.reference)


def check_pose_on_map(grid: OccupancyGrid, vehicle: Vehicle, pose: Pose, name: str) -> None:
    """``BadInput`` when ``pose``'s translation is not free, or (a complete pose) a cell's disk
    overlaps a blocked pixel or leaves the map; ``Infeasible`` when a disk is closer to one than
    ``vehicle.limits.clearance``. ``name``: "start" or "goal"."""
    assert pose.d is not None
    x, y = pose.d
    why = point_problem(grid, x, y)
    if why is not None:
        raise BadInput(f"{name}.d ({x:.3f}, {y:.3f}): {why}")
    cells = pose_cells(vehicle, pose)
    if cells is None:
        return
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
    edge = min(min(p[0] - x0, x1 - p[0], p[1] - y0, y1 - p[1]) for p in cells) - r
    if edge < clearance - 1e-9:
        raise Infeasible(f"{name}: a cell is {edge:.3f} m from the edge of the map {grid.source} ({_extent_words(grid)}); "
                         f"the clearance is {clearance:.3f} m (limits.clearance; lower it or move the {name})")
    _check_hull(grid, cells, r + clearance, name)


def _check_hull(grid: OccupancyGrid, cells: np.ndarray, pad: float, name: str) -> None:
    """``Infeasible`` when the hull of the cells comes closer than ``pad`` (m) to a blocked
    pixel although each disk keeps clear: no convex region holds the disks then."""
    from planner.maps.footprint import hull_gap

    res = grid.resolution
    h, w = grid.shape
    lo, hi = cells.min(axis=0) - pad - res, cells.max(axis=0) + pad + res
    r0, c0 = grid.pixel(float(lo[0]), float(hi[1]))
    r1, c1 = grid.pixel(float(hi[0]), float(lo[1]))
    r0, c0, r1, c1 = max(0, r0), max(0, c0), min(h - 1, r1), min(w - 1, c1)
    rows, cols = np.nonzero(grid.occupied[r0:r1 + 1, c0:c1 + 1])
    if len(rows) == 0:
        return
    rows, cols = rows + r0, cols + c0
    found = hull_gap(cells, grid.center(rows, cols), res / 2)
    if found is None or found[0] >= pad - 1e-9:
        return
    gap, i = found
    raise Infeasible(f"{name}: the cells' hull passes {gap:.3f} m from {obstacle_words(grid, int(rows[i]), int(cols[i]))} "
                     f"(each cell keeps clear, the links between them do not): no convex corridor region holds the cells' "
                     f"disks with their clearance, which needs {pad:.3f} m (move the {name} or change its shape)")


__all__ = ["check_pose_on_map", "obstacle_words", "point_problem", "pose_cells"]
