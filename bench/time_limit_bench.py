"""Plans under tight time limits (issue 23 §4): writes the ``time_limit`` section of bench/RESULTS.md.

What a replan on a busy machine meets: a time limit shorter than the convex planner needs to
converge. For each case (the door cold, the door's replan from its remainder at half its plan,
a sixteen-cell slot and an elbow-bound member of the family, cold), the base tree's converged
wall time ``W`` (median of 5) is measured first; then both trees plan it with time limits of
0.3 to 1.2 ``W``, alternating, each in its own long-lived process. Reported per case and
limit: how many runs gave a verified plan, their median wall time and the plan's duration over
the converged plan's.

Usage: python bench/time_limit_bench.py --base DIR [--rounds N] [--busy] [--no-write]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from results_md import publish  # the bench folder: this script's own
from serve_side import ServeProcess

HERE = Path(__file__).resolve().parent
CASES = ("door cold", "door replan", "slot-16c-0 cold", "elbow-4c-0 cold")
FRACTIONS = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2)


def serve(tree: Path) -> int:
    """One tree's planner: {"case", "limit"} on stdin, one JSON line per plan."""
    sys.path[:0] = [str(tree), str(HERE)]
    from planner.threads import pin_environment

    pin_environment()
    import msgspec

    from planner.api import Planner
    from planner.documents.plan_document import PlanDocument
    from planner.replan import plan_state, remainder, replan_request
    from planner.request.parse import load_request, request_from_table

    # isort: split
    from scenario_family import DEFAULT_SEED, family

    sys.path[:] = [str(tree)] + [p for p in sys.path if p not in (str(tree), str(HERE))]
    door = load_request(tree / "configs/scenarios/door.toml")
    members = dict(family(DEFAULT_SEED))
    running = PlanDocument.from_json(msgspec.json.encode(Planner().plan(door).plan), "running plan")
    state = plan_state(running, len(running.samples.t) // 2)
    replan = request_from_table(replan_request(running, state), allow_paths=False)
    warm = remainder(running, state)

    def run(case: str, limit: float | None) -> Any:
        kw = {} if limit is None else {"time_limit_s": limit}
        if case == "door cold":
            return Planner().plan(door, **kw)
        if case == "door replan":
            return Planner().plan(replan, rate_hz=float(running.samples.rate_hz), warm_start=warm, **kw)
        return Planner().plan(request_from_table(members[case.split()[0]]), **kw)

    print(json.dumps({"ready": True, "tree": str(Path(__import__("planner").__file__).resolve().parent.parent)}), flush=True)
    for line in sys.stdin:
        cmd = json.loads(line)
        if cmd.get("op") == "quit":
            break
        t0 = time.perf_counter()
        result = run(cmd["case"], cmd.get("limit"))
        wall = time.perf_counter() - t0
        plan = result.plan if result.status.value == "optimal" else None
        print(json.dumps({"wall": wall, "ok": plan is not None, "duration": plan["duration"] if plan else None,
                          "return_status": plan["solver"].get("return_status") if plan else None,
                          "message": result.message[:160]}), flush=True)
    return 0


class Side(ServeProcess):
    def __init__(self, name: str, tree: Path) -> None:
        super().__init__(name, Path(__file__).resolve(), tree)
        if self.ready.get("tree") != str(tree.resolve()):
            raise RuntimeError(f"{name}: {self.ready} (expected the planner of {tree})")


def measure(sides: list[Side], rounds: int) -> tuple[list[str], dict[str, float]]:
    lines = ["| case | limit (x W) | limit | base: verified | base: median wall | base: duration over converged | "
             "branch: verified | branch: median wall | branch: duration over converged |", "|---|---|---|---|---|---|---|---|---|"]
    walls: dict[str, float] = {}
    summary: list[str] = []
    for case in CASES:
        tally: dict[str, list[dict[str, Any]]] = {s.name: [] for s in sides}
        converged = [sides[0].ask(case=case) for _ in range(5)]
        walls[case] = w = statistics.median(r["wall"] for r in converged)
        best = converged[0]["duration"]
        for f in FRACTIONS:
            got: dict[str, list[dict[str, Any]]] = {s.name: [] for s in sides}
            for r in range(rounds):
                for side in (sides if r % 2 == 0 else sides[::-1]):
                    got[side.name].append(side.ask(case=case, limit=f * w))
            cells = []
            for side in sides:
                runs = got[side.name]
                tally[side.name] += [{**r, "over": 100 * (r["duration"] / best - 1) if r["ok"] else None} for r in runs]
                ok = [r for r in runs if r["ok"]]
                over = [100 * (r["duration"] / best - 1) for r in ok]
                cells += [f"{len(ok)}/{len(runs)}", f"{1000 * statistics.median(r['wall'] for r in runs):.0f} ms",
                          (f"{statistics.median(over):+.2f} % (largest {max(over):+.2f} %)" if over else "-")]
            lines.append(f"| {case} | {f:.1f} | {1000 * f * w:.0f} ms | " + " | ".join(cells) + " |")
        parts = []
        for name, runs in tally.items():
            over = [r["over"] for r in runs if r["ok"]]
            parts.append(f"{name} {len(over)}/{len(runs)} verified" + (f", median {statistics.median(over):+.2f} %, largest {max(over):+.2f} %" if over else ""))
        summary.append(f"- {case}, over all limits: " + "; ".join(parts) + ".")
        print(f"{case} done (W {1000 * w:.0f} ms, load {os.getloadavg()[0]:.2f})", file=sys.stderr, flush=True)
    return lines + [""] + summary, walls


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--serve", metavar="TREE", help=argparse.SUPPRESS)
    ap.add_argument("--base", type=Path, help="worktree of today's code (the baseline)")
    ap.add_argument("--rounds", type=int, default=3, help="plans per side, case and limit")
    ap.add_argument("--busy", action="store_true", help="also with two spinning processes")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    if args.serve:
        return serve(Path(args.serve))
    if args.base is None:
        ap.error("--base DIR is required")
    t_start = time.time()

    def rev(tree: Path) -> str:
        return subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()

    branch = HERE.parent
    md = ["## Plans under tight time limits (`bench/time_limit_bench.py`, issue 23 §4)", "",
          f"Machine: {platform.machine()}, Python {platform.python_version()}, 2 cores shared; "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}. Base = `{rev(args.base)}`, branch = `{rev(branch)}`, each in its "
          "own process, alternating. `W` is the base's converged wall time of the case (median of 5, the default 10 s limit); "
          "each limit is planned "
          f"{args.rounds} times per side. \"Verified\" counts plans the independent verifier passed; their duration is compared with "
          "the converged plan's.", ""]
    for label, busy in (("idle", False), ("busy", True)):
        if busy and not args.busy:
            continue
        spin = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(2)] if busy else []
        sides = [Side("base", args.base.resolve()), Side("branch", branch)]
        try:
            before = os.getloadavg()
            lines, walls = measure(sides, args.rounds)
            md += [f"### {label}" + (" (two spinning processes)" if busy else ""), "",
                   f"Load average before {before[0]:.2f}, after {os.getloadavg()[0]:.2f}; W: "
                   + ", ".join(f"{c} {1000 * w:.0f} ms" for c, w in walls.items()) + ".", ""] + lines + [""]
        finally:
            for s in sides:
                s.close()
            for p in spin:
                p.kill()
                p.wait()
    publish("time_limit", md, t_start, write=not args.no_write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
