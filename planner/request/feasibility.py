"""Checks of the obvious infeasibilities before any solver runs, reported by region with numbers.

A start or goal outside its region is bad input (exit 2); a region or an overlap too narrow
for the vehicle, or a start/goal closer to the walls than the clearance, is infeasible
(exit 3): no plan can exist. A width that exceeds the need by less than ``MIN_SLACK_M`` counts
as too narrow: with zero slack the only admissible shape sits exactly on the strain bound at
one exact orientation, which no solver tolerance can certify.
"""

from __future__ import annotations

import math
from functools import lru_cache
from itertools import pairwise

import numpy as np
import shapely

from planner.constraints import link_directions
from planner.errors import BadInput, Infeasible
from planner.model.corridor import Region, polygon_min_width
from planner.model.kinematics import cell_positions, q_matrix
from planner.model.vehicle import Vehicle
from planner.request.parse import PlanRequest, Pose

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
        for theta in np.linspace(0.0, np.pi, n_axes, endpoint=False):
            verts = _eigen_vertices(theta, links, lambda_min**2, lambda_max**2)
            if verts.size == 0:
                continue  # no admissible shape with this eigen-axis
            c = np.cos(phi - theta) ** 2
            f = c[:, None] / verts[None, :, 0] + (1 - c[:, None]) / verts[None, :, 1]
            g2 = np.maximum(g2, f.max(axis=1))
        with np.errstate(divide="ignore"):
            widths = np.where(g2 > 0, w_t / np.sqrt(g2), np.inf)
        return float(widths.min())

    fine, coarse = bound(axes), bound(max(axes // 2, 1))
    step = np.abs(np.diff(np.concatenate([w_t, w_t[:1]]))).max() / lambda_min  # the direction grid's miss
    return fine - 2 * abs(coarse - fine) - step


def _eigen_vertices(theta: float, binding: list[tuple[np.ndarray, float]], lo: float, hi: float) -> np.ndarray:
    """Vertices (p1, p2) of ``{lo <= p1, p2 <= hi, a_k p1 + b_k p2 >= s_k}`` for eigen-axis
    angle ``theta``, where ``a_k, b_k`` are ``cos^2, sin^2`` of link direction k to the axis."""
    e = np.array([math.cos(theta), math.sin(theta)])
    lines = [(float(np.dot(u, e)) ** 2, 1.0 - float(np.dot(u, e)) ** 2, s) for u, s in binding]
    edges = [(1.0, 0.0, lo), (1.0, 0.0, hi), (0.0, 1.0, lo), (0.0, 1.0, hi)] + lines
    pts = []
    for i in range(len(edges)):
        for j in range(i + 1, len(edges)):
            a1, b1, c1 = edges[i]
            a2, b2, c2 = edges[j]
            det = a1 * b2 - a2 * b1
            if abs(det) < 1e-12:
                continue
            pts.append(((c1 * b2 - c2 * b1) / det, (a1 * c2 - a2 * c1) / det))
    if not pts:
        return np.zeros((0, 2))
    p = np.array(pts)
    tol = 1e-12 * hi
    ok = (p[:, 0] >= lo - tol) & (p[:, 0] <= hi + tol) & (p[:, 1] >= lo - tol) & (p[:, 1] <= hi + tol)
    for a, b, s in lines:
        ok &= a * p[:, 0] + b * p[:, 1] >= s - tol
    return np.clip(p[ok], lo, hi)


def required_width(request: PlanRequest, clearance: float | None = None) -> float:
    """The narrowest width (m) of the vehicle with its clearance: ``narrowest_width``."""
    c = request.limits.clearance if clearance is None else clearance
    return narrowest_width(request.vehicle, c)


def _disks_outside(pose: Pose, request: PlanRequest, region: Region, inset: float) -> tuple[int, float] | None:
    """(cell id, overshoot m) of the cell whose disk, grown by ``inset``, leaves ``region``
    most, or None."""
    v = request.vehicle
    m = q_matrix(pose.lambda1, pose.lambda2, pose.sigma_r, pose.sigma_d)
    dx, dy = pose.translation()
    pts = cell_positions(m, np.array(dx), np.array(dy), v.reference)
    normals, offsets = region.halfplanes
    over = (pts @ normals.T) - offsets + v.cell_radius + inset  # (N, E)
    worst = over.max(axis=1)
    k = int(np.argmax(worst))
    return (v.cells[k].id, float(worst[k])) if worst[k] > 1e-9 else None


def _check_pose(pose: Pose, name: str, request: PlanRequest, region: Region) -> None:
    out = _disks_outside(pose, request, region, 0.0)
    if out:
        raise BadInput(f"{name}: cell {out[0]} is outside corridor[{region.index}] by {out[1]:.3f} m")
    c = request.limits.clearance
    out = _disks_outside(pose, request, region, c)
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
        outside = [_disks_outside(request.goal, request, r, 0.0) for r in request.corridor]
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
