"""The door and the family against the code issue 23 measured (issue 23 §4): writes the
``issue_baseline`` section of bench/RESULTS.md.

Issue 23 measured door planning in process on the code of its day (main when it was filed,
``FILED_REV``): 108 ms warm and 344 ms cold, idle, and asked for 50 ms and 150 ms. This
machine's speed varies by up to 1.8x from hour to hour (bench/RESULTS.md, "Replans on a busy
machine" and its earlier hour), so a target in milliseconds is met at one hour and missed at
the next by the same code. This benchmark runs that code (``--filed DIR``, a worktree of
``FILED_REV``) and this tree in the same run, alternating, and reads each target also as the
ratio it asks for (50 / 108, 150 / 344) against the ratio measured here.

Each round runs one fresh process per side (``PYTHONPATH`` at its tree, threads pinned):
after imports and one plan of the door, ``--runs`` times a cold plan (a fresh ``Planner``)
and a warm one (the door from its own first plan, the same ``Planner``). With ``--family``,
every member of ``bench/scenario_family.py`` (the tables made here, in this tree, and handed
to both sides) is planned cold once per round and side; per member the median over the
rounds, then the median and p95 over the members either side solved.

Only the public API is used (``planner.api.Planner``, the request loader of either layout),
so the measured code may predate the packages' redesign.

Usage: python bench/issue_baseline_bench.py --filed DIR [--rounds N] [--runs N] [--family] [--no-write]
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
from pathlib import Path
from typing import Any

from results_md import load, ms, publish, quantile  # the bench folder: this script's own

HERE = Path(__file__).resolve().parent
FILED_REV = "e203160"  # main when issue 23 was filed (the end of the previous round)
FILED_S = {"warm": 0.108, "cold": 0.344}  # s: door warm / cold in process, idle, as the issue measured them on FILED_REV
TARGET_S = {"warm": 0.050, "cold": 0.150}  # s: the targets for them
FAMILY_TARGET_S = 0.5  # s: the family's p95 (the issue gave no figure of its own code for it)


# ---- the measuring process (one tree) -------------------------------------------------------
def measure(tree: Path, runs: int, family_file: str | None) -> int:
    """One JSON line: the door's cold and warm walls (s) and, with ``family_file``, each
    member's wall, status and duration."""
    sys.path.insert(0, str(tree))
    from planner.threads import pin_environment

    pin_environment()
    from planner.api import Planner

    try:
        from planner.request.parse import load_request, request_from_table
    except ImportError:  # the layout before the redesign of issue 22
        from planner.request import load_request, request_from_table  # type: ignore[no-redef]

    door = load_request(tree / "configs/scenarios/door.toml")
    planner = Planner()
    first = planner.plan(door)
    out: dict[str, Any] = {"cold": [], "warm": [], "door_id": (first.plan or {}).get("id"), "door_duration": (first.plan or {}).get("duration")}
    for _ in range(runs):
        t0 = time.perf_counter()
        Planner().plan(door)
        out["cold"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        planner.plan(door, warm_start=first.plan)
        out["warm"].append(time.perf_counter() - t0)
    if family_file:
        members = json.loads(Path(family_file).read_text())
        out["family"] = {}
        for name, table in members:
            t0 = time.perf_counter()
            try:
                result = Planner().plan(request_from_table(table))
                plan = result.plan or {}
                got = {"status": result.status.value, "duration": plan.get("duration")}
            except Exception as exc:  # a member the old code refuses: reported, the run goes on
                got = {"status": "error", "error": f"{type(exc).__name__}: {exc}"[:200]}
            out["family"][name] = {**got, "wall": time.perf_counter() - t0}
    print(json.dumps(out), flush=True)
    return 0


# ---- the driver -------------------------------------------------------------------------------
def run_side(tree: Path, runs: int, family_file: str | None) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--measure", str(tree), "--runs", str(runs)]
    if family_file:
        cmd += ["--family-file", family_file]
    done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        raise RuntimeError(f"{tree}: exit {done.returncode}: {done.stderr.strip()[-500:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def door_table(got: dict[str, list[dict[str, Any]]]) -> list[str]:
    lines = ["| measure | filed median | filed p95 | branch median | branch p95 | ratio | the issue's ratio | met | branch at the issue's speed | n |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for what in ("warm", "cold"):
        filed = [x for r in got["filed"] for x in r[what]]
        branch = [x for r in got["branch"] for x in r[what]]
        need = TARGET_S[what] / FILED_S[what]
        ratio = statistics.median(branch) / statistics.median(filed)
        lines.append(f"| door {what} (in process) | {ms(statistics.median(filed))} | {ms(quantile(filed, 0.95))} | "
                     f"{ms(statistics.median(branch))} | {ms(quantile(branch, 0.95))} | {ratio:.2f} | "
                     f"{need:.2f} ({ms(TARGET_S[what])} / {ms(FILED_S[what])}) | {'yes' if ratio <= need else 'no'} | "
                     f"{ms(ratio * FILED_S[what])} (target {ms(TARGET_S[what])}) | {len(branch)} |")
    return lines


def family_table(got: dict[str, list[dict[str, Any]]]) -> list[str]:
    names = list(got["branch"][0]["family"])
    per: dict[str, dict[str, Any]] = {}
    for side in ("filed", "branch"):
        rows = {}
        for name in names:
            rs = [r["family"][name] for r in got[side]]
            rows[name] = {"wall": statistics.median(r["wall"] for r in rs), "status": rs[0]["status"], "duration": rs[0].get("duration")}
        per[side] = rows
    lines = ["| side | solved (optimal) | median wall | p95 wall | p95 over the members both solve |", "|---|---|---|---|---|"]
    both = [n for n in names if per["filed"][n]["status"] == "optimal" and per["branch"][n]["status"] == "optimal"]
    for side in ("filed", "branch"):
        ok = [per[side][n]["wall"] for n in names if per[side][n]["status"] == "optimal"]
        common = [per[side][n]["wall"] for n in both]
        lines.append(f"| {side} | {len(ok)}/{len(names)} | {ms(statistics.median(ok))} | {ms(quantile(ok, 0.95))} | {ms(quantile(common, 0.95))} |")
    p95_f, p95_b = (quantile([per[s][n]["wall"] for n in both], 0.95) for s in ("filed", "branch"))
    shorter = [per["branch"][n]["duration"] / per["filed"][n]["duration"] - 1 for n in both]
    lines += ["", f"Over the {len(both)} members both sides solve: p95 ratio branch / filed {p95_b / p95_f:.2f}; the branch's plans "
              f"{100 * statistics.median(shorter):+.2f} % (median) and {100 * min(shorter):+.2f} to {100 * max(shorter):+.2f} % in "
              f"duration against the filed code's. Target: family p95 <= {ms(FAMILY_TARGET_S)} (in milliseconds: the issue gave no "
              "figure of its own code for the family)."]
    return lines


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--measure", metavar="TREE", help=argparse.SUPPRESS)
    ap.add_argument("--family-file", help=argparse.SUPPRESS)
    ap.add_argument("--filed", type=Path, help=f"worktree of the code issue 23 measured ({FILED_REV})")
    ap.add_argument("--rounds", type=int, default=5, help="rounds (one fresh process per side each)")
    ap.add_argument("--runs", type=int, default=7, help="door cold and warm plans per process")
    ap.add_argument("--family", action="store_true", help="also the family, cold, once per round and side")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    if args.measure:
        return measure(Path(args.measure), args.runs, args.family_file)
    if args.filed is None:
        ap.error("--filed DIR is required")
    t_start = time.time()
    branch_tree = HERE.parent
    trees = {"filed": args.filed.resolve(), "branch": branch_tree}
    revs = {s: subprocess.run(["git", "-C", str(t), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
            for s, t in trees.items()}
    family_file = None
    if args.family:
        from scenario_family import DEFAULT_SEED, family

        with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
            json.dump(list(family(DEFAULT_SEED)), f)
            family_file = f.name
    before = load()
    got: dict[str, list[dict[str, Any]]] = {"filed": [], "branch": []}
    try:
        for r in range(args.rounds):
            for side in (("filed", "branch") if r % 2 == 0 else ("branch", "filed")):
                got[side].append(run_side(trees[side], args.runs, family_file))
            print(f"round {r + 1}/{args.rounds} done (load {load()})", flush=True)
    finally:
        if family_file:
            os.unlink(family_file)
    md = ["## The door and the family against the code issue 23 measured (`bench/issue_baseline_bench.py`, issue 23 §4)", "",
          f"Machine: {platform.machine()}, Python {platform.python_version()}, 2 cores shared with other engineers' work; "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; load average (1 / 5 / 15 min) before {before}, after {load()}. "
          f"Filed = `{revs['filed']}` (main when issue 23 was filed; the issue measured door warm {ms(FILED_S['warm'])} and cold "
          f"{ms(FILED_S['cold'])} on it), branch = `{revs['branch']}`. {args.rounds} rounds, in each one fresh process per side "
          f"(alternating which goes first) planning the door {args.runs} times cold and {args.runs} times warm after one first plan. "
          f"The door's plan: {got['filed'][0]['door_duration']} s filed, {got['branch'][0]['door_duration']} s branch.", "",
          "The issue's targets are milliseconds on this machine, whose speed varies by up to 1.8x from hour to hour; \"the issue's "
          "ratio\" is the target over the issue's own measurement of the filed code, and \"at the issue's speed\" the branch's time "
          "scaled by the filed code's time then over its time now.", ""]
    md += door_table(got)
    if args.family:
        md += ["", f"Family ({len(got['branch'][0]['family'])} members, seed of `bench/scenario_family.py`), cold, each member once per "
               "round and side (its median over the rounds; then the median and p95 over the members):", ""]
        md += family_table(got)
    md.append("")
    publish("issue_baseline", md, t_start, write=not args.no_write)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
