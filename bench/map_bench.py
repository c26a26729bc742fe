"""Map benchmark: from an occupancy grid to a verified plan (regions, route, planner).

Writes its section ``maps`` of bench/RESULTS.md (``bench/results_md.update_section``).

Cases (seeds committed here):
- ``depot`` (configs/maps/depot.yaml, Nav2's map): 12 start/goal pairs drawn uniformly among the
  free pixels with at least the vehicle's half minimum width of clearance, seed 20261215;
- ``random``: 20 generated maps (12 x 8 m at 5 cm, walls around, 6-14 random rectangles of
  0.3-2.5 m), one pair each, seeds 1..20.

The four-cell vehicle (minimum width 1.10 m). A pair counts as connected when its start and
goal pixels are in the same 8-connected component of the free pixels with at least
``w_min / 2`` clearance (``scipy.ndimage.label``; the minimum-width criterion, computed apart
from the route search). Per pair: time to regions (map read excluded), number of regions,
planner time, outcome (verified plan, infeasible, failed), and the plan's duration against a
lower bound (the rest-to-rest time, on a straight line under v_max and a_max, of cell 4, which
sits at the reference origin and so travels exactly |goal.d - start.d|: a bound for any plan) and against the route's time (its length at
v_max plus v_max / a_max to start and stop: an estimate, the route bends around obstacles).
Start and goal are drawn where the reference shape fits (clearance >= its circumradius plus
r plus the clearance). Reported: medians, worst, success rates.

Usage: ``python bench/map_bench.py [--no-write]``.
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

import numpy as np  # noqa: E402
from results_md import update_section  # noqa: E402

from planner.api import Planner  # noqa: E402
from planner.constraints import MIN_SLACK_M, narrowest_width  # noqa: E402
from planner.errors import AtugvError, Infeasible  # noqa: E402
from planner.maps.occupancy import OccupancyGrid, grid_from_values, load_map  # noqa: E402
from planner.maps.regions import RegionSettings, clearance_map, corridor_from_map, route, settings_for  # noqa: E402
from planner.model.vehicle import load_vehicle  # noqa: E402
from planner.request.parse import request_from_table  # noqa: E402
from planner.solvers.solve import lower_bound  # noqa: E402
from planner.verification import verify_document  # noqa: E402

VEHICLE = load_vehicle("four_cell")
W_MIN = narrowest_width(VEHICLE, VEHICLE.limits.clearance)
# start and goal where the reference shape fits with its disks and clearance
R_FIT = float(np.linalg.norm(VEHICLE.reference, axis=1).max()) + VEHICLE.cell_radius + VEHICLE.limits.clearance


def random_map(seed: int) -> OccupancyGrid:
    rng = np.random.default_rng(seed)
    h, w, res = 160, 240, 0.05
    px = np.full((h, w), 254, dtype=float)
    px[:4], px[-4:], px[:, :4], px[:, -4:] = 0, 0, 0, 0
    for _ in range(int(rng.integers(6, 15))):
        rw, rh = (rng.uniform(0.3, 2.5, 2) / res).astype(int)
        r0, c0 = int(rng.integers(0, h - rh)), int(rng.integers(0, w - rw))
        px[r0:r0 + rh, c0:c0 + rw] = 0
    return grid_from_values(px, res, (0.0, 0.0), digest=f"random-{seed}", source=f"random-{seed}")


def connected(grid: OccupancyGrid, clear: np.ndarray, a: tuple[float, float], b: tuple[float, float]) -> bool:
    from scipy import ndimage

    labels, _ = ndimage.label(clear >= W_MIN / 2, structure=np.ones((3, 3), bool))
    la, lb = labels[grid.pixel(*a)], labels[grid.pixel(*b)]
    return bool(la and la == lb)


def free_point(grid: OccupancyGrid, clear: np.ndarray, rng: np.random.Generator) -> tuple[float, float]:
    """A pixel where the vehicle fits in its reference shape (clearance >= R_FIT)."""
    rows, cols = np.nonzero(clear >= R_FIT)
    k = int(rng.integers(len(rows)))
    x, y = grid.center(rows[k], cols[k])
    return float(x), float(y)


def run_pair(planner: Planner, grid: OccupancyGrid, map_path: Path | None, start, goal) -> dict:
    out: dict = {"start": start, "goal": goal}
    t0 = time.perf_counter()
    try:
        found = corridor_from_map(grid, start, goal, W_MIN, settings_for(VEHICLE))
    except Infeasible as exc:
        out.update(outcome="no corridor", message=str(exc), t_regions=time.perf_counter() - t0)
        return out
    out["t_regions"] = time.perf_counter() - t0
    out["regions"] = len(found.regions)
    length = float(np.linalg.norm(np.diff(found.route, axis=0), axis=1).sum())
    lim = VEHICLE.limits
    out["route_time"] = length / lim.v_max + lim.v_max / lim.a_max
    table = {"vehicle": "four_cell", "start": {"d": list(start)}, "goal": {"d": list(goal)}, "corridor": found.to_tables()}
    try:
        req = request_from_table(table)
        # cell 4 sits at the reference origin: it travels exactly |goal.d - start.d|, rest to rest
        dist = float(np.hypot(goal[0] - start[0], goal[1] - start[1]))
        v, a = lim.v_max, lim.a_max
        out["lower_bound"] = lower_bound(req) or (dist / v + v / a if dist >= v * v / a else 2 * (dist / a) ** 0.5)
        t1 = time.perf_counter()
        res = planner.plan(req)
        out["t_plan"] = time.perf_counter() - t1
    except AtugvError as exc:
        out.update(outcome="failed", message=str(exc))
        return out
    if res.plan is None:
        out.update(outcome=res.status.value, message=res.message)
        return out
    # the plan's centroid path (cell 4, at the reference origin) against the grid's shortest path
    # among the pixels with w_min / 2 of clearance (8-connected: up to 8 % longer than a straight line)
    c4 = np.asarray(res.plan["samples"]["cells"]["4"], dtype=float)
    out["centroid_length"] = float(np.linalg.norm(np.diff(c4, axis=0), axis=1).sum())
    shortest, _ = route(grid, clearance_map(grid), start, goal, W_MIN + MIN_SLACK_M,
                        RegionSettings(prefer_clearance=0.0, squeeze_penalty=1e6))
    out["grid_shortest"] = float(np.linalg.norm(np.diff(shortest, axis=0), axis=1).sum())
    report = verify_document(res.plan, req)
    failed = [f"{c['name']}: {c.get('message', '')}" for c in report.to_dict().get("checks", [])
              if not c.get("passed", True) and not c.get("skipped")]
    out.update(outcome="verified" if report.passed else "unverified", duration=res.plan["duration"],
               message=f"planner status {res.status.value}; " + "; ".join(failed))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    planner = Planner()
    rows = []
    depot = load_map(ROOT / "configs" / "maps" / "depot.yaml")
    clear = clearance_map(depot)
    rng = np.random.default_rng(20261215)
    cases = [("depot", depot, clear, free_point(depot, clear, rng), free_point(depot, clear, rng)) for _ in range(12)]
    for seed in range(1, 21):
        g = random_map(seed)
        c = clearance_map(g)
        r = np.random.default_rng(seed)
        cases.append(("random", g, c, free_point(g, c, r), free_point(g, c, r)))
    for kind, grid, cl, s, g in cases:
        row = run_pair(planner, grid, None, s, g)
        row["kind"] = kind
        row["connected"] = connected(grid, cl, s, g)
        rows.append(row)
        print(f"{kind:6s} ({s[0]:.2f},{s[1]:.2f})->({g[0]:.2f},{g[1]:.2f}) connected={row['connected']} {row['outcome']} "
              f"regions={row.get('regions')} t_regions={row['t_regions']:.3f} t_plan={row.get('t_plan', float('nan')):.2f} "
              f"duration={row.get('duration', float('nan')):.1f} lb={row.get('lower_bound') or float('nan'):.1f} "
              f"route={row.get('route_time', float('nan')):.1f} "
              f"{row.get('message', '')[:100]}", flush=True)
    lines = [
        "## Planning on a map (`bench/map_bench.py`)",
        "",
        f"{platform.processor() or platform.machine()}, {platform.python_version()}, {time.strftime('%Y-%m-%d')}; four-cell "
        f"vehicle (minimum width {W_MIN:.2f} m), default planner (ocp, 10 s limit). depot: 12 random start/goal pairs on "
        "Nav2's depot map (30.2 x 15.35 m at 5 cm); random: 20 generated 12 x 8 m maps with 6-14 boxes, one pair each. "
        "Connected: same component of the free pixels with >= w_min/2 clearance (computed apart from the route). "
        "Lower bound: cell 4 (at the reference origin) rest to rest on a straight line under v_max, a_max (a bound "
        "for any plan); route time: the route's length at v_max plus v_max/a_max (an estimate).",
        "",
        "| maps | pairs | connected | verified plans (of connected) | no corridor (of not connected) | regions: median | time to regions: median / worst (ms) | planner: median / worst (s) | duration / lower bound: median / worst | duration / route time: median / worst | centroid path / grid shortest path: median / worst |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for kind in ("depot", "random"):
        rs = [r for r in rows if r["kind"] == kind]
        conn = [r for r in rs if r["connected"]]
        notc = [r for r in rs if not r["connected"]]
        ver = [r for r in conn if r["outcome"] == "verified"]
        ratio = [r["duration"] / r["lower_bound"] for r in ver if r.get("lower_bound")]
        rt = [r["duration"] / r["route_time"] for r in ver]
        cp = [r["centroid_length"] / r["grid_shortest"] for r in ver if r.get("grid_shortest")]
        tr = [r["t_regions"] * 1e3 for r in rs if "regions" in r]
        tp = [r["t_plan"] for r in rs if "t_plan" in r]
        regs = [r["regions"] for r in rs if "regions" in r]
        lines.append(
            f"| {kind} | {len(rs)} | {len(conn)} | {len(ver)} / {len(conn)} | "
            f"{sum(r['outcome'] == 'no corridor' for r in notc)} / {len(notc)} | "
            f"{statistics.median(regs) if regs else '-'} | "
            f"{(f'{statistics.median(tr):.0f} / {max(tr):.0f}') if tr else '-'} | "
            f"{(f'{statistics.median(tp):.2f} / {max(tp):.2f}') if tp else '-'} | "
            f"{(f'{statistics.median(ratio):.3f} / {max(ratio):.3f}') if ratio else '-'} | "
            f"{(f'{statistics.median(rt):.3f} / {max(rt):.3f}') if rt else '-'} | "
            f"{(f'{statistics.median(cp):.3f} / {max(cp):.3f}') if cp else '-'} |")
    failures = [r for r in rows if r["connected"] and r["outcome"] != "verified"]
    if failures:
        lines += ["", "Connected pairs without a verified plan:", ""]
        for r in failures:
            lines.append(f"- {r['kind']} ({r['start'][0]:.2f}, {r['start'][1]:.2f}) -> ({r['goal'][0]:.2f}, {r['goal'][1]:.2f}): "
                         f"{r['outcome']}: {r.get('message', '')[:200]}")
    wrongly = [r for r in rows if not r["connected"] and r["outcome"] == "verified"]
    lines += ["", f"Plans between pairs the width check calls not connected: {len(wrongly)} (a plan through a gap "
              "narrower than the minimum width would show here; each plan is also verified against its corridor)."]
    if not args.no_write:
        print(update_section("maps", "\n".join(lines)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
