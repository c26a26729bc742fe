"""Planner benchmark: writes the ``plan_bench`` section of bench/RESULTS.md.

Side by side, in one run, on the shipped scenarios and on the generated family
(``bench/scenario_family.py``, seeded):

- ``default``: the convex planner (SCP, Clarabel SOCPs), ``--quality fast``; cold (from the
  initial guess, median of ``--runs``) and warm (from its own previous plan);
- ``best``: the convex planner with ``--quality best``;
- ``hires``: the convex planner with 48 segments per phase (the slow high-resolution solve);
- ``ipopt-tuned``: IPOPT alone (``--method ipopt``) with pinned threads and fixed MUMPS
  orderings; ``ipopt-before``: IPOPT with the settings before this change (adaptive mu,
  MUMPS defaults).

Every plan is checked by the independent verifier. Plans are made to the limits less the
default headroom (5 %); the shipped scenarios are also planned with none. "Best known" is the
shortest verified plan of all methods; the lower bound is ``planner.solvers.solve.lower_bound`` (rest-to-rest time of the
farthest-travelling cell), printed beside it. Then the door scaled to 4-124 cells and
``atugv plan configs/scenarios/door.toml`` in a fresh process.

Usage: python bench/plan_bench.py [--runs N] [--no-write] [--quick] [--only SUBSTRING]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

from results_md import quantile  # the bench folder: this script's own

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from planner.threads import pin_environment  # noqa: E402

pin_environment()

from scenario_family import DEFAULT_SEED, family  # noqa: E402

from planner.api import Planner  # noqa: E402
from planner.model.vehicle import load_vehicle, subdivided_vehicle  # noqa: E402
from planner.request.parse import load_request, request_from_table  # noqa: E402
from planner.settings import NlpSettings, PlannerSettings, Quality, SocpSettings  # noqa: E402
from planner.solvers.solve import lower_bound  # noqa: E402

SHIPPED = ("paper_experiment", "paper_simulation", "door", "corridor_turn")
METHODS = ("default", "best", "hires", "ipopt-tuned", "ipopt-before")
TIME_LIMIT = 60.0


def planners() -> dict[str, tuple[Planner, str]]:
    base = PlannerSettings(time_limit_s=TIME_LIMIT)
    return {
        "default": (Planner(base), "ocp"),
        "best": (Planner(replace(base, quality=Quality.BEST)), "ocp"),
        "hires": (Planner(replace(base, socp=SocpSettings(segments_per_phase=48))), "ocp"),
        "ipopt-tuned": (Planner(base), "ipopt"),
        "ipopt-before": (Planner(replace(base, nlp=NlpSettings(tuned=False, mu_strategy="adaptive"))), "ipopt"),
    }


def run_one(planner: Planner, method: str, request, warm=None) -> dict:
    t0 = time.perf_counter()
    r = planner.plan(request, method=method, warm_start=warm)
    wall = time.perf_counter() - t0
    doc = r.plan
    ok = r.ok and doc is not None and doc.get("verification", {}).get("passed", False)
    return {"status": r.status.value, "ok": ok, "wall": wall, "duration": doc["duration"] if ok else None,
            "doc": doc if ok else None, "message": r.message,
            "solve_wall": (doc or {}).get("solver", {}).get("wall_time_s")}


def measure(name: str, request, runs: int, methods: dict) -> dict:
    out = {"name": name, "lb": lower_bound(request)}
    p, m = methods["default"]
    first = run_one(p, m, request)
    cold = [first["wall"]] + [run_one(p, m, request)["wall"] for _ in range(runs - 1)]
    out["default"] = {**first, "cold": statistics.median(cold)}
    if first["ok"]:
        warm = [run_one(p, m, request, warm=first["doc"])["wall"] for _ in range(runs)]
        out["default"]["warm"] = statistics.median(warm)
    for key in METHODS[1:]:
        p, m = methods[key]
        out[key] = run_one(p, m, request)
    durations = [out[k]["duration"] for k in METHODS if out[k]["duration"] is not None]
    out["best_known"] = min(durations) if durations else None
    for k in METHODS:
        out[k].pop("doc", None)
    return out


def fmt_t(x: float | None) -> str:
    return "–" if x is None else (f"{x * 1e3:.0f} ms" if x < 1 else f"{x:.2f} s")


def fmt_d(r: dict) -> str:
    return f"{r['duration']:.2f}" if r["duration"] is not None else r["status"]


def pct(x: float) -> float:
    return 100.0 * x


def table_rows(results: list[dict]) -> list[str]:
    lines = ["| scenario | lower bound | best known | default s | vs best | cold | warm | best s | hires (48) s | IPOPT tuned s (time) | IPOPT before s (time) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        d = r["default"]
        bk = r["best_known"]
        rel = f"+{pct(d['duration'] / bk - 1):.2f} %" if d["duration"] is not None and bk else "–"
        lb = f"{r['lb']:.2f}" if r["lb"] is not None else "–"
        lines.append(
            f"| {r['name']} | {lb} | {bk:.2f} | {fmt_d(d)} | {rel} | {fmt_t(d.get('cold'))} | {fmt_t(d.get('warm'))} | "
            f"{fmt_d(r['best'])} | {fmt_d(r['hires'])} | {fmt_d(r['ipopt-tuned'])} ({fmt_t(r['ipopt-tuned']['wall'])}) | "
            f"{fmt_d(r['ipopt-before'])} ({fmt_t(r['ipopt-before']['wall'])}) |" if bk else
            f"| {r['name']} | {lb} | – | {d['status']}: {d['message'][:120]} | | {fmt_t(d.get('cold'))} | | {fmt_d(r['best'])} | {fmt_d(r['hires'])} | "
            f"{fmt_d(r['ipopt-tuned'])} | {fmt_d(r['ipopt-before'])} |"
        )
    return lines


def summary(results: list[dict], infeasible_expected: set[str]) -> list[str]:
    n = len(results)
    lines = ["| method | solved (verified) | infeasible | failed | median time | p95 time | median vs best known | worst vs best known | within 2 % of best known |",
             "|---|---|---|---|---|---|---|---|---|"]
    for key in METHODS:
        rs = [r[key] for r in results]
        solved = [r for r in results if r[key]["ok"]]
        infe = sum(1 for x in rs if x["status"] == "infeasible")
        failed = sum(1 for x in rs if not x["ok"] and x["status"] != "infeasible")
        times = [r[key]["cold"] if key == "default" else r[key]["wall"] for r in solved]
        rel = [r[key]["duration"] / r["best_known"] - 1 for r in solved]
        within = sum(1 for x in rel if x <= 0.02)
        lines.append(
            f"| {key} | {len(solved)}/{n} | {infe} | {failed} | {fmt_t(statistics.median(times)) if times else '–'} | "
            f"{fmt_t(quantile(times, 0.95)) if times else '–'} | {f'+{pct(statistics.median(rel)):.2f} %' if rel else '–'} | "
            f"{f'+{pct(max(rel)):.2f} %' if rel else '–'} | {within}/{len(solved)} |"
        )
    return lines


def scaled_door(v) -> dict:
    """The door scenario scaled with the narrowest width each vehicle can take."""
    from planner.constraints import narrowest_width

    seven = load_vehicle("seven_cell")
    s = narrowest_width(v, 0.05) / narrowest_width(seven, 0.05)
    base = load_request(ROOT / "configs/scenarios/door.toml").source
    return {
        "vehicle": v.to_table(),
        "start": {"d": [0.0, -5.0 * s]},
        "goal": {"lambda1": 1.0, "lambda2": 1.0, "d": [0.0, 5.0 * s]},
        "corridor": [{"vertices": [[x * s, y * s] for x, y in r["vertices"]]} for r in base["corridor"]],
    }


def fresh_process(runs: int, cached: bool) -> tuple[float, str]:
    """Median wall time (s) of ``atugv plan door`` in a fresh process, and its first line. With
    ``cached`` the modules' bytecode is written to and read from a folder of its own (filled by
    a first run that is not counted), as on an installation where Python may write it; else in
    this environment as it is (which may forbid it: ``PYTHONDONTWRITEBYTECODE``)."""
    import tempfile

    env = dict(os.environ)
    with tempfile.TemporaryDirectory(prefix="atugv-pyc-") as pyc:
        if cached:
            env.pop("PYTHONDONTWRITEBYTECODE", None)
            env["PYTHONPYCACHEPREFIX"] = pyc
        walls, last = [], ""
        for k in range(runs + int(cached)):
            t0 = time.perf_counter()
            out = subprocess.run([str(Path(sys.executable).parent / "atugv"), "plan", str(ROOT / "configs/scenarios/door.toml")],
                                 capture_output=True, text=True, cwd=ROOT, env=env)
            if k >= int(cached):
                walls.append(time.perf_counter() - t0)
            last = out.stdout.splitlines()[0] if out.stdout else out.stderr[:200]
    return statistics.median(walls), last


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3, help="runs per timing (median; default 3)")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--quick", action="store_true", help="shipped scenarios only")
    ap.add_argument("--only", default="", help="family members whose name contains this")
    args = ap.parse_args()
    t_start = time.time()
    methods = planners()
    shipped = []
    no_headroom = []
    for name in SHIPPED:
        req = load_request(ROOT / "configs/scenarios" / f"{name}.toml")
        r = measure(name, req, args.runs, methods)
        shipped.append(r)
        print(name, {k: (r[k]["status"], r[k]["duration"], round(r[k]["wall"], 3)) for k in METHODS}, flush=True)
        # the same request planned to the full limits (headroom 0), as the best-known durations were
        full = request_from_table({**req.source, "limits": {**req.source.get("limits", {}), "headroom": 0.0}}, base_dir=ROOT / "configs/scenarios")
        no_headroom.append((name, run_one(methods["default"][0], "ocp", full), run_one(methods["hires"][0], "ocp", full),
                            run_one(methods["ipopt-tuned"][0], "ipopt", full)))
    fam = []
    if not args.quick:
        for name, table in family(DEFAULT_SEED):
            if args.only and args.only not in name:
                continue
            r = measure(name, request_from_table(table), args.runs, methods)
            fam.append(r)
            print(name, {k: (r[k]["status"], r[k]["duration"], round(r[k]["wall"], 3)) for k in METHODS}, flush=True)
    scaling = {}
    p, m = methods["default"]
    fixed = Planner(replace(PlannerSettings(time_limit_s=TIME_LIMIT), refine=False))
    for levels in (1, 2, 3, 4, 5):
        v = subdivided_vehicle(levels)
        req = request_from_table(scaled_door(v))
        first = run_one(p, m, req)
        again = [run_one(p, m, req) for _ in range(args.runs)]
        same = [run_one(fixed, "ocp", req) for _ in range(args.runs)]
        scaling[len(v.cells)] = (first, statistics.median(r["solve_wall"] or r["wall"] for r in again), statistics.median(r["wall"] for r in again),
                                 len(first["doc"]["samples"]["t"]) if first["doc"] else 0,
                                 statistics.median(r["solve_wall"] or r["wall"] for r in same), same[0]["duration"])
        print("cells", len(v.cells), first["status"], first["duration"], scaling[len(v.cells)][1:], flush=True)
    fresh, fresh_line = fresh_process(args.runs, cached=True)
    fresh_here, _ = fresh_process(args.runs, cached=False)
    compiled = "forbids writing bytecode (PYTHONDONTWRITEBYTECODE): every module compiled from source" if os.environ.get(
        "PYTHONDONTWRITEBYTECODE") else "writes bytecode as usual"

    lines = ["## Planner (`bench/plan_bench.py`)", ""]
    lines.append(f"Machine: {platform.machine()}, Python {platform.python_version()}, 2 cores, BLAS/OpenMP pinned to one thread; "
                 f"{time.strftime('%Y-%m-%d')}; {args.runs} runs per timing (median); wall-clock times of `Planner.plan` "
                 "(pre-check, solve, plan document, independent verification). Every plan counted as solved passed the independent verifier.")
    lines += ["", "Methods: `default` = convex planner, `--quality fast` (12 segments per phase, refined up to 24 where segments are "
              "longer than the time to reach v_max); `best` = `--quality best` (24, refined up to 48 to half that time); "
              "`hires` = 48 segments per phase; `ipopt-tuned` = `--method ipopt` (pinned threads, fixed MUMPS orderings, monotone mu); "
              "`ipopt-before` = IPOPT with the settings before this change (adaptive mu, MUMPS defaults). `cold` = from the initial guess, "
              "`warm` = from the previous plan of the same request. Best known = the shortest verified plan of all five; durations are on "
              "the 50 Hz sample grid.", ""]
    lines.append("### Shipped scenarios")
    lines.append("")
    lines += table_rows(shipped)
    lines += ["", "The same scenarios planned to the full limits (`headroom = 0`), the setting of the best-known durations quoted in "
              "issue 9 (paper_experiment 6.056 s and paper_simulation 5.808 s, certified optimal; door 21.13 s; corridor_turn 27.19 s; "
              "from independent high-resolution solves, not reproduced here):", "",
              "| scenario | lower bound | default s | hires (48) s | IPOPT tuned s |", "|---|---|---|---|---|"]
    for (name, d, h, i), r in zip(no_headroom, shipped, strict=True):
        lines.append(f"| {name} | {r['lb']:.3f} | {fmt_d(d)} ({fmt_t(d['wall'])}) | {fmt_d(h)} | {fmt_d(i)} |")
    if fam:
        expected = {r["name"] for r in fam if r["name"].startswith("door-") and r["name"].endswith("-0")}
        lines += ["", f"### Generated family ({len(fam)} scenarios, seed {DEFAULT_SEED}, `bench/scenario_family.py`)", ""]
        lines += summary(fam, expected)
        lines += ["", "<details><summary>every member</summary>", ""] + table_rows(fam) + ["", "</details>"]
    lines += ["", "### Scaling (door scaled with each vehicle's narrowest width; default method)", "",
              "Planning = pre-check, guess and SOCPs up to the trajectory; total adds the plan document (every cell and link at "
              "50 Hz) and its independent verification, which grow with cells x samples.", "",
              "| cells | status | duration s | samples | planning (median) | vs 7 cells | total with document and verification | "
              "planning at 12 segments per phase (no refinement) | vs 7 cells | its duration s |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    t7 = scaling.get(7, (None, None))[1]
    f7 = scaling.get(7, (None,) * 6)[4]
    for n, (first, t, total, samples, tf, df) in scaling.items():
        lines.append(f"| {n} | {first['status']} | {first['duration'] if first['duration'] is not None else '–'} | {samples} | {fmt_t(t)} | "
                     f"{(f'{t / t7:.2f}x') if t7 else '–'} | {fmt_t(total)} | {fmt_t(tf)} | {(f'{tf / f7:.2f}x') if f7 else '–'} | "
                     f"{df if df is not None else '–'} |")
    lines += ["", f"`atugv plan configs/scenarios/door.toml` in a fresh process (interpreter start, imports, plan, verification, summary): "
              f"median {fresh:.2f} s wall with the modules' bytecode cached (`{fresh_line.strip()}`); {fresh_here:.2f} s in this "
              f"environment as it is, which {compiled}.", ""]
    door = next(r for r in shipped if r["name"] == "door")
    lines.append("Targets (issue 9): "
                 f"door warm {fmt_t(door['default'].get('warm'))} (target <= 100 ms), cold {fmt_t(door['default'].get('cold'))} (<= 300 ms); "
                 f"fresh process {fresh:.2f} s (<= 1.5 s); 124 cells {scaling[124][4] / f7:.2f}x 7 cells in planning time at the same "
                 f"discretization ({scaling[124][1] / t7:.2f}x with the default refinement, which gives the 21x longer plan more segments) (<= 1.5x)"
                 + ("; family: see the summary (>= 98 % solved, p95 <= 1 s cold, within 2 % of best known, "
                    "no longer than IPOPT + 0.5 %)." if fam else "."))
    if fam:
        worse = [r["name"] for r in fam if r["default"]["duration"] is not None and r["ipopt-tuned"]["duration"] is not None
                 and r["default"]["duration"] > r["ipopt-tuned"]["duration"] * 1.005]
        lines.append("")
        lines.append(f"Family members where the default plan is longer than IPOPT's (tuned) by more than 0.5 %: {len(worse)}"
                     + (f" ({', '.join(worse)})" if worse else "") + ".")
    lines.append("")
    lines.append(f"Benchmark wall time: {(time.time() - t_start) / 60:.1f} min.")
    md = "\n".join(lines) + "\n"
    print(md)
    if not args.no_write:
        from results_md import update_section

        update_section("plan_bench", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
