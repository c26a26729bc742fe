"""Checks of the obvious infeasibilities before any solver runs, reported by region with numbers.

A start or goal outside its region is bad input (exit 2); a region or an overlap too narrow
for the vehicle, or a start/goal closer to the walls than the clearance, is infeasible
(exit 3): no plan can exist. A width that exceeds the need by less than ``MIN_SLACK_M`` counts
as too narrow: with zero slack the only admissible shape sits exactly on the strain bound at
one exact orientation, which no solver tolerance can certify.
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import shapely

from planner.constraints import MIN_SLACK_M, narrowest_width
from planner.errors import BadInput, Infeasible
from planner.model.corridor import Region, polygon_min_width
from planner.model.pose import Pose, disks_outside
from planner.request.parse import PlanRequest


def required_width(request: PlanRequest, clearance: float | None = None) -> float:
    """The narrowest width (m) of the vehicle with its clearance: ``narrowest_width``."""
    c = request.limits.clearance if clearance is None else clearance
    return narrowest_width(request.vehicle, c)


def _check_pose(pose: Pose, name: str, request: PlanRequest, region: Region) -> None:
    out = disks_outside(request.vehicle, pose, region.halfplanes)
    if out:
        raise BadInput(f"{name}: cell {out[0]} is outside corridor[{region.index}] by {out[1]:.3f} m")
    c = request.limits.clearance
    out = disks_outside(request.vehicle, pose, region.halfplanes, c)
    if out:
        raise Infeasible(
            f"{name}: cell {out[0]} is {c - out[1]:.3f} m from the walls of corridor[{region.index}]; the clearance "
            f"is {c:.3f} m (limits.clearance; lower it or move the {name})"
        )


def _check_goal_translation(request: PlanRequest) -> None:
    """With free goal strains or rotation, d is still a convex combination of the cells when
    the reference origin lies inside the reference triangle: it must lie in the last region."""
    g = request.goal
    if g.d is None or g.is_complete:
        return
    refs = request.vehicle.boundary_reference
    if not shapely.Polygon(refs).buffer(1e-12).contains(shapely.Point(0.0, 0.0)):
        return
    last = request.corridor[-1]
    normals, offsets = last.halfplanes
    over = float((normals @ np.asarray(g.d) - offsets).max())
    if over > 1e-9:
        inside = [r.index for r in request.corridor if float((r.halfplanes[0] @ np.asarray(g.d) - r.halfplanes[1]).max()) <= 0]
        where = f" (it lies in corridor[{inside[0]}])" if inside else " (and in no region)"
        raise BadInput(f"goal.d = ({g.d[0]:.3f}, {g.d[1]:.3f}) is outside the last region corridor[{last.index}] by {over:.3f} m{where}")


def check_endpoints(request: PlanRequest) -> None:
    """The checks every method shares (the linear baseline as the optimal planners): the start
    inside the first region with its clearance (``BadInput`` / ``Infeasible``, as in
    ``check_request``), a complete goal inside some region (the baseline has one phase over the
    whole corridor; the optimal planners want it in the last, ``check_request``)."""
    _check_pose(request.start, "start", request, request.corridor[0])
    if request.goal.is_complete:
        outside = [disks_outside(request.vehicle, request.goal, r.halfplanes) for r in request.corridor]
        if all(outside):
            cell, by = min((o for o in outside if o is not None), key=lambda o: o[1])
            raise BadInput(f"goal: cell {cell} is outside every region of the corridor (by {by:.3f} m at least)")


def check_request(request: PlanRequest) -> None:
    """Raise ``BadInput`` for a start/goal outside its region, ``Infeasible`` for a region or an
    overlap of consecutive regions too narrow for the vehicle with its clearance (m) to the
    walls, or a start/goal within the clearance of the walls."""
    clearance = request.limits.clearance
    need = required_width(request)
    regions = request.corridor
    _check_pose(request.start, "start", request, regions[0])
    if request.goal.is_complete:
        _check_pose(request.goal, "goal", request, regions[-1])
    _check_goal_translation(request)
    v = request.vehicle
    plain = v.lambda_min * v.min_altitude + 2 * (v.cell_radius + clearance)
    if need > plain + 1e-6:
        formula = f"the elbow-angle limits keep it from squeezing to lambda_min = {v.lambda_min:.3f}; with the clearance {clearance:.3f} m"
    else:
        formula = (f"lambda_min h + 2 (r + clearance) = {v.lambda_min:.3f} x {v.min_altitude:.3f} + "
                   f"2 x ({v.cell_radius:.3f} + {clearance:.3f})")
    for reg in regions:
        w = reg.min_width
        if w < need + MIN_SLACK_M:
            raise Infeasible(
                f"corridor[{reg.index}] is {w:.4f} m wide; the vehicle needs at least {need:.4f} m ({formula}); "
                + _slack_words(w - need)
            )
    for a, b in pairwise(regions):
        inter = shapely.Polygon(a.vertices).intersection(shapely.Polygon(b.vertices))
        if inter.is_empty or inter.area <= 0:
            raise Infeasible(f"corridor[{a.index}] and corridor[{b.index}] do not overlap")
        w = polygon_min_width(np.array(inter.exterior.coords[:-1])) if inter.geom_type == "Polygon" else 0.0
        if w < need + MIN_SLACK_M:
            raise Infeasible(
                f"the overlap of corridor[{a.index}] and corridor[{b.index}] is {w:.4f} m wide; the vehicle "
                f"needs at least {need:.4f} m to pass from one to the other ({formula}); " + _slack_words(w - need)
            )


def _slack_words(slack: float) -> str:
    if slack < 0:
        return f"short by {-slack:.4f} m"
    return f"slack {slack:.4f} m, below the {MIN_SLACK_M * 1e3:.0f} mm the planner needs (zero slack admits only one exact shape)"
