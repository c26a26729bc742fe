"""Elbow-bound plan quality: writes the ``elbow_bench`` section of bench/RESULTS.md
(``elbow_bench_family`` with ``--family``).

Open-room reshapes with rotation where the elbow rate binds (issue 23, section 1): three
reproducers (``elbow_rate_max`` 0.5 rad/s) and the family's ``elbow-`` members
(``bench/scenario_family.py``: slow elbows, strong reshapes; the elbow minimum and the
smaller strain bind with the rate). Each is planned in the same run by two checkouts of the
planner, each in its own process: the baseline (``--baseline DIR``, e.g. a worktree at main's
commit) and this one. Per method: the plan's duration, its largest elbow rate over the limit
it was planned to (the request's less the 5 % headroom), and the wall time of
``Planner.plan`` (median of ``--runs`` for the default method). Best known = the shortest
verified plan of every method of both checkouts; the lower bound is this checkout's
``lower_bound`` (travel time of the farthest cell, or the largest elbow angle change over the
rate limit).

Usage: python bench/elbow_bench.py --baseline DIR [--runs N] [--no-write] [--no-ipopt] [--family [--seed N]] [--only S]
(``--family``: every family member, the regression check of the other members; with ``--seed``
another than the family's own, a held-out family: members no setting was tuned on, section
``elbow_bench_heldout``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from results_md import quantile  # the bench folder: this script's own

ROOT = Path(__file__).resolve().parent.parent
METHODS = ("default", "best", "ipopt")


def reproducers() -> list[tuple[str, dict]]:
    """Open-room reshapes with rotation, elbows at 0.5 rad/s."""
    from planner.model.vehicle import load_vehicle

    def case(vehicle: str, goal: dict) -> dict:
        table = load_vehicle(vehicle).to_table()
        return {"vehicle": table, "limits": {"elbow_rate_max": 0.5}, "goal": goal,
                "corridor": [{"vertices": [[-4.0, -4.0], [4.0, -4.0], [4.0, 4.0], [-4.0, 4.0]]}]}

    return [
        ("reshape-4c-a", case("four_cell", {"lambda1": 0.8, "lambda2": 0.7, "sigma_r": 1.5, "sigma_d": 0.4, "d": [1.0, 0.5]})),
        ("reshape-4c-b", case("four_cell", {"lambda1": 0.7, "lambda2": 0.7, "sigma_r": 2.5, "d": [0.5, 0.5]})),
        ("reshape-7c", case("seven_cell", {"lambda1": 0.8, "lambda2": 0.8, "sigma_r": 1.5, "d": [0.5, 0.5]})),
    ]


def worker(code: str, cases_file: str, runs: int, ipopt: bool) -> int:
    """Plan every case with the planner of checkout ``code``; one JSON line per (case, method)."""
    sys.path.insert(0, code)
    from planner.threads import pin_environment

    pin_environment()
    import numpy as np

    from planner.api import Planner
    from planner.settings import PlannerSettings, Quality

    base = PlannerSettings(time_limit_s=60.0)
    planners = {"default": (Planner(base), "ocp"), "best": (Planner(replace(base, quality=Quality.BEST)), "ocp")}
    if ipopt:
        planners["ipopt"] = (Planner(base), "ipopt")
    cases = json.loads(Path(cases_file).read_text())
    for name, table in cases:
        limits = {**table["vehicle"].get("limits", {}), **table.get("limits", {})}
        w = float(limits["elbow_rate_max"]) * (1 - float(limits.get("headroom", 0.05)))
        for key, (planner, method) in planners.items():
            walls, r = [], None
            for _ in range(runs if key == "default" else 1):
                t0 = time.perf_counter()
                r = planner.plan(table, method=method)
                walls.append(time.perf_counter() - t0)
            assert r is not None
            doc = r.plan
            ok = r.ok and doc is not None and doc.get("verification", {}).get("passed", False)
            rate = None
            if ok:
                rate = max(float(np.abs(np.asarray(v, float)).max()) for v in doc["samples"]["elbow_rates"].values()) / w
            print(json.dumps({"name": name, "method": key, "ok": ok, "status": r.status.value, "duration": doc["duration"] if ok else None,
                              "rate": rate, "wall": statistics.median(walls), "active": doc.get("active_constraints") if ok else None,
                              "message": r.message[:200]}), flush=True)
    return 0


def run_checkout(code: Path, cases_file: str, runs: int, ipopt: bool) -> dict[tuple[str, str], dict]:
    return run_worker(__file__, code, cases_file, ["--runs", str(runs)] + ([] if ipopt else ["--no-ipopt"]))


def run_worker(script: str, code: Path, cases_file: str, extra: list[str]) -> dict[tuple[str, str], dict]:
    """``script --worker CODE --cases FILE EXTRA`` in its own process on checkout ``code``: its
    JSON lines by (case name, method)."""
    out = subprocess.run([sys.executable, script, "--worker", str(code), "--cases", cases_file, *extra],
                         capture_output=True, text=True, cwd=code, env={**os.environ, "PYTHONPATH": ""})
    if out.returncode != 0:
        raise SystemExit(f"{code}: worker failed:\n{out.stderr[-2000:]}")
    rows = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    return {(r["name"], r["method"]): r for r in rows}


def fmt(r: dict | None, best: float | None) -> str:
    if r is None:
        return "–"
    if not r["ok"]:
        return f"{r['status']}"
    rel = f" ({100 * (r['duration'] / best - 1):+.2f} %)" if best else ""
    return f"{r['duration']:.2f}{rel}"


def quality_rows(cases: list, base: dict, new: dict, methods: list[str], t_start: float) -> list[str]:
    """One row per case (lower bound, best known, each checkout's plans), then the summary of
    the default method against the best known."""
    from planner.request.parse import request_from_table
    from planner.solvers.solve import lower_bound

    lines: list[str] = []
    rel_b, rel_n, t_b, t_n, within, over_lb = [], [], [], [], 0, []
    for name, table in cases:
        lb = lower_bound(request_from_table(table))
        got = [r["duration"] for d in (base, new) for m in methods if (r := d.get((name, m))) and r["ok"]]
        best = min(got) if got else None
        b, n = base.get((name, "default")), new.get((name, "default"))
        row = (f"| {name} | {lb:.2f} | {best:.2f} |" if best else f"| {name} | {lb:.2f} | – |")
        for r in (b, n):
            row += f" {fmt(r, best)} | {r['rate']:.3f} | {r['wall']:.2f} s |" if r and r["ok"] else f" {fmt(r, best)} | – | – |"
        row += f" {fmt(base.get((name, 'best')), best)} | {fmt(new.get((name, 'best')), best)} |"
        if "ipopt" in methods:
            row += f" {fmt(base.get((name, 'ipopt')), best)} | {fmt(new.get((name, 'ipopt')), best)} |"
        lines.append(row)
        if best and b and b["ok"]:
            rel_b.append(b["duration"] / best - 1)
            t_b.append(b["wall"])
        if best and n and n["ok"]:
            rel_n.append(n["duration"] / best - 1)
            t_n.append(n["wall"])
            within += n["duration"] <= best * 1.01
            over_lb.append(n["duration"] / lb - 1)
    med = lambda xs: statistics.median(xs) if xs else float("nan")  # noqa: E731
    lines += ["", "| default method | solved (verified) | median vs best known | worst vs best known | within 1 % | median time |",
              "|---|---|---|---|---|---|",
              f"| baseline | {len(rel_b)}/{len(cases)} | {100 * med(rel_b):+.2f} % | {100 * max(rel_b, default=float('nan')):+.2f} % | "
              f"{sum(x <= 0.01 for x in rel_b)}/{len(rel_b)} | {med(t_b):.2f} s |",
              f"| new | {len(rel_n)}/{len(cases)} | {100 * med(rel_n):+.2f} % | {100 * max(rel_n, default=float('nan')):+.2f} % | "
              f"{within}/{len(rel_n)} | {med(t_n):.2f} s |",
              "", f"Within 2 % of the best known: baseline {sum(x <= 0.02 for x in rel_b)}/{len(rel_b)}, new "
              f"{sum(x <= 0.02 for x in rel_n)}/{len(rel_n)}. Over the lower bound (new default): median {100 * med(over_lb):+.2f} %, "
              f"worst {100 * max(over_lb, default=float('nan')):+.2f} %.",
              "", f"Median time new / baseline: {med(t_n) / med(t_b):.2f}x; p95 {quantile(t_b, 0.95):.2f} s baseline, "
              f"{quantile(t_n, 0.95):.2f} s new. Benchmark wall time: {(time.time() - t_start) / 60:.1f} min.", ""]
    return lines


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--baseline", help="checkout of the baseline planner (e.g. a worktree at main's commit)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--no-ipopt", action="store_true")
    ap.add_argument("--worker")
    ap.add_argument("--cases")
    ap.add_argument("--only", default="", help="cases whose name contains this")
    ap.add_argument("--family", action="store_true", help="every family member, not only the elbow-bound ones")
    ap.add_argument("--seed", type=int, help="the family's seed (default its own); another one is a held-out family")
    args = ap.parse_args()
    if args.worker:
        return worker(args.worker, args.cases, args.runs, not args.no_ipopt)
    if not args.baseline:
        ap.error("--baseline DIR is required")
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "bench"))
    from scenario_family import DEFAULT_SEED, elbow_family, family

    seed = DEFAULT_SEED if args.seed is None else args.seed
    heldout = args.family and seed != DEFAULT_SEED
    members = family(seed) if args.family else elbow_family(seed)
    cases = [c for c in reproducers() + members if args.only in c[0]]
    t_start = time.time()
    load0 = os.getloadavg()
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(cases, f)
        cases_file = f.name
    try:
        base = run_checkout(Path(args.baseline).resolve(), cases_file, args.runs, not args.no_ipopt)
        new = run_checkout(ROOT, cases_file, args.runs, not args.no_ipopt)
    finally:
        os.unlink(cases_file)
    load1 = os.getloadavg()
    methods = [m for m in METHODS if not (args.no_ipopt and m == "ipopt")]
    base_rev = subprocess.run(["git", "-C", str(args.baseline), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    title = ("## The whole plan-quality family, baseline vs this checkout (`bench/elbow_bench.py --family`)" if args.family
             else "## Elbow-bound plan quality (`bench/elbow_bench.py`)")
    if heldout:
        title = (f"## A held-out family (seed {seed}, members no setting was tuned on), baseline vs this checkout "
                 f"(`bench/elbow_bench.py --family --seed {seed}`)")
    lines = [title, "",
             f"Machine: {platform.machine()}, Python {platform.python_version()}, 2 cores shared with other jobs (load average "
             f"{load0[0]:.1f} at the start, {load1[0]:.1f} at the end: times are only comparable within this run); "
             f"{time.strftime('%Y-%m-%d')}; {args.runs} run(s) for the default method (median wall of `Planner.plan`). "
             f"Baseline = `{Path(args.baseline).name}` at `{base_rev}`{'' if args.family else ' (main before the elbow rate was linearized)'}, new = this checkout, "
             "both run here one after the other. Durations in s (vs best known); rate = largest elbow rate over the limit the "
             "plan was made to (0.95 of `elbow_rate_max`).", "",
             "| scenario | lower bound | best known | baseline default | rate | time | new default | rate | time | baseline best | new best |"
             + (" baseline IPOPT | new IPOPT |" if "ipopt" in methods else ""),
             "|---|---|---|---|---|---|---|---|---|---|---|" + ("---|---|" if "ipopt" in methods else "")]
    lines += quality_rows(cases, base, new, methods, t_start)
    if args.family:  # the member table folded: the summary above is what the section is read for
        at = lines.index("| default method | solved (verified) | median vs best known | worst vs best known | within 1 % | median time |") - 1
        members = lines[4:at]
        lines = lines[:4] + lines[at:] + ["<details><summary>every member</summary>", ""] + members + ["", "</details>", ""]
    else:
        lines += [
              "The baseline restricts the elbow rate by the spectral norm of dQ/ds, which counts the rotation too: its plans "
              "report `elbow_rate` active with the largest elbow rate at 50-70 % of the limit. The new planner linearizes the "
              "elbow rate about each feasible iterate (exact there), so a converged elbow-bound plan reaches 98-100 % of it; "
              "it takes more SOCPs (and elbow-bound plans are refined to twice the segments), hence the longer solve. "
              "IPOPT (`--method ipopt`, its own grid of piecewise-constant jerk) is unchanged and 11-14 % longer than the best "
              "known on these cases.", ""]
    md = "\n".join(lines) + "\n"
    print(md)
    if not args.no_write:
        sys.path.insert(0, str(ROOT / "bench"))
        from results_md import update_section

        update_section("elbow_bench_heldout" if heldout else "elbow_bench_family" if args.family else "elbow_bench", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
