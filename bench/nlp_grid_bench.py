"""IPOPT on the convex planner's grid: writes the ``nlp_grid`` section of bench/RESULTS.md.

Issue 23 (section 1, last item): the IPOPT polish and fallback on the same grid as the convex
plan (piecewise-constant acceleration, the same segments), so that the convex plan is a point of
the NLP. Each case is planned in the same run by two checkouts, each in its own process: the
baseline (``--baseline DIR``, main before the change: IPOPT on its own grid of
piecewise-constant jerk, 10 segments per phase) and this one. Methods: ``default`` (convex
planner), ``polish`` (``PlannerSettings(polish=True)``: IPOPT from the convex plan, kept only
when verified and shorter) and ``ipopt`` (``--method ipopt`` alone, from its own guess). Cases:
the six shipped scenarios, the three elbow-bound reproducers and the family's elbow-bound
members. Best known = the shortest verified plan of every method of both checkouts.

``--build``: instead, the build time of the door's NLP (``NlpTranscription``, after one small
build that loads the plugins) at 10 and 24 segments per phase with each checkout, each in a
fresh process, alternating, 3 rounds (section ``nlp_build``).

Usage: python bench/nlp_grid_bench.py --baseline DIR [--no-write] [--only S] [--build]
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

ROOT = Path(__file__).resolve().parent.parent
METHODS = ("default", "polish", "ipopt")
SHIPPED = ("paper_experiment", "paper_simulation", "corridor_turn", "door", "two_rooms", "depot_crossing")


def worker(code: str, cases_file: str) -> int:
    """Plan every case with the planner of checkout ``code``; one JSON line per (case, method)."""
    sys.path.insert(0, code)
    from planner.threads import pin_environment

    pin_environment()
    from planner.api import Planner
    from planner.request.parse import load_request, request_from_table
    from planner.settings import PlannerSettings

    base = PlannerSettings(time_limit_s=60.0)
    planners = {"default": (Planner(base), "ocp"), "polish": (Planner(replace(base, polish=True)), "ocp"),
                "ipopt": (Planner(base), "ipopt")}
    for name, case in json.loads(Path(cases_file).read_text()):
        request = load_request(Path(code) / case) if isinstance(case, str) else request_from_table(case)
        for key, (planner, method) in planners.items():
            t0 = time.perf_counter()
            r = planner.plan(request, method=method)
            wall = time.perf_counter() - t0
            doc = r.plan
            ok = r.ok and doc is not None and doc.get("verification", {}).get("passed", False)
            solver = (doc or {}).get("solver", {})
            print(json.dumps({"name": name, "method": key, "ok": ok, "status": r.status.value,
                              "duration": doc["duration"] if ok else None, "wall": wall,
                              "kept": solver.get("after") == "polish of the convex plan", "message": r.message[:200]}), flush=True)
    return 0


def fmt(r: dict | None, best: float | None) -> str:
    if r is None:
        return "–"
    if not r["ok"]:
        return r["status"]
    rel = f" ({100 * (r['duration'] / best - 1):+.2f} %)" if best else ""
    return f"{r['duration']:.2f}{rel}, {r['wall']:.1f} s"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--baseline", help="checkout of the baseline planner (a worktree at main's commit before the change)")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--worker")
    ap.add_argument("--cases")
    ap.add_argument("--only", default="", help="cases whose name contains this")
    ap.add_argument("--build", action="store_true", help="the NLP's build time instead (section nlp_build)")
    ap.add_argument("--build-worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.build_worker:
        return build_worker(args.build_worker)
    if args.worker:
        return worker(args.worker, args.cases)
    if args.build and args.baseline:
        return build_bench(Path(args.baseline).resolve(), args.no_write)
    if not args.baseline:
        ap.error("--baseline DIR is required")
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "bench"))
    from elbow_bench import reproducers, run_worker
    from scenario_family import DEFAULT_SEED, elbow_family

    cases: list[tuple[str, object]] = [(s, f"configs/scenarios/{s}.toml") for s in SHIPPED]
    cases += [c for c in reproducers() + elbow_family(DEFAULT_SEED)]
    cases = [c for c in cases if args.only in c[0]]
    t_start, load0 = time.time(), os.getloadavg()
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(cases, f)
        cases_file = f.name
    try:
        base = run_worker(__file__, Path(args.baseline).resolve(), cases_file, [])
        new = run_worker(__file__, ROOT, cases_file, [])
    finally:
        os.unlink(cases_file)
    load1 = os.getloadavg()
    md = report(cases, base, new, Path(args.baseline).name, load0, load1, t_start)
    print(md)
    if not args.no_write:
        from results_md import update_section

        update_section("nlp_grid", md)
    return 0


BUILD_SEGMENTS = (10, 24)


def build_worker(code: str) -> int:
    """The door NLP's build time (s) at each of ``BUILD_SEGMENTS``, one JSON line."""
    sys.path.insert(0, code)
    from planner.threads import pin_environment

    pin_environment()
    from planner.ocp import ProblemData
    from planner.request.parse import load_request
    from planner.settings import NlpSettings
    from planner.solvers.nlp import NlpProblem, NlpTranscription

    request = load_request(Path(code) / "configs/scenarios/door.toml")
    data = ProblemData.of(request)
    NlpTranscription(NlpProblem.of(request, data, replace(NlpSettings(), segments_per_phase=2)))  # plugins loaded
    out = {}
    for n in BUILD_SEGMENTS:
        t0 = time.perf_counter()
        NlpTranscription(NlpProblem.of(request, data, replace(NlpSettings(), segments_per_phase=n)))
        out[str(n)] = time.perf_counter() - t0
    print(json.dumps(out), flush=True)
    return 0


def build_bench(baseline: Path, no_write: bool, rounds: int = 3) -> int:
    load0 = os.getloadavg()
    times: dict[str, dict[str, list[float]]] = {"base": {}, "new": {}}
    for _ in range(rounds):
        for side, code in (("base", baseline), ("new", ROOT)):
            out = subprocess.run([sys.executable, __file__, "--build-worker", str(code)], capture_output=True, text=True,
                                 cwd=code, env={**os.environ, "PYTHONPATH": ""}, check=True)
            for n, t in json.loads(out.stdout.strip().splitlines()[-1]).items():
                times[side].setdefault(n, []).append(t)
    load1 = os.getloadavg()
    lines = ["## The NLP's build (`bench/nlp_grid_bench.py --build`)", "",
             f"The door's NLP (3 phases, 7 cells) built by `NlpTranscription` after one small build that loads the plugins, "
             f"each checkout in a fresh process, alternating, {rounds} rounds (median s); load average {load0[0]:.1f} at the "
             f"start, {load1[0]:.1f} at the end; {time.strftime('%Y-%m-%d %H:%M')}. Baseline = `{baseline.name}` (the jerk model, "
             "each constraint's scalar expressions rebuilt in Python at every checkpoint), new = this checkout (each "
             "constraint family one CasADi function, called at every checkpoint).", "",
             "| segments per phase | segments | baseline s | new s | speed-up |", "|---|---|---|---|---|"]
    for n in BUILD_SEGMENTS:
        b, w = statistics.median(times["base"][str(n)]), statistics.median(times["new"][str(n)])
        lines.append(f"| {n} | {3 * n} | {b:.2f} | {w:.2f} | x{b / w:.1f} |")
    md = "\n".join(lines) + "\n"
    print(md)
    if not no_write:
        from results_md import update_section

        update_section("nlp_build", md)
    return 0


def report(cases: list, base: dict, new: dict, base_name: str, load0: tuple, load1: tuple, t_start: float) -> str:
    lines = ["## IPOPT on the convex planner's grid (`bench/nlp_grid_bench.py`)", "",
             f"Machine: {platform.machine()}, Python {platform.python_version()}, 2 cores shared with other jobs (load average "
             f"{load0[0]:.1f} at the start, {load1[0]:.1f} at the end: times are only comparable within this run); "
             f"{time.strftime('%Y-%m-%d')}; one run each. Baseline = `{base_name}` (IPOPT on its own grid: piecewise-constant "
             "jerk, 10 segments per phase), new = this checkout (IPOPT on the convex plan's grid: piecewise-constant "
             "acceleration, the convex plan's segments; for `--method ipopt` alone, 10 per phase). Each cell: duration in s "
             "(vs best known), wall time of `Planner.plan`. `polish` = the convex plan, then IPOPT from it, kept only when "
             "verified and shorter.", "",
             "| scenario | best known | default | baseline polish | new polish | baseline IPOPT | new IPOPT |",
             "|---|---|---|---|---|---|---|"]
    rel: dict[tuple[str, str], list[float]] = {}
    kept = {"base": 0, "new": 0}
    for name, _ in cases:
        got = [r["duration"] for d in (base, new) for m in METHODS if (r := d.get((name, m))) and r["ok"]]
        best = min(got) if got else None
        row = f"| {name} | {best:.2f} |" if best else f"| {name} | – |"
        row += f" {fmt(new.get((name, 'default')), best)} |"
        for m in ("polish", "ipopt"):
            for side, d in (("base", base), ("new", new)):
                r = d.get((name, m))
                row += f" {fmt(r, best)} |"
                if best and r and r["ok"]:
                    rel.setdefault((side, m), []).append(r["duration"] / best - 1)
                if m == "polish" and r and r.get("kept"):
                    kept[side] += 1
        lines.append(row)
    med = lambda xs: statistics.median(xs) if xs else float("nan")  # noqa: E731
    lines += ["", "| method | checkout | verified | median vs best known | worst vs best known |", "|---|---|---|---|---|"]
    for m in ("polish", "ipopt"):
        for side in ("base", "new"):
            xs = rel.get((side, m), [])
            lines.append(f"| {m} | {'baseline' if side == 'base' else 'new'} | {len(xs)}/{len(cases)} | {100 * med(xs):+.2f} % | "
                         f"{100 * max(xs, default=float('nan')):+.2f} % |")
    lines += ["", f"Polish kept (shorter than the convex plan on the 50 Hz grid): baseline {kept['base']}/{len(cases)}, "
              f"new {kept['new']}/{len(cases)}. Benchmark wall time: {(time.time() - t_start) / 60:.1f} min. "
              "The IPOPT columns of the elbow-bound section above were measured before this change.", ""]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
