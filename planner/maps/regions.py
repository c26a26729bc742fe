"""From an occupancy grid to a corridor: a route on the grid, then convex free regions along it.

1. **Route.** Dijkstra (``scipy.sparse.csgraph``) over the 8-connected free pixels from the
   start's pixel to the goal's, each step costing its length, times up to 3 as the pixel's
   clearance (distance to the nearest blocked pixel, ``scipy.ndimage``) falls from ``w_min``
   to ``w_min / 2`` and times ``squeeze_penalty`` below half the vehicle's minimum width ``w_min`` (``planner.request.feasibility.narrowest_width``: every
   admissible shape with its disks and clearance). The route's narrowest point is its
   bottleneck; when it is narrower than ``w_min`` there is no corridor (``Infeasible``, naming
   the gap's width and coordinates).
2. **Regions** (``grow_region``), in the spirit of IRIS with a point instead of an ellipse:
   from a seed, every blocked pixel square near it, nearest first, that the planes so far do
   not already exclude adds the half-plane through its point closest to the seed, facing the
   seed. The map's border is a blocked wall too. The result is convex, contains the seed, and
   holds no blocked pixel square, exactly (no contour approximation). Each plane is at least
   the seed's clearance away from the seed.
3. **Chain.** The first seed is the start. Each next region starts at the farthest route point
   that lies ``w_min / 2`` inside the current region, moved back along the route by
   ``overlap_length_m`` over points inside too, and (``segment_seeds``) grows from the longest
   straight chord along the route from there that keeps ``w_min / 2`` from the blocked pixels,
   until a region holds the goal (then the goal's own region is added when it overlaps
   enough); a region whose neighbours already overlap by ``w_min`` is dropped. A seed's
   clearance is at least ``w_min / 2``, so consecutive regions share a disk of diameter
   ``w_min``: their overlap is at least the vehicle's minimum width (checked,
   ``polygon_min_width``).

4. **Ends and passages.** With the start's (and a complete goal's) cells, the first (last)
   region is grown around them when the one grown from the translation cuts a disk
   (``planner.maps.footprint``); at each narrow place of the route a region through the
   passage's whole width replaces the regions it makes redundant (``planner.maps.passages``).

Everywhere the width used is ``w_min`` plus the 1 mm slack the planner's own check demands
(``planner.request.feasibility.MIN_SLACK_M``). Units: m. Only the pixels within ``reach_m`` of a seed
are considered for its region, and the region stays within that box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from planner.errors import BadInput, Infeasible
from planner.maps.occupancy import OccupancyGrid
from planner.model.corridor import corridor_tables, polygon_min_width
from planner.model.vehicle import Vehicle


@dataclass(frozen=True)
class RegionSettings:
    """``squeeze_penalty``: cost factor of route steps with less than ``w_min / 2`` clearance;
    ``prefer_clearance``: how much more a step costs as its clearance falls from ``w_min`` to
    ``w_min / 2`` (0: the shortest path among the steps with ``w_min / 2`` of clearance);
    ``reach_m``: pixels farther from a seed are not looked at; ``max_regions``: bound on the
    chain; ``max_vertices``: a region with more edges is refused (the planner's bound);
    ``prune``: drop regions whose neighbours overlap by ``w_min`` anyway."""

    segment_seeds: bool = True  # grow each region from a straight stretch of the route, not from one point
    overlap_length_m: float = 0.0  # consecutive regions share this much of the route (m; e.g. the vehicle's length)
    squeeze_penalty: float = 100.0
    avoid_penalty: float = 20.0  # cost factor near a route the planner failed on (the next best route goes elsewhere)
    prefer_clearance: float = 2.0  # extra cost factor of a step with clearance w_min / 2 (0 at w_min and beyond)
    reach_m: float = 12.0
    max_regions: int = 64
    max_vertices: int = 64
    prune: bool = True
    passages: bool = True  # a region through each narrow place of the route (planner.maps.passages)
    passage_below: float = 0.75  # a narrow place: a local minimum of the route's clearance below this times w_min
    passage_spacing_m: float = 1.5  # narrow places at least this far apart along the route (m; e.g. the vehicle's length)


@dataclass(frozen=True)
class MapCorridor:
    """The regions (each (V, 2) vertices, counter-clockwise), the route (K, 2) (m), the
    route's bottleneck (width m, at (x, y)), ``w_min`` (m) and the widths of the overlaps."""

    regions: tuple[np.ndarray, ...]
    route: np.ndarray
    bottleneck: tuple[float, tuple[float, float]]
    w_min: float
    overlaps: tuple[float, ...] = field(default=())

    def to_tables(self) -> list[dict[str, list[list[float]]]]:
        """The corridor as request tables (``[[corridor]] vertices``)."""
        return corridor_tables(self.regions)


def settings_for(vehicle: Vehicle, clearance: float | None = None) -> RegionSettings:
    """Region settings for ``vehicle``: regions grown from straight stretches of the route, and
    consecutive regions sharing half the vehicle's length of it (its largest distance between
    two cells plus a disk with the clearance on each side). Measured on bench/map_bench.py's 27
    connected pairs (5 s limit): point seeds, whose overlaps are a disk of the minimum width,
    left slivers the convex planner stalled in (3 of 27 failed at 10 s); stretches sharing 0,
    0.6, 0.75, 1.0 and 1.4 m of route: 26, 27, 27, 27 and 26 planned."""
    ref = vehicle.reference
    pad = vehicle.cell_radius + (vehicle.limits.clearance if clearance is None else clearance)
    extent = float(np.max(np.linalg.norm(ref[:, None] - ref[None], axis=-1))) if len(ref) > 1 else 0.0
    return RegionSettings(overlap_length_m=0.5 * (extent + 2 * pad), passage_spacing_m=extent + 2 * pad)


def clearance_map(grid: OccupancyGrid) -> np.ndarray:
    """(H, W) distance (m) from each pixel centre to the nearest blocked pixel's square (the
    map's border counts as blocked); 0 on blocked pixels."""
    from scipy import ndimage

    free = np.pad(~grid.occupied, 1, constant_values=False)
    dist = ndimage.distance_transform_edt(free)[1:-1, 1:-1]
    # centre-to-centre pixels -> centre to the blocked square's nearest edge (half a pixel less)
    return np.maximum(0.0, (dist - 0.5) * grid.resolution)


def route(grid: OccupancyGrid, clearance: np.ndarray, start: tuple[float, float], goal: tuple[float, float], w_min: float,
          settings: RegionSettings = RegionSettings(), avoid: tuple[np.ndarray, ...] = ()
          ) -> tuple[np.ndarray, tuple[float, tuple[float, float]]]:
    """The route's pixel centres (K, 2) (m) and its bottleneck (clearance x 2 m, at (x, y)).
    Steps within ``w_min`` of a route in ``avoid`` cost ``settings.avoid_penalty`` times more
    (the next best route, when the planner failed on those)."""
    from scipy.sparse.csgraph import dijkstra

    from planner.maps.poses import point_problem

    h, w = grid.shape
    for name, (x, y) in (("start", start), ("goal", goal)):
        why = point_problem(grid, x, y)
        if why is not None:
            raise BadInput(f"{name}.d ({x:.3f}, {y:.3f}): {why}")
    free = ~grid.occupied
    n = int(free.sum())
    idx = np.full((h, w), -1, dtype=np.int32 if n < 2**31 else np.int64)
    idx[free] = np.arange(n, dtype=idx.dtype)
    # full cost beyond w_min of clearance (room to turn), up to 2x down to w_min / 2, squeeze_penalty below
    penalty = np.clip((w_min - clearance) / w_min, 0.0, 1.0)
    penalty *= settings.prefer_clearance
    penalty += 1.0
    penalty[clearance < w_min / 2] = settings.squeeze_penalty
    if avoid:
        from scipy import ndimage

        on_route = np.zeros((h, w), dtype=bool)
        for pts in avoid:
            c = np.floor((pts[:, 0] - grid.origin[0]) / grid.resolution).astype(int)
            r = h - 1 - np.floor((pts[:, 1] - grid.origin[1]) / grid.resolution).astype(int)
            ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            on_route[r[ok], c[ok]] = True
        near = ndimage.distance_transform_edt(~on_route) * grid.resolution < w_min
        penalty[near] *= settings.avoid_penalty
        del near, on_route
    graph = _step_graph(free, idx, penalty, grid.resolution)
    del penalty
    sr, sc = grid.pixel(*start)
    gr, gc = grid.pixel(*goal)
    s, g = int(idx[sr, sc]), int(idx[gr, gc])
    del idx
    dist, pred = dijkstra(graph, directed=False, indices=s, return_predecessors=True)
    del graph
    if not math.isfinite(dist[g]):
        raise Infeasible(f"map {grid.source}: the goal ({goal[0]:.2f}, {goal[1]:.2f}) is not reachable from the start "
                         f"({start[0]:.2f}, {start[1]:.2f}) through free pixels")
    chain = [g]
    while chain[-1] != s:
        chain.append(int(pred[chain[-1]]))
    chain.reverse()
    flat_rows, flat_cols = np.nonzero(free)  # the order of idx
    pr, pc = flat_rows[chain], flat_cols[chain]
    pts = grid.center(pr, pc)
    cl = clearance[pr, pc]
    # the bottleneck away from the ends (the vehicle's own start and goal poses are checked elsewhere)
    inner = slice(1, -1) if len(cl) > 2 else slice(None)
    k = int(np.argmin(cl[inner])) + (1 if len(cl) > 2 else 0)
    return pts, (2.0 * float(cl[k]), (float(pts[k, 0]), float(pts[k, 1])))


STEPS = ((0, 1), (1, 0), (1, 1), (1, -1))  # each pixel's steps to later pixels (row-major), one per neighbour pair


def _step_graph(free: np.ndarray, idx: np.ndarray, penalty: np.ndarray, resolution: float) -> Any:
    """The (N, N) CSR matrix of the steps between 8-connected free pixels (N of them, numbered
    ``idx`` in row-major order), each from the earlier pixel to the later one, costing its
    length (m) times the mean ``penalty`` of its two pixels; within a row in ``STEPS`` order (the
    matrix a COO of the steps per direction would give), built in place: about 52 bytes per
    pixel, no COO copy."""
    from scipy.sparse import csr_matrix

    h, w = free.shape
    n = int(free.sum())
    has = []
    for dr, dc in STEPS:
        here = (slice(0, h - dr), slice(max(0, -dc), w - max(0, dc)))
        there = (slice(dr, h), slice(max(0, dc), w + min(0, dc)))
        mask = np.zeros((h, w), dtype=bool)
        mask[here] = free[here] & free[there]
        has.append(mask[free])  # (N,): the pixel has this step
        del mask
    counts = np.zeros(n, dtype=np.int8)
    for m in has:
        counts += m
    itype = np.int32 if 4 * n < 2**31 else np.int64
    indptr = np.zeros(n + 1, dtype=itype)
    np.cumsum(counts, out=indptr[1:])
    del counts
    nnz = int(indptr[-1])
    indices = np.empty(nnz, dtype=itype)
    data = np.empty(nnz, dtype=float)
    slot = indptr[:-1].copy()  # the next free place of each row
    for (dr, dc), m in zip(STEPS, has, strict=True):
        here = (slice(0, h - dr), slice(max(0, -dc), w - max(0, dc)))
        there = (slice(dr, h), slice(max(0, dc), w + min(0, dc)))
        ok = free[here] & free[there]
        pos = slot[m]
        indices[pos] = idx[there][ok]
        cost = penalty[here][ok]
        cost += penalty[there][ok]
        cost *= math.hypot(dr, dc) * resolution * 0.5
        data[pos] = cost
        slot[m] += 1
        del ok, pos, cost
    del slot, has
    return csr_matrix((data, indices, indptr), shape=(n, n))


def blocked_squares(grid: OccupancyGrid) -> np.ndarray:
    """(K, 2) centres (m) of the blocked pixels with a free 8-neighbour (the others are behind them)."""
    from scipy import ndimage

    occ = grid.occupied
    near_free = ndimage.binary_dilation(~occ, structure=np.ones((3, 3), bool))
    r, c = np.nonzero(occ & near_free)
    return grid.center(r, c)


def _on_segment(a: np.ndarray, b: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The points of segment [a, b] nearest each row of ``q`` (K, 2)."""
    d = b - a
    dd = float(d @ d)
    if dd <= 1e-24:
        return np.broadcast_to(a, q.shape).copy()
    t = np.clip((q - a) @ d / dd, 0.0, 1.0)
    return a + t[:, None] * d


def grow_region(seed: tuple[float, float], squares: np.ndarray, half: float, bbox: tuple[float, float, float, float],
                reach_m: float = 12.0, seed_end: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Half-planes (A (m, 2), b (m,)), ``A x <= b``, of a convex region around ``seed`` (or the
    segment from ``seed`` to ``seed_end``) that excludes every axis-aligned square (centres
    ``squares``, half side ``half``) and stays in ``bbox`` (x0, y0, x1, y1) and within
    ``reach_m`` of the seed along each axis (the squares looked at). Each plane passes through
    a square's point nearest the seed and faces the seed's nearest point: the region holds the
    whole seed segment, every point of it at least its clearance from every plane."""
    c = np.asarray(seed, dtype=float)
    e = c if seed_end is None else np.asarray(seed_end, dtype=float)
    lo_c, hi_c = np.minimum(c, e), np.maximum(c, e)
    # the map, and the box of the pixels looked at: beyond ``reach_m`` nothing is known to be free
    x0, y0 = max(bbox[0], lo_c[0] - reach_m), max(bbox[1], lo_c[1] - reach_m)
    x1, y1 = min(bbox[2], hi_c[0] + reach_m), min(bbox[3], hi_c[1] + reach_m)
    planes_a = [np.array([-1.0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, -1.0]), np.array([0.0, 1.0])]
    planes_b = [-x0, x1, -y0, y1]
    near = squares[np.all((squares >= np.array([x0, y0]) - half) & (squares <= np.array([x1, y1]) + half), axis=1)]
    if len(near):
        # nearest points of square and segment by alternating projections (exact for a point
        # seed; a few rounds are within a small fraction of a pixel for a segment)
        p = _on_segment(c, e, near)
        for _ in range(4):
            closest = np.clip(p, near - half, near + half)
            p = _on_segment(c, e, closest)
        closest = np.clip(p, near - half, near + half)
        gap = np.linalg.norm(closest - p, axis=1)
        if gap.min() <= 1e-12:
            raise BadInput(f"region seed ({c[0]:.3f}, {c[1]:.3f}): inside a blocked pixel")
        order = np.argsort(gap, kind="stable")
        alive = np.ones(len(near), dtype=bool)
        for i in order:
            if not alive[i]:
                continue
            n = (closest[i] - p[i]) / gap[i]
            # through the square's corner farthest toward the seed: the whole square is beyond
            # (for a point seed this is its nearest point)
            b = float(n @ near[i]) - half * (abs(n[0]) + abs(n[1]))
            if max(float(n @ c), float(n @ e)) >= b:
                raise BadInput(f"region seed segment ({c[0]:.3f}, {c[1]:.3f})-({e[0]:.3f}, {e[1]:.3f}): "
                               f"touches the blocked pixel at ({near[i][0]:.3f}, {near[i][1]:.3f})")
            planes_a.append(n)
            planes_b.append(b)
            # a square lies beyond the plane when its corner nearest the seed side does
            alive &= near @ n - half * (abs(n[0]) + abs(n[1])) < b - 1e-12
    return np.array(planes_a), np.array(planes_b)


def polygon_of(a: np.ndarray, b: np.ndarray, inside: tuple[float, float]) -> np.ndarray:
    """Counter-clockwise vertices (V, 2) of ``{x: A x <= b}`` (bounded) around an inside point."""
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    hs = HalfspaceIntersection(np.hstack([a, -b[:, None]]), np.asarray(inside, dtype=float))
    pts = hs.intersections
    hull = ConvexHull(pts)
    return pts[hull.vertices]  # scipy orders 2-D hull vertices counter-clockwise


def _inside_all(poly: np.ndarray, pts: np.ndarray, margin: float) -> np.ndarray:
    """(K,) whether each of ``pts`` (K, 2) is at least ``margin`` (m) inside the convex
    counter-clockwise polygon ``poly``."""
    if len(pts) == 0:
        return np.zeros(0, dtype=bool)
    e = np.roll(poly, -1, axis=0) - poly
    outward = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.linalg.norm(e, axis=1)[:, None]
    dist = np.einsum("ej,kej->ke", outward, pts[:, None, :] - poly[None])
    return np.all(dist <= -margin + 1e-12, axis=1)


def _inside(poly: np.ndarray, p: np.ndarray, margin: float) -> bool:
    """``p`` at least ``margin`` (m) inside the convex counter-clockwise polygon ``poly``."""
    e = np.roll(poly, -1, axis=0) - poly
    outward = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.linalg.norm(e, axis=1)[:, None]
    return bool(np.all(np.einsum("ij,ij->i", outward, p - poly) <= -margin + 1e-12))


def corridor_from_map(grid: OccupancyGrid, start: tuple[float, float], goal: tuple[float, float], w_min: float,
                      settings: RegionSettings = RegionSettings(), avoid: tuple[np.ndarray, ...] = (),
                      ends: Any = None) -> MapCorridor:
    """Regions from ``start`` to ``goal`` (translations, m) for a vehicle of minimum width
    ``w_min`` (m); ``Infeasible`` when the route squeezes below ``w_min`` (naming where).
    ``avoid``: earlier routes, to be kept away from (``route``). ``ends``: the start's and a
    complete goal's cells (``planner.maps.footprint.EndCells``): the first and last regions
    are grown around them when the ones grown from the translations cut a cell's disk."""
    if not w_min > 0:
        raise BadInput(f"minimum width: must be > 0 m, got {w_min}")
    from planner.constraints import MIN_SLACK_M

    need = w_min + MIN_SLACK_M  # the planner refuses regions and overlaps narrower (feasibility.check_request)
    clearance = clearance_map(grid)
    path, (gap, at) = route(grid, clearance, start, goal, need, settings, avoid)
    if gap < need:
        raise Infeasible(f"map {grid.source}: the best route's narrowest gap is {gap:.3f} m wide at ({at[0]:.2f}, {at[1]:.2f}), "
                         f"the vehicle needs {need:.3f} m (its narrowest shape with its disks and clearance)")
    squares = blocked_squares(grid)
    half = grid.resolution / 2
    bbox = grid.extent
    regions: list[np.ndarray] = []
    seed_k = 0
    goal_p = np.asarray(goal, dtype=float)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])  # route length (m)
    while True:
        if len(regions) >= settings.max_regions:
            raise Infeasible(f"map {grid.source}: more than {settings.max_regions} regions along the route")
        seed = path[seed_k]
        end = None
        if settings.segment_seeds and regions:  # the first region is the start's own, as large as its surroundings allow
            j = _straight_stretch(grid, clearance, path, seed_k, need / 2, settings.reach_m)
            end = (float(path[j][0]), float(path[j][1])) if j > seed_k else None
        a, b = grow_region((float(seed[0]), float(seed[1])), squares, half, bbox, settings.reach_m, seed_end=end)
        poly = polygon_of(a, b, (float(seed[0]), float(seed[1])))
        if len(poly) > settings.max_vertices:
            raise Infeasible(f"map {grid.source}: the region around ({seed[0]:.2f}, {seed[1]:.2f}) has {len(poly)} edges "
                             f"(limit {settings.max_vertices})")
        if not regions and ends is not None:
            poly = _fit_end(poly, ends.start, ends.pad, seed, squares, half, bbox, settings)
        regions.append(poly)
        if _inside(poly, goal_p, need / 2):
            break
        # the farthest route point w_min / 2 inside this region, beyond the current seed; then
        # back along the route by the overlap length, over points that are inside too
        ins = _inside_all(poly, path[seed_k + 1:], need / 2)
        nxt = seed_k + 1 + int(np.flatnonzero(ins)[-1]) if ins.any() else seed_k + 1
        if nxt >= len(path):
            break
        back = nxt
        while (back - 1 > seed_k and along[nxt] - along[back - 1] <= settings.overlap_length_m
               and ins[back - 1 - (seed_k + 1)]):
            back -= 1
        # at least half of the way to ``nxt`` is progress (a narrow channel keeps few route points
        # w_min / 2 inside a region: backing off fully there made regions by the dozen)
        seed_k = max(back, seed_k + (nxt - seed_k + 1) // 2)
    # the goal's own region (as large as the goal's surroundings allow), when the last one is not it
    a, b = grow_region((float(goal_p[0]), float(goal_p[1])), squares, half, bbox, settings.reach_m)
    goal_poly = polygon_of(a, b, (float(goal_p[0]), float(goal_p[1])))
    if ends is not None:
        goal_poly = _fit_end(goal_poly, ends.goal, ends.pad, goal_p, squares, half, bbox, settings)
    if _overlap_width(regions[-1], goal_poly) >= need and not _same(regions[-1], goal_poly):
        regions.append(goal_poly)
    if settings.passages:
        regions = _with_passages(grid, clearance, squares, path, along, regions, need, settings)
    if settings.prune:
        regions = _pruned(regions, need)
    overlaps = tuple(_overlap_width(p, q) for p, q in zip(regions, regions[1:], strict=False))
    return MapCorridor(tuple(regions), path, (gap, at), w_min, overlaps)


def _fit_end(poly: np.ndarray, cells: np.ndarray | None, pad: float, point: np.ndarray, squares: np.ndarray, half: float,
             bbox: tuple[float, float, float, float], settings: RegionSettings) -> np.ndarray:
    """``poly``, or the region grown around ``cells`` and ``point`` (``planner.maps.footprint``)
    when the cells' disks of radius ``pad`` (m) do not fit in ``poly`` but do in that one."""
    from planner.maps.footprint import disks_inside, grow_around

    if cells is None or disks_inside(poly, cells, pad):
        return poly
    pts = np.vstack([cells, np.asarray(point, dtype=float)[None]])
    found = grow_around(pts, squares, half, bbox, settings.reach_m)
    if found is None:
        return poly
    inside = pts.mean(axis=0)
    alt = polygon_of(found[0], found[1], (float(inside[0]), float(inside[1])))
    return alt if len(alt) <= settings.max_vertices and disks_inside(alt, cells, pad) else poly


def _with_passages(grid: OccupancyGrid, clearance: np.ndarray, squares: np.ndarray, path: np.ndarray, along: np.ndarray,
                   regions: list[np.ndarray], need: float, settings: RegionSettings) -> list[np.ndarray]:
    """The chain with a region through each narrow place of the route (``planner.maps.passages``)."""
    from planner.maps.passages import narrow_places, passage_segment, with_passages

    rows, cols = zip(*(grid.pixel(float(x), float(y)) for x, y in path), strict=True)
    on_route = clearance[np.array(rows), np.array(cols)]
    places = narrow_places(on_route, along, settings.passage_below * need, settings.passage_spacing_m)
    found = []
    for k in places:
        seg = passage_segment(grid, clearance, squares, path[k], need / 2, settings.reach_m)
        if seg is None:
            continue
        a0, a1 = seg
        try:
            a, b = grow_region((float(a0[0]), float(a0[1])), squares, grid.resolution / 2, grid.extent, settings.reach_m,
                               seed_end=(float(a1[0]), float(a1[1])))
        except BadInput:
            continue
        m = (a0 + a1) / 2
        poly = polygon_of(a, b, (float(m[0]), float(m[1])))
        if len(poly) <= settings.max_vertices:
            found.append(poly)
    return with_passages(regions, found, need, _overlap_width) if found else regions


def _straight_stretch(grid: OccupancyGrid, clearance: np.ndarray, path: np.ndarray, k: int, margin: float,
                      reach_m: float) -> int:
    """The farthest route index j >= k such that the straight chord from ``path[k]`` to every
    ``path[i]``, k < i <= j, keeps ``margin`` (m) from the blocked pixels (sampled every half
    pixel; a pixel centre's clearance less half its diagonal) and stays within ``reach_m``."""
    res = grid.resolution
    lo = min(margin, float(clearance[grid.pixel(*path[k])]))  # a start near a wall still seeds
    best = k
    for i in range(k + 1, len(path)):
        d = path[i] - path[k]
        if np.abs(d).max() > reach_m:
            break
        n = max(2, int(math.ceil(float(np.hypot(*d)) / (res / 2))) + 1)
        pts = path[k] + np.linspace(0.0, 1.0, n)[:, None] * d
        c = np.floor((pts[:, 0] - grid.origin[0]) / res).astype(int)
        r = grid.shape[0] - 1 - np.floor((pts[:, 1] - grid.origin[1]) / res).astype(int)
        if not (np.all((r >= 0) & (r < grid.shape[0]) & (c >= 0) & (c < grid.shape[1]))):
            break
        if float(clearance[r, c].min()) - res * 0.7072 < lo - 1e-9 and i > k + 1:
            break
        best = i
    return best


def route_overlap(path: np.ndarray, others: tuple[np.ndarray, ...], within: float) -> float:
    """Share (0-1) of ``path``'s points within ``within`` (m) of a point of ``others``."""
    if not others or len(path) == 0:
        return 0.0
    from scipy.spatial import cKDTree

    tree = cKDTree(np.concatenate(others))
    d, _ = tree.query(path, k=1)
    return float(np.mean(d <= within))


def _pruned(regions: list[np.ndarray], w_min: float) -> list[np.ndarray]:
    """Drop a region when its two neighbours already overlap by ``w_min`` (fewer phases for the
    planner; the chain stays connected through overlaps at least ``w_min`` wide)."""
    out = list(regions)
    i = 0
    while i + 2 < len(out):
        if _overlap_width(out[i], out[i + 2]) >= w_min:
            del out[i + 1]
        else:
            i += 1
    return out


def _same(p: np.ndarray, q: np.ndarray) -> bool:
    return p.shape == q.shape and bool(np.allclose(np.sort(p, axis=0), np.sort(q, axis=0)))


def _overlap_width(p: np.ndarray, q: np.ndarray) -> float:
    from shapely.geometry import Polygon

    inter = Polygon(p).intersection(Polygon(q))
    if inter.is_empty or inter.geom_type != "Polygon":
        return 0.0
    return float(polygon_min_width(np.asarray(inter.exterior.coords)[:-1]))


__all__ = ["MapCorridor", "RegionSettings", "blocked_squares", "clearance_map", "corridor_from_map", "grow_region",
           "polygon_of", "route", "route_overlap", "settings_for"]
