"""Checks of the obvious infeasibilities before any solver runs, reported by region with numbers."""

from __future__ import annotations

import numpy as np
import shapely

from planner.corridor import Region, polygon_min_width
from planner.errors import BadInput, Infeasible
from planner.kinematics import cell_positions, q_matrix
from planner.request import PlanRequest, Pose


def required_width(request: PlanRequest, clearance: float = 0.0) -> float:
    """lambda_min h + 2 (r + clearance) (m): no admissible shape is narrower in any direction."""
    v = request.vehicle
    return v.lambda_min * v.min_altitude + 2 * (v.cell_radius + clearance)


def _disks_outside(pose: Pose, request: PlanRequest, region: Region) -> tuple[int, float] | None:
    """(cell id, overshoot m) of the cell whose disk leaves ``region`` most, or None."""
    v = request.vehicle
    m = q_matrix(pose.lambda1, pose.lambda2, pose.sigma_r, pose.sigma_d)
    pts = cell_positions(m, np.array(pose.d[0]), np.array(pose.d[1]), v.reference)
    normals, offsets = region.halfplanes
    over = (pts @ normals.T) - offsets + v.cell_radius  # (N, E)
    worst = over.max(axis=1)
    k = int(np.argmax(worst))
    return (v.cells[k].id, float(worst[k])) if worst[k] > 1e-9 else None


def check_request(request: PlanRequest, clearance: float = 0.0) -> None:
    """Raise ``BadInput`` for a start/goal outside its region, ``Infeasible`` for a region or an
    overlap of consecutive regions too narrow for the vehicle with ``clearance`` (m) to the walls."""
    need = required_width(request, clearance)
    regions = request.corridor
    out = _disks_outside(request.start, request, regions[0])
    if out:
        raise BadInput(f"start: cell {out[0]} is outside corridor[0] by {out[1]:.3f} m")
    if request.goal.is_complete:
        out = _disks_outside(request.goal, request, regions[-1])
        if out:
            raise BadInput(f"goal: cell {out[0]} is outside corridor[{len(regions) - 1}] by {out[1]:.3f} m")
    for reg in regions:
        w = reg.min_width
        if w < need:
            raise Infeasible(
                f"corridor[{reg.index}] is {w:.3f} m wide; the vehicle needs at least {need:.3f} m "
                f"(lambda_min h + 2 (r + clearance) = {request.vehicle.lambda_min:.3f} x {request.vehicle.min_altitude:.3f} + "
                f"2 x ({request.vehicle.cell_radius:.3f} + {clearance:.3f}))"
            )
    for a, b in zip(regions, regions[1:]):
        inter = shapely.Polygon(a.vertices).intersection(shapely.Polygon(b.vertices))
        if inter.is_empty or inter.area <= 0:
            raise Infeasible(f"corridor[{a.index}] and corridor[{b.index}] do not overlap")
        w = polygon_min_width(np.array(inter.exterior.coords[:-1])) if inter.geom_type == "Polygon" else 0.0
        if w < need:
            raise Infeasible(
                f"the overlap of corridor[{a.index}] and corridor[{b.index}] is {w:.3f} m wide; the vehicle "
                f"needs at least {need:.3f} m to pass from one to the other"
            )
