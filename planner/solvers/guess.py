"""Initial guess: a geometric path through the corridor, timed close to the limits.

Waypoints: the start, one pose per phase boundary (a shape that fits the overlap of the two
regions — the least squeeze, then the rotation nearest the previous waypoint's — centred in
the overlap) and the goal (free coordinates taken from the last waypoint). Between waypoints
the four shape coordinates are interpolated linearly and the centroid of the boundary cells
moves straight. The path is then timed by a 1-D time-optimal profile (forward and backward
passes on the squared path speed) under the cell speed and acceleration limits and the
elbow-rate bound the convex transcription uses, so the guess's phase durations and its
velocities at phase boundaries are close to what the optimizer will find.
"""

from __future__ import annotations

import math
from itertools import pairwise

import numpy as np
import shapely

from planner.constraints import link_directions
from planner.model.kinematics import q_matrix
from planner.model.vehicle import Vehicle
from planner.request.parse import PlanRequest
from planner.solvers.baseline import completed_goal
from planner.solvers.spline import PhaseSplines, SampledChannels, resample_phases


def fitting_shape(vehicle: Vehicle, region: np.ndarray, sigma_r0: float, clearance: float) -> np.ndarray:
    """(lambda1, lambda2, sigma_r, sigma_d) of a shape whose disks (with ``clearance``, m) fit
    the convex polygon ``region`` (``fit_shape``); the reference shape when none fits."""
    shape = fit_shape(vehicle, region, sigma_r0, clearance)
    return shape if shape is not None else np.array([1.0, 1.0, sigma_r0, 0.0])


def fit_shape(vehicle: Vehicle, region: np.ndarray, sigma_r0: float, clearance: float) -> np.ndarray | None:
    """(lambda1, lambda2, sigma_r, sigma_d) of a shape whose disks (with ``clearance``, m) fit
    the convex polygon ``region`` in every edge direction: the least squeeze (one strain below
    1, across an edge normal or up to 30 degrees from it), and among shapes with that squeeze
    the rotation nearest ``sigma_r0`` (rad). Elbow-angle limits are respected; None when no
    shape found fits (on the grid of candidates, then by local searches)."""
    lim = vehicle.limits
    lo = vehicle.lambda_min
    edges = np.roll(region, -1, axis=0) - region
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1) / np.linalg.norm(edges, axis=1, keepdims=True)
    widths = np.ptp(region @ normals.T, axis=0)
    pad = 2 * (vehicle.cell_radius + clearance)
    refs = vehicle.boundary_reference
    # elbow limits as stretch bounds of the link directions that a squeeze in
    # [lambda_min, 1] can violate (the others are pruned, as in the transcriptions)
    dirs = [d for d in link_directions(vehicle, lim.elbow_min, lim.elbow_max, lim.lambda_max)
            if d.stretch_min * 1.02 > lo or d.stretch_max < 1.0]
    link_vecs = np.array([d.u for d in dirs]).reshape(-1, 2)
    dmin = np.array([d.stretch_min * 1.02 for d in dirs])
    dmax = np.array([d.stretch_max for d in dirs])
    offsets = np.linspace(-math.pi / 2, math.pi / 2, 37)
    rotations = sigma_r0 + offsets[np.argsort(np.abs(offsets), kind="stable")]  # nearest first
    # squeeze axes: across each edge and turned from it by up to 30 degrees
    angles = (np.arctan2(normals[:, 1], normals[:, 0])[:, None] + np.radians(np.arange(-30, 31, 5))[None, :]).ravel()
    levels = np.linspace(1.0, lo * 1.02, 25)
    # candidates level by level (least squeeze first); within a level nearest rotation, then axis
    rot = np.repeat(rotations, len(angles))
    axis = np.tile(angles, len(rotations))

    def excess(lam: np.ndarray, rot: np.ndarray, axis: np.ndarray) -> np.ndarray:
        """Largest violation (m) of the fit and of the elbow limits, per candidate; <= 0 fits."""
        m = q_matrix(lam, np.ones_like(lam), rot, axis - rot)  # squeezed across the axis
        return _violation(*_projections(m.m11, m.m12, m.m21, m.m22))

    def _projections(m11, m12, m21, m22):
        """Projections (R, C, E) of the reference points on the edge normals and the link
        vectors (C, D, 2) under the candidates' matrices."""
        # reference points first: the spread over them is an elementwise max/min of contiguous
        # (C, E) slices (the same values as over a middle axis, several times faster)
        px = refs[:, 0:1] * m11[None, :] + refs[:, 1:2] * m12[None, :]  # (R, C)
        py = refs[:, 0:1] * m21[None, :] + refs[:, 1:2] * m22[None, :]
        proj = px[:, :, None] * normals[:, 0] + py[:, :, None] * normals[:, 1]  # (R, C, E)
        lx = m11[:, None] * link_vecs[:, 0] + m12[:, None] * link_vecs[:, 1]  # (C, D)
        ly = m21[:, None] * link_vecs[:, 0] + m22[:, None] * link_vecs[:, 1]
        return proj, lx, ly

    def _violation(proj, lx, ly):
        over = (proj.max(axis=0) - proj.min(axis=0) + pad - (widths - 0.005)).max(axis=1)
        dist = np.hypot(lx, ly)
        elbow = np.maximum(dmin - dist, dist - dmax).max(axis=1, initial=-np.inf)
        return np.maximum(over, elbow)

    # the candidates' matrices are affine in the squeeze (lambda2 = 1): Q = Q0 + level Q1, so
    # each level's projections are a multiply-add of two computed once
    zero, one = q_matrix(np.zeros(len(rot)), np.ones(len(rot)), rot, axis - rot), q_matrix(np.ones(len(rot)), np.ones(len(rot)), rot, axis - rot)
    base = _projections(zero.m11, zero.m12, zero.m21, zero.m22)
    slope = tuple(b1 - b0 for b0, b1 in zip(base, _projections(one.m11, one.m12, one.m21, one.m22), strict=True))

    last: tuple[float, np.ndarray] | None = None
    for level in levels:
        e = _violation(*(b + level * d for b, d in zip(base, slope, strict=True)))
        ok = np.flatnonzero(e <= 0)
        if len(ok):
            k = ok[0]
            return np.array([level, 1.0, rot[k], axis[k] - rot[k]])
        last = (level, e)
    # nothing on the grid: local searches (tight fits need the squeeze, rotation and axis finer
    # than the grid) from the least violating candidates of the last level, nearest rotation first
    from scipy.optimize import minimize

    floor = lo * 1.001

    def cost(x: np.ndarray) -> float:
        lam = min(max(x[0], floor), 1.0)
        return float(excess(np.array([lam]), np.array([x[1]]), np.array([x[2]]))[0]) + 10 * abs(x[0] - lam)

    assert last is not None, "levels is never empty"
    level, e = last
    near = np.flatnonzero(e <= e.min() + 0.05 * max(float(np.max(widths)), 1.0))[:5]  # candidate order: nearest rotation first
    for k in near:
        res = minimize(cost, np.array([level, rot[k], axis[k]]), method="Nelder-Mead",
                       options={"xatol": 1e-6, "fatol": 1e-8, "maxfev": 600})
        if cost(res.x) <= 0:
            lam = min(max(res.x[0], floor), 1.0)
            return np.array([lam, 1.0, res.x[1], res.x[2] - res.x[1]])
    return None


def _box_center(shape: np.ndarray, refs: np.ndarray) -> np.ndarray:
    m = q_matrix(*shape)
    pts = np.array([m.apply(*a) for a in refs])
    return (pts.min(axis=0) + pts.max(axis=0)) / 2


def waypoints(request: PlanRequest) -> np.ndarray:
    """(P + 1, 6) coordinates at the start, the phase boundaries and the goal."""
    v = request.vehicle
    refs = v.boundary_reference
    clearance = request.limits.clearance
    q0 = request.start.vector()
    out = [q0]
    polys = [shapely.Polygon(r.vertices) for r in request.corridor]
    fitted: dict[tuple[bytes, float], np.ndarray] = {}  # a fit depends on the overlap's shape, not where it is
    for a, b in pairwise(polys):
        inter = a.intersection(b)
        overlap = np.array(inter.exterior.coords[:-1])
        local = np.round(overlap - overlap.min(axis=0), 9)
        first = min(range(len(local)), key=lambda k: tuple(local[k]))  # the same start vertex wherever shapely starts
        overlap, local = np.roll(overlap, -first, axis=0), np.roll(local, -first, axis=0)
        key = (local.tobytes(), float(out[-1][2]))
        if key not in fitted:  # a doorway's two overlaps (room and doorway, doorway and room) are one shape
            fitted[key] = fitting_shape(v, overlap, out[-1][2], clearance)
        shape = fitted[key]
        centre = np.array(inter.centroid.coords[0])
        out.append(np.array([*shape, *(centre - _box_center(shape, refs))]))
    g = request.goal
    last = out[-1]
    qf = completed_goal(request.start, g)
    for k, given in ((2, g.sigma_r is not None), (3, g.sigma_d is not None)):
        if not given:
            qf[k] = last[k]
    if g.lambda1 is None:
        qf[0:2] = last[0:2]
        qf[3] = last[3]
    if g.d is None:
        centre = np.array(polys[-1].centroid.coords[0])
        qf[4:6] = centre - _box_center(qf[:4], refs)
    out.append(qf)
    return np.array(out)


def path_channels(way: np.ndarray, vehicle: Vehicle, per_phase: int) -> tuple[np.ndarray, np.ndarray]:
    """Path parameter U in [0, P] (phase p on [p, p + 1]) and (M, 6) channels along it."""
    centroid = vehicle.boundary_reference.mean(axis=0)
    U, X = [], []
    for p in range(len(way) - 1):
        qa, qb = way[p], way[p + 1]
        ca = np.array(q_matrix(*qa[:4]).apply(*centroid)) + qa[4:6]
        cb = np.array(q_matrix(*qb[:4]).apply(*centroid)) + qb[4:6]
        u = np.linspace(0.0, 1.0, per_phase + 1)[: None if p == len(way) - 2 else -1]
        shape = qa[:4][None, :] + u[:, None] * (qb[:4] - qa[:4])[None, :]
        m = q_matrix(shape[:, 0], shape[:, 1], shape[:, 2], shape[:, 3])
        c = ca[None, :] + u[:, None] * (cb - ca)[None, :]
        mc = np.column_stack(m.apply(*centroid))
        X.append(np.column_stack([*m, c - mc]))
        U.append(p + u)
    return np.concatenate(U), np.vstack(X)


def time_optimal_profile(U: np.ndarray, X: np.ndarray, vehicle: Vehicle, rate_limit: float
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times s, path speed, dX/dU) along the path for the fastest rest-to-rest traversal under the boundary
    cells' speed and acceleration limits (a conservative split of the acceleration into its
    tangential and normal parts) and ``|alpha'| + |beta'| <= rate_limit``."""
    lim = vehicle.limits
    refs = vehicle.boundary_reference
    dX = np.gradient(X, U, axis=0)
    ddX = np.gradient(dX, U, axis=0)

    def cells(Y: np.ndarray) -> np.ndarray:  # (M, 3) norms of the boundary cells' images
        px = Y[:, None, 0] * refs[:, 0] + Y[:, None, 1] * refs[:, 1] + Y[:, None, 4]
        py = Y[:, None, 2] * refs[:, 0] + Y[:, None, 3] * refs[:, 1] + Y[:, None, 5]
        return np.hypot(px, py)

    sp1, sp2 = cells(dX), cells(ddX)
    spectral = 0.5 * (np.hypot(dX[:, 0] + dX[:, 3], dX[:, 2] - dX[:, 1]) + np.hypot(dX[:, 0] - dX[:, 3], dX[:, 1] + dX[:, 2]))
    eps = 1e-9
    xmax = np.minimum((lim.v_max / np.maximum(sp1.max(axis=1), eps)) ** 2, lim.a_max / np.maximum(sp2.max(axis=1), eps))
    xmax = np.minimum(xmax, (rate_limit / np.maximum(spectral, eps)) ** 2)

    # the passes below are sequential: plain floats per point (the same IEEE operations as
    # numpy's on the three cells, without an array per step)
    a_max = float(lim.a_max)
    rows = [(tuple(map(float, s2)), tuple(max(float(v), eps) for v in s1)) for s1, s2 in zip(sp1, sp2, strict=True)]

    def accel(j: int, x: float) -> float:
        s2, s1 = rows[j]
        return min(max(a_max - b * x, 0.0) / c for b, c in zip(s2, s1, strict=True))

    n = len(U)
    fwd = np.zeros(n)
    for j in range(n - 1):
        du = U[j + 1] - U[j]
        fwd[j + 1] = min(xmax[j + 1], fwd[j] + 2 * du * accel(j, fwd[j]))
    x = fwd.copy()
    x[-1] = 0.0
    for j in range(n - 2, -1, -1):
        du = U[j + 1] - U[j]
        x[j] = min(x[j], x[j + 1] + 2 * du * accel(j + 1, x[j + 1]))
    speed = np.sqrt(np.maximum(x, 0.0))
    dt = 2 * np.diff(U) / np.maximum(speed[:-1] + speed[1:], eps)
    return np.concatenate([[0.0], np.cumsum(dt)]), speed, dX


def initial_guess(request: PlanRequest, segments: int, rate_limit: float, per_phase: int = 80, slowdown: float = 1.05) -> PhaseSplines:
    """The guess on the phase grid: waypoints, straight path, time-optimal timing (slowed by
    ``slowdown``), resampled at the knots of ``segments`` segments per phase."""
    way = waypoints(request)
    U, X = path_channels(way, request.vehicle, per_phase)
    t, speed, dX = time_optimal_profile(U, X, request.vehicle, rate_limit)
    t = t * slowdown
    xd = dX * (speed / slowdown)[:, None]
    P = len(way) - 1
    bounds = np.interp(np.arange(P + 1), U, t)
    T = np.maximum(np.diff(bounds), 0.05 * segments)
    path = SampledChannels(t, X, xd)
    return resample_phases(path, T, segments, phase_starts=bounds[:-1])
