"""Planner benchmark: writes the ``plan_bench`` section of bench/RESULTS.md.

Per shipped scenario: the first OCP solve (with the solver build) and the median of the
following runs with the cached solver (cold default guess, and warm-started from the previous
plan), IPOPT iterations, the optimized duration, and the paper baseline measured in the same
run (its fastest feasible t_f and its planning time). Then the door scenario, scaled to
subdivided vehicles of 4, 7, 16, 43 and 124 cells, and the first plan in a fresh process.

Usage: python bench/plan_bench.py [--runs N] [--no-write]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from planner.api import Planner  # noqa: E402
from planner.request import load_request, request_from_table  # noqa: E402
from planner.verify import verify_document  # noqa: E402
from planner.vehicle import load_vehicle, subdivided_vehicle  # noqa: E402

SCENARIOS = ("paper_experiment", "paper_simulation", "door", "corridor_turn")


def scaled_door(v) -> dict:
    """The door scenario scaled so that the door keeps the same ratio to the narrowest width
    the vehicle can take (lambda_min h + 2 r)."""
    seven = load_vehicle("seven_cell")
    s = (v.lambda_min * v.min_altitude + 2 * v.cell_radius) / (seven.lambda_min * seven.min_altitude + 2 * seven.cell_radius)
    base = load_request(ROOT / "configs/scenarios/door.toml").source
    return {
        "vehicle": v.to_table(),
        "start": {"d": [0.0, -5.0 * s]},
        "goal": {"lambda1": 1.0, "lambda2": 1.0, "d": [0.0, 5.0 * s]},
        "corridor": [{"vertices": [[x * s, y * s] for x, y in r["vertices"]]} for r in base["corridor"]],
    }


def measure(request, runs: int) -> dict:
    planner = Planner()
    t0 = time.perf_counter()
    first = planner.plan(request)
    first_wall = time.perf_counter() - t0
    if first.plan is None:
        return {"status": first.status.value, "message": first.message}
    cold, warm, iters, statuses = [], [], [], []
    prev = first.plan
    for _ in range(runs):
        r = planner.plan(request)
        cold.append(r.plan["solver"]["solve_time_s"])
        iters.append(r.plan["solver"]["iterations"])
        statuses.append(r.status.value)
        w = planner.plan(request, warm_start=prev)
        warm.append(w.plan["solver"]["solve_time_s"])
    t0 = time.perf_counter()
    lin = planner.plan(request, method="linear")
    lin_time = time.perf_counter() - t0
    return {
        "status": first.status.value,
        "verified": verify_document(first.plan).passed,
        "first_wall_s": first_wall,
        "first_solve_s": first.plan["solver"]["solve_time_s"],
        "build_s": first.plan["solver"]["build_time_s"],
        "median_s": statistics.median(cold),
        "median_warm_s": statistics.median(warm),
        "iterations": int(statistics.median(iters)),
        "all_optimal": all(s == "optimal" for s in statuses),
        "duration": first.plan["duration"],
        "baseline_duration": lin.plan["duration"],
        "baseline_feasible": verify_document(lin.plan).passed,
        "baseline_time_s": lin_time,
        "constraints": first.plan["solver"]["constraints"],
        "variables": first.plan["solver"]["variables"],
    }


def fresh_process_first_plan() -> float:
    code = (
        "import time; t0 = time.perf_counter();"
        "from planner.api import Planner; from planner.request import load_request;"
        f"r = Planner().plan(load_request({str(ROOT / 'configs/scenarios/door.toml')!r}));"
        "print(r.status.value, time.perf_counter() - t0)"
    )
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True).stdout.split()
    wall = time.perf_counter() - t0
    return wall, out[0], float(out[1])


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5, help="runs after the first (default 5)")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()

    lines = ["## Planner (`bench/plan_bench.py`)", ""]
    lines.append(f"Machine: {platform.machine()}, {platform.python_version()}, {args.runs} runs after the first; times are IPOPT wall time inside `nlpsol` unless marked wall.")
    lines.append("")
    lines.append("| scenario | first (with build) | build | median cached | median warm-started | iterations | duration | baseline t_f | OCP / baseline | verified |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    results = {}
    for name in SCENARIOS:
        req = load_request(ROOT / "configs/scenarios" / f"{name}.toml")
        m = measure(req, args.runs)
        results[name] = m
        print(name, m, flush=True)
        if "median_s" not in m:
            lines.append(f"| {name} | {m['status']}: {m['message']} | | | | | | | | |")
            continue
        base = f"{m['baseline_duration']:.2f} s" + ("" if m["baseline_feasible"] else " (infeasible: hits the corridor)")
        ratio = f"{m['duration'] / m['baseline_duration']:.2f}" if m["baseline_feasible"] else "—"
        lines.append(
            f"| {name} | {m['first_wall_s']:.2f} s wall | {m['build_s']:.2f} s | {m['median_s'] * 1e3:.0f} ms | {m['median_warm_s'] * 1e3:.0f} ms | "
            f"{m['iterations']} | {m['duration']:.2f} s | {base} | {ratio} | {m['verified']} |"
        )
    lines += ["", "Door scenario scaled to subdivided vehicles (corridor scaled with the narrowest width each vehicle can take, lambda_min h + 2 r):", ""]
    lines.append("| cells | constraints | variables | median cached | iterations | duration | vs 7 cells |")
    lines.append("|---|---|---|---|---|---|---|")
    scaling = {}
    for levels in (1, 2, 3, 4, 5):
        v = subdivided_vehicle(levels)
        m = measure(request_from_table(scaled_door(v)), max(3, args.runs // 2))
        scaling[len(v.cells)] = m
        print(len(v.cells), m, flush=True)
        if "median_s" not in m:
            lines.append(f"| {len(v.cells)} | {m['status']}: {m['message']} | | | | | |")
            continue
        ref = scaling.get(7, {}).get("median_s")
        rel = f"{m['median_s'] / ref:.2f}x" if ref else "—"
        lines.append(f"| {len(v.cells)} | {m['constraints']} | {m['variables']} | {m['median_s'] * 1e3:.0f} ms | {m['iterations']} | {m['duration']:.2f} s | {rel} |")
    wall, status, inner = fresh_process_first_plan()
    door = results["door"]
    lines += [
        "",
        f"First door plan in a fresh process: {wall:.2f} s wall including interpreter start and imports ({inner:.2f} s from the first import), status {status}.",
        "",
        "Targets (issue 2): seven-cell door median <= 100 ms with the solver cached — "
        + (f"measured {door['median_s'] * 1e3:.0f} ms ({door['median_s'] / 0.1:.0f}x the target); " if "median_s" in door else "not measured; ")
        + "124-cell <= 1.5x seven-cell — "
        + (f"measured {scaling[124]['median_s'] / scaling[7]['median_s']:.2f}x; " if "median_s" in scaling.get(124, {}) and "median_s" in scaling.get(7, {}) else "not measured; ")
        + f"first plan in a fresh process <= 2 s — measured {wall:.2f} s.",
    ]
    md = "\n".join(lines) + "\n"
    print(md)
    if not args.no_write:
        from results_md import update_section

        update_section("plan_bench", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
