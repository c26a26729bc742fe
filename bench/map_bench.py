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

Doorways (``--doorways``, section ``map_doorways``): the generated two-rooms map of issue 23
(``planner.maps.examples``: 10 x 6 m at 5 cm, a 0.2 m inner wall at x = 5 m) with doorways
1.10-1.30 m wide (0-18 % wider than the vehicle's 1.10 m; whole pixels) and a table in one of
six places near the doorway (or none), from (1.5, 1.5) to the right room's two far corners,
10 s limit. Each case is planned by this tree and by a baseline tree (``--baseline REF``,
default the merge base with ``main``, exported with ``git archive``), in two worker processes
(``bench/map_worker.py``) taking the cases in turn, so both see the same load.

Usage: ``python bench/map_bench.py [--no-write] [--doorways [--baseline REF]]``.
"""

from __future__ import annotations

import argparse
import os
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


def random_pixels(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    h, w, res = 160, 240, 0.05
    px = np.full((h, w), 254, dtype=float)
    px[:4], px[-4:], px[:, :4], px[:, -4:] = 0, 0, 0, 0
    for _ in range(int(rng.integers(6, 15))):
        rw, rh = (rng.uniform(0.3, 2.5, 2) / res).astype(int)
        r0, c0 = int(rng.integers(0, h - rh)), int(rng.integers(0, w - rw))
        px[r0:r0 + rh, c0:c0 + rw] = 0
    return px


def random_map(seed: int) -> OccupancyGrid:
    return grid_from_values(random_pixels(seed), 0.05, (0.0, 0.0), digest=f"random-{seed}", source=f"random-{seed}")


def write_random_map(folder: Path, seed: int) -> Path:
    """Random map ``seed`` as a map_server PNG + YAML (for the worker processes)."""
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    Image.fromarray(random_pixels(seed).astype(np.uint8), mode="L").save(folder / f"random{seed}.png")
    path = folder / f"random{seed}.yaml"
    path.write_text(f"image: random{seed}.png\nmode: trinary\nresolution: 0.05\norigin: [0.0, 0.0, 0]\nnegate: 0\n"
                    "occupied_thresh: 0.65\nfree_thresh: 0.25\n")
    return path


def pair_cases(folder: Path) -> list[dict]:
    """The depot and random pairs of the main run, as worker cases."""
    depot = load_map(ROOT / "configs" / "maps" / "depot.yaml")
    clear = clearance_map(depot)
    rng = np.random.default_rng(20261215)
    cases = []
    for _ in range(12):
        s, g = free_point(depot, clear, rng), free_point(depot, clear, rng)
        cases.append({"map": str(ROOT / "configs" / "maps" / "depot.yaml"), "start": list(s), "goal": list(g), "time_limit": 10.0,
                      "kind": "depot", "connected": connected(depot, clear, s, g)})
    for seed in range(1, 21):
        grid = random_map(seed)
        c = clearance_map(grid)
        r = np.random.default_rng(seed)
        s, g = free_point(grid, c, r), free_point(grid, c, r)
        cases.append({"map": str(write_random_map(folder, seed)), "start": list(s), "goal": list(g), "time_limit": 10.0,
                      "kind": "random", "connected": connected(grid, c, s, g)})
    return cases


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


DOORS_M = (1.10, 1.15, 1.20, 1.25, 1.30)
TABLES = {  # (x0, y0, x1, y1) m; the doorway spans y 2.35-3.65 m at x 5.0-5.2 m (for 1.3 m)
    "none": (),
    "left, above the door": ((3.9, 3.8, 4.7, 4.6),),
    "left, below the door": ((3.7, 1.2, 4.5, 2.0),),
    "left, far": ((2.6, 3.9, 3.8, 4.7),),
    "right, above the door": ((5.6, 3.8, 6.6, 4.6),),
    "right, below the door": ((5.5, 1.2, 6.3, 2.1),),
}
DOOR_GOALS = ((9.3, 5.3), (9.3, 0.7))


def doorway_cases(folder: Path) -> list[dict]:
    from planner.maps.examples import TwoRooms, write_two_rooms

    cases = []
    for door in DOORS_M:
        for k, (name, tables) in enumerate(TABLES.items()):
            path = write_two_rooms(folder, f"door{round(door * 100)}_t{k}", TwoRooms(door_m=door, tables=tables))
            for goal in DOOR_GOALS:
                cases.append({"map": str(path), "start": [1.5, 1.5], "goal": list(goal), "time_limit": 10.0,
                              "door": door, "table": name, "kind": "doorway"})
    return cases


def baseline_tree(ref: str, folder: Path) -> tuple[Path, str]:
    import subprocess

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", ref], check=True, capture_output=True, text=True).stdout.strip()
    tree = folder / "baseline"
    tree.mkdir()
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    return tree, commit


def run_doorways(ref: str | None, write: bool) -> int:
    import json
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        if ref is None:
            ref = subprocess.run(["git", "-C", str(ROOT), "merge-base", "HEAD", "main"], check=True, capture_output=True,
                                 text=True).stdout.strip()
        base, commit = baseline_tree(ref, folder)
        cases = doorway_cases(folder / "maps") + pair_cases(folder / "maps")
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        workers = {name: subprocess.Popen([sys.executable, str(ROOT / "bench" / "map_worker.py"), str(tree)], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, text=True, env=env, cwd=str(tree))
                   for name, tree in (("baseline", base), ("this", ROOT))}
        load0 = os.getloadavg()
        results: dict[str, list[dict]] = {"baseline": [], "this": []}
        try:
            for i, case in enumerate(cases):
                order = ("baseline", "this") if i % 2 == 0 else ("this", "baseline")
                for name in order:
                    w = workers[name]
                    assert w.stdin is not None and w.stdout is not None
                    w.stdin.write(json.dumps(case) + "\n")
                    w.stdin.flush()
                    row = {**case, **json.loads(w.stdout.readline())}
                    results[name].append(row)
                    what = (f"door {case['door']:.2f} table {case['table']:22s}" if case["kind"] == "doorway"
                            else f"{case['kind']} {case['start']}")
                    print(f"{name:8s} {what} goal {case['goal']} {row['outcome']:10s} "
                          f"{row['t_total']:.2f} s regions={row.get('regions')} {row.get('message', '')[:120]}", flush=True)
        finally:
            for w in workers.values():
                assert w.stdin is not None
                w.stdin.close()
                w.wait(timeout=60)
        load1 = os.getloadavg()
    lines = doorway_lines(results, commit, load0, load1)
    if write:
        print(update_section("map_doorways", "\n".join(lines)))
    else:
        print("\n".join(lines))
    return 0


def doorway_lines(results: dict[str, list[dict]], commit: str, load0: tuple, load1: tuple) -> list[str]:
    lines = [
        "## Tight doorways on a generated map (`bench/map_bench.py --doorways`)",
        "",
        f"{platform.processor() or platform.machine()}, {platform.python_version()}, {time.strftime('%Y-%m-%d')}; load average "
        f"{load0[0]:.1f} at the start, {load1[0]:.1f} at the end (2 cores, shared). The two-rooms map of issue 23 "
        "(planner/maps/examples.py: 10 x 6 m at 5 cm, 0.2 m inner wall) with a doorway 1.10-1.30 m wide and a table in one of "
        f"{len(TABLES)} places near it (or none); four-cell vehicle (narrowest {W_MIN:.2f} m with clearance) from (1.5, 1.5) to "
        "(9.3, 5.3) and (9.3, 0.7), default planner, 10 s limit. Baseline: the same cases planned by the code of "
        f"`{commit[:10]}` (the merge base with main) in a second worker taking turns with this one. Solved: a verified plan; "
        "infeasible: no corridor (the route's narrowest gap below the vehicle's width) or the planner's infeasible; failed: "
        "no verified plan. Times: regions and planner, per case (s). The depot and random pairs of the section above are "
        "planned the same way, as a check that the doorway regions cost nothing elsewhere.",
        "",
        "| doorway (m) / maps | wider than the vehicle | cases | baseline: solved / infeasible / failed | this: solved / infeasible / failed | "
        "baseline: median / worst time (s) | this: median / worst time (s) | this / baseline: median time ratio (both solved) | "
        "this / baseline: plan duration, median / worst (both solved) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def counts(rows: list[dict]) -> str:
        return " / ".join(str(sum(r["outcome"] == o for r in rows)) for o in ("solved", "infeasible", "failed"))

    def times(rows: list[dict]) -> str:
        t = [r["t_total"] for r in rows]
        return f"{statistics.median(t):.2f} / {max(t):.2f}" if t else "-"

    groups = ([(f"{d:.2f}", lambda r, d=d: r["kind"] == "doorway" and r["door"] == d) for d in DOORS_M]
              + [("all doorways", lambda r: r["kind"] == "doorway"),
                 ("depot pairs (connected)", lambda r: r["kind"] == "depot" and r["connected"]),
                 ("random maps (connected)", lambda r: r["kind"] == "random" and r["connected"]),
                 ("random maps (not connected)", lambda r: r["kind"] == "random" and not r["connected"])])
    for label, keep in groups:
        b = [r for r in results["baseline"] if keep(r)]
        t = [r for r in results["this"] if keep(r)]
        both = [(x["t_total"], y["t_total"]) for x, y in zip(b, t, strict=True) if x["outcome"] == y["outcome"] == "solved"]
        ratio = f"{statistics.median(y / x for x, y in both):.2f}" if both else "-"
        longer = [y["duration"] / x["duration"] for x, y in zip(b, t, strict=True) if x["outcome"] == y["outcome"] == "solved"]
        dur = f"{statistics.median(longer):.3f} / {max(longer):.3f}" if longer else "-"
        wider = (f"{100 * (float(label) / W_MIN - 1):.0f} %" if label[0].isdigit() else "0-18 %" if label == "all doorways"
                 else "-")
        lines.append(f"| {label} | {wider} | {len(t)} | {counts(b)} | {counts(t)} | {times(b)} | {times(t)} | {ratio} | {dur} |")
    bad = [(x, y) for x, y in zip(results["baseline"], results["this"], strict=True)
           if y["outcome"] != "solved" and y.get("connected", True) and not (y["kind"] == "doorway" and y["door"] < W_MIN + 0.01)]
    if bad:
        lines += ["", "Connected cases (and doorways wider than the vehicle) this code does not solve:", ""]
        for x, y in bad:
            what = f"door {y['door']:.2f} m, table {y['table']}" if y["kind"] == "doorway" else f"{y['kind']} {tuple(y['start'])}"
            lines.append(f"- {what}, goal {tuple(y['goal'])}: {y['outcome']} (baseline {x['outcome']}): {y.get('message', '')[:200]}")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--doorways", action="store_true", help="the doorway cases against a baseline tree (section map_doorways)")
    ap.add_argument("--baseline", default=None, metavar="REF", help="baseline commit (default: the merge base with main)")
    args = ap.parse_args(argv)
    if args.doorways:
        return run_doorways(args.baseline, not args.no_write)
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
    load0 = os.getloadavg()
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
    load = os.getloadavg()
    lines = [
        "## Planning on a map (`bench/map_bench.py`)",
        "",
        f"{platform.processor() or platform.machine()}, {platform.python_version()}, {time.strftime('%Y-%m-%d')}; load average "
        f"{load0[0]:.1f} at the start, {load[0]:.1f} at the end (2 cores, shared); four-cell "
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
