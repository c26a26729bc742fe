"""Map benchmark against Drake: our regions and plan beside Drake's IRIS regions and GCS path.

Writes its section ``drake`` of bench/RESULTS.md (``bench/results_md.update_section``). Needs
``drake`` (PyPI, a benchmark-only dependency: ``pip install drake``); without it the section
says so and nothing else runs.

On the depot map, for the 12 start/goal pairs of ``bench/map_bench.py`` (same seed):

- **ours**: ``planner.maps.regions.corridor_from_map`` (route, then regions grown from stretches
  of it) and the planned vehicle's centroid path (cell 4, at the reference origin), verified;
- **Drake**: the blocked pixels merged into axis-aligned boxes (exact, no approximation) and
  grown by ``w_min / 2`` (the centroid of the squeezed vehicle must keep that much from a wall);
  ``Iris`` seeded at the same points our regions start from (the start, then where each next
  region starts, and the goal), with the obstacles within the same 12 m reach and the map as domain; then
  ``GcsTrajectoryOptimization`` (order 1, path-length cost, edges between intersecting regions)
  from start to goal: a shortest point path through those regions. This is the IRIS + GCS
  pipeline the issue measured, given the seeds our route found (without them a greedy IRIS
  cover left the depot's corridor between box rows uncovered).

Reported per pair and as medians: time to regions, the number of regions, the centroid path
length against the grid's shortest path (8-connected, pixels with ``w_min / 2`` clearance), and
whether each side found a path. GCS plans a point with no shape, rotation or dynamics, so its
path is a lower reference for ours, not a competitor of the same problem.

Usage: ``python bench/drake_bench.py [--no-write] [--pairs N]``.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import map_bench as mb  # noqa: E402
import numpy as np  # noqa: E402
from results_md import update_section  # noqa: E402

from planner.api import Planner  # noqa: E402
from planner.constraints import MIN_SLACK_M  # noqa: E402
from planner.maps.occupancy import OccupancyGrid, load_map  # noqa: E402
from planner.maps.regions import RegionSettings, clearance_map, corridor_from_map, route, settings_for  # noqa: E402
from planner.request.parse import request_from_table  # noqa: E402
from planner.threads import pin_environment  # noqa: E402
from planner.verification import verify_document  # noqa: E402


def pixel_boxes(grid: OccupancyGrid) -> list[tuple[float, float, float, float]]:
    """The blocked pixels as few axis-aligned boxes (x0, y0, x1, y1), exactly: runs along each
    row, merged with the identical runs of the rows below."""
    occ = grid.occupied
    h, w = occ.shape
    res = grid.resolution
    open_runs: dict[tuple[int, int], int] = {}  # (c0, c1) -> first row
    boxes = []

    def emit(c0: int, c1: int, r0: int, r1: int) -> None:
        x0 = grid.origin[0] + c0 * res
        x1 = grid.origin[0] + c1 * res
        y1 = grid.origin[1] + (h - r0) * res
        y0 = grid.origin[1] + (h - r1) * res
        boxes.append((x0, y0, x1, y1))

    for r in range(h + 1):
        runs = set()
        if r < h:
            row = np.concatenate([[False], occ[r], [False]])
            d = np.diff(row.astype(np.int8))
            starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
            runs = set(zip(starts.tolist(), ends.tolist(), strict=True))
        for run in list(open_runs):
            if run not in runs:
                emit(run[0], run[1], open_runs.pop(run), r)
        for run in runs:
            open_runs.setdefault(run, r)
    return boxes


def drake_side(grid: OccupancyGrid, boxes: np.ndarray, seeds: list[np.ndarray], start, goal, grow: float,
               reach: float) -> dict:
    from pydrake.geometry.optimization import HPolyhedron, Iris, IrisOptions, Point
    from pydrake.planning import GcsTrajectoryOptimization
    from pydrake.solvers import MosekSolver  # noqa: F401  (not licensed here: Drake picks Clarabel/SCS)

    x0, y0, x1, y1 = grid.extent
    domain = HPolyhedron.MakeBox(np.array([x0, y0]), np.array([x1, y1]))
    grown = boxes + np.array([-grow, -grow, grow, grow])
    t0 = time.perf_counter()
    regions = []
    for s in seeds:
        near = grown[(grown[:, 2] >= s[0] - reach) & (grown[:, 0] <= s[0] + reach)
                     & (grown[:, 3] >= s[1] - reach) & (grown[:, 1] <= s[1] + reach)]
        obstacles = [HPolyhedron.MakeBox(b[:2], b[2:]) for b in near]
        opts = IrisOptions()
        opts.require_sample_point_is_contained = True
        opts.iteration_limit = 30
        try:
            regions.append(Iris(obstacles, np.asarray(s, float), domain, opts))
        except Exception as exc:  # a seed inside a grown obstacle: no region there
            print(f"    iris at ({s[0]:.2f}, {s[1]:.2f}): {str(exc)[:100]}", flush=True)
    t_regions = time.perf_counter() - t0
    out = {"regions": len(regions), "t_regions": t_regions, "found": False}
    if not regions:
        return out
    edges = [(i, j) for i in range(len(regions)) for j in range(len(regions))
             if i != j and regions[i].IntersectsWith(regions[j])]
    out["edges"] = len(edges) // 2
    out["start_in"] = any(r.PointInSet(np.asarray(start, float)) for r in regions)
    out["goal_in"] = any(r.PointInSet(np.asarray(goal, float)) for r in regions)
    gcs = GcsTrajectoryOptimization(2)
    main = gcs.AddRegions(regions, edges, order=1, h_min=0.0)
    src = gcs.AddRegions([Point(np.asarray(start, float))], order=0)
    dst = gcs.AddRegions([Point(np.asarray(goal, float))], order=0)
    gcs.AddEdges(src, main)
    gcs.AddEdges(main, dst)
    gcs.AddPathLengthCost()
    t1 = time.perf_counter()
    traj, result = gcs.SolvePath(src, dst)
    out["t_gcs"] = time.perf_counter() - t1
    if result.is_success():
        ts = np.linspace(traj.start_time(), traj.end_time(), 2000)
        pts = np.array([traj.value(t).ravel() for t in ts])
        out.update(found=True, length=float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()))
    return out


def our_side(planner: Planner, grid: OccupancyGrid, start, goal) -> dict:
    t0 = time.perf_counter()
    found = corridor_from_map(grid, start, goal, mb.W_MIN, settings_for(mb.VEHICLE))
    out: dict = {"t_regions": time.perf_counter() - t0, "regions": len(found.regions), "found": False,
                 "seeds": _seeds(found, grid)}
    table = {"vehicle": "four_cell", "start": {"d": list(start)}, "goal": {"d": list(goal)}, "corridor": found.to_tables()}
    req = request_from_table(table)
    res = planner.plan(req)
    if res.plan is not None and res.status.value == "optimal" and verify_document(res.plan, req).passed:
        c4 = np.asarray(res.plan["samples"]["cells"]["4"], dtype=float)
        out.update(found=True, length=float(np.linalg.norm(np.diff(c4, axis=0), axis=1).sum()))
    return out


def _seeds(found, grid) -> list[np.ndarray]:
    """Where our regions start (the start for the first, then each region's first route point),
    and the goal, so Drake grows from the same places."""
    seeds = [found.route[0]]
    from shapely.geometry import Point as SPoint
    from shapely.geometry import Polygon

    for reg in found.regions[1:]:
        poly = Polygon(reg)
        inside = [k for k, p in enumerate(found.route) if poly.contains(SPoint(p))]
        if inside:
            seeds.append(found.route[inside[0]])
    seeds.append(found.route[-1])  # the goal, as our chain grows the goal's own region
    return seeds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--pairs", type=int, default=12)
    args = ap.parse_args(argv)
    pin_environment()
    try:
        from importlib.metadata import version

        import pydrake  # noqa: F401

        drake_version = version("drake")
    except ImportError:
        text = ("## Drake IRIS + GCS on the depot (`bench/drake_bench.py`)\n\n"
                "Not run: `drake` is not installed (`pip install drake`, a benchmark-only dependency).")
        if not args.no_write:
            print(update_section("drake", text))
        return 0
    grid = load_map(ROOT / "configs" / "maps" / "depot.yaml")
    clear = clearance_map(grid)
    t0 = time.perf_counter()
    boxes = np.array(pixel_boxes(grid))
    t_boxes = time.perf_counter() - t0
    rng = np.random.default_rng(20261215)  # map_bench's depot pairs
    pairs = []
    while len(pairs) < args.pairs:
        a, b = mb.free_point(grid, clear, rng), mb.free_point(grid, clear, rng)
        pairs.append((a, b))
    planner = Planner()
    rows = []
    for a, b in pairs:
        if not mb.connected(grid, clear, a, b):
            continue
        ours = our_side(planner, grid, a, b)
        shortest, _ = route(grid, clear, a, b, mb.W_MIN + MIN_SLACK_M, RegionSettings(prefer_clearance=0.0, squeeze_penalty=1e6))
        grid_len = float(np.linalg.norm(np.diff(shortest, axis=0), axis=1).sum())
        drake = drake_side(grid, boxes, ours["seeds"], a, b, (mb.W_MIN + MIN_SLACK_M) / 2, 12.0)
        rows.append((a, b, ours, drake, grid_len))
        print(f"({a[0]:.2f},{a[1]:.2f})->({b[0]:.2f},{b[1]:.2f}) ours: {ours['regions']} regions {ours['t_regions']*1e3:.0f} ms "
              f"path {ours.get('length', float('nan')):.2f} m | drake: {drake['regions']} regions {drake['t_regions']:.2f} s "
              f"path {drake.get('length', float('nan')):.2f} m (edges {drake.get('edges')}, start in {drake.get('start_in')}, "
              f"goal in {drake.get('goal_in')}) | grid {grid_len:.2f} m", flush=True)
    def med(xs):
        xs = [x for x in xs if x is not None]
        return statistics.median(xs) if xs else float("nan")

    lines = [
        "## Drake IRIS + GCS beside our regions on the depot (`bench/drake_bench.py`)",
        "",
        f"{platform.processor() or platform.machine()}, {platform.python_version()}, {time.strftime('%Y-%m-%d')}, "
        f"drake {drake_version}; the depot's blocked pixels as {len(boxes)} exact boxes ({t_boxes * 1e3:.0f} ms), grown by "
        f"w_min/2 = {(mb.W_MIN + MIN_SLACK_M) / 2:.3f} m for Drake; IRIS seeded where our regions start, obstacles within 12 m; "
        "GCS order 1 with a path-length cost (a point: no shape, rotation or dynamics). Ours: regions, then the four-cell "
        "vehicle planned and verified; its centroid path. Lengths against the grid's shortest path (8-connected, pixels "
        "with w_min/2 clearance).",
        "",
        "| | paths found | regions: median | time to regions: median (s) | path / grid shortest: median | worst |",
        "|---|---|---|---|---|---|",
    ]
    for name, key in (("ours (regions + planned vehicle)", 2), ("Drake IRIS + GCS (point)", 3)):
        side = [r[key] for r in rows]
        ratios = [s["length"] / r[4] for s, r in zip(side, rows, strict=True) if s["found"]]
        lines.append(f"| {name} | {sum(s['found'] for s in side)} / {len(rows)} | {med([s['regions'] for s in side]):.0f} | "
                     f"{med([s['t_regions'] for s in side]):.3f} | {med(ratios):.3f} | {max(ratios) if ratios else float('nan'):.3f} |")
    missed = [r for r in rows if not r[3]["found"]]
    if missed:
        lines += ["", f"Drake found no path for {len(missed)} pairs: GCS had no start-to-goal path through the IRIS regions "
                  f"(start and goal each inside a region in {sum(r[3].get('start_in', False) and r[3].get('goal_in', False) for r in missed)} "
                  "of them; IRIS's regions around the grown boxes are smaller than ours around the pixels, and consecutive "
                  "ones did not meet)."]
    both = [(r[2]["length"], r[3]["length"]) for r in rows if r[2]["found"] and r[3]["found"]]
    if both:
        lines += ["", f"Where both found a path ({len(both)} pairs): our vehicle's centroid path / Drake's point path, median "
                  f"{statistics.median(o / d for o, d in both):.3f}."]
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        print(update_section("drake", text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
