"""Replan benchmark (issue 23 §4): writes the ``replan`` section of bench/RESULTS.md.

Today's code (``--base DIR``, a worktree of the commit this branch started from) and this
tree, measured in the same run, alternating, each in its own long-lived process (the serve
mode of this script, with ``PYTHONPATH`` at its tree):

- ``door warm``: the door planned from its own previous plan (one ``Planner``);
- ``door cold``: from the initial guess, by a fresh ``Planner`` (after imports);
- ``door replan``: from the running plan's remainder at a switch sample, in process, as the
  solver process does it (``runtime.service.worker.replan_job``: ``plan_state``,
  ``replan_request``, ``remainder`` as the warm start);
- ``door replan in the loop``: the same through the streamer's ``Replanner`` (a spawned,
  niced solver process, primed as the streamer primes it), timed as the streamer times it:
  submission to a plan checked again as that tree's streamer checks it (``verified_replan``
  where it exists, else ``check_plan``: id, independent verifier) and scheduled;
  once at nice 10 (the niceness shipped before) and once at nice 0 (``ReplanSettings.nice`` now);
- the time split of door cold / warm / replan (``--split``, each side in a fresh process);
- ``family``: every member of the generated family (``bench/scenario_family.py``) planned
  cold, ``--family-rounds`` times per side (each member's median wall and CPU time, then their
  median and p95 over the members; and the largest change of the plan's duration).

"idle" is the machine as it is (the load averages are printed); "busy" adds two spinning
``python -c 'while 1: pass'`` processes, started here and killed at the end.

Usage: python bench/replan_bench.py --base DIR [--rounds N] [--family] [--family-busy] [--family-rounds N] [--no-write]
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

from results_md import load, ms, publish, quantile  # the bench folder: this script's own
from serve_side import ServeProcess

HERE = Path(__file__).resolve().parent
SWITCHES = (0.2, 0.35, 0.5, 0.65, 0.8)  # switch samples, as a share of the door plan's samples


# ---- the serve mode: one tree's planner, commands on stdin, one JSON line per answer ---------
def serve(tree: Path) -> int:
    sys.path.insert(0, str(tree))
    sys.path.insert(1, str(HERE))
    from planner.threads import pin_environment

    pin_environment()
    import msgspec

    from planner.api import Planner
    from planner.documents.plan_document import PlanDocument
    from planner.replan import plan_state, remainder, replan_request
    from planner.request.parse import load_request, request_from_table
    from runtime.streaming import replanning
    from runtime.streaming.replanning import Replanner
    from runtime.streaming.schedule import build_schedule, check_plan

    # isort: split
    # after the tree's own packages: scenario_family puts this script's tree first on the path,
    # which is undone at once (the spawned solver processes must import the served tree too)
    from scenario_family import DEFAULT_SEED, family

    sys.path[:] = [str(tree)] + [p for p in sys.path if p not in (str(tree), str(HERE.parent))]
    door = load_request(tree / "configs/scenarios/door.toml")
    planner = Planner()
    first = planner.plan(door)
    running = PlanDocument.from_json(msgspec.json.encode(first.plan), "running plan")
    members = dict(family(DEFAULT_SEED))
    replanner = Replanner(nice=10)  # the niceness shipped before issue 23 (ReplanSettings.nice is 0 since)
    replanner.prime(running)
    replanner0 = Replanner(nice=0)
    prepare = getattr(replanning, "verified_replan", None)  # (doc, JSON) from the solver process's bytes
    replanner0.prime(running)

    def plan_out(result: Any, t0: float) -> dict[str, Any]:
        wall = time.perf_counter() - t0
        plan = result.plan or {}
        solver = plan.get("solver", {})
        return {"wall": wall, "status": result.status.value, "duration": plan.get("duration"), "id": plan.get("id"),
                "socps": solver.get("socps"), "ipm": solver.get("iterations")}

    def op(cmd: dict[str, Any]) -> dict[str, Any]:
        what = cmd["op"]
        if what == "warm":
            t0 = time.perf_counter()
            return plan_out(planner.plan(door, warm_start=first.plan), t0)
        if what == "cold":
            fresh = Planner()
            t0 = time.perf_counter()
            return plan_out(fresh.plan(door), t0)
        if what == "replan":
            t0 = time.perf_counter()
            state = plan_state(running, int(cmd["share"] * len(running.samples.t)))
            request = request_from_table(replan_request(running, state), allow_paths=False)
            result = planner.plan(request, rate_hz=float(running.samples.rate_hz), time_limit_s=10.0, warm_start=remainder(running, state))
            return plan_out(result, t0)
        if what in ("loop", "loop0"):
            t0 = time.perf_counter()
            body = (replanner if what == "loop" else replanner0).submit(running, int(cmd["share"] * len(running.samples.t)), None, None, 10.0).result(timeout=60.0)
            t1 = time.perf_counter()
            if prepare is not None:  # the streamer's own check of a replan, in trees that have one
                doc, _ = prepare(body)
            else:
                doc = check_plan(PlanDocument.from_json(body, "replan"))
            build_schedule(doc)
            t2 = time.perf_counter()
            return {"wall": t2 - t0, "check": t2 - t1, "status": doc.status.value, "duration": doc.duration, "id": doc.id,
                    "socps": doc.solver.get("socps"), "ipm": doc.solver.get("iterations"), "solver_wall": doc.solver.get("wall_time_s")}
        if what == "family":
            request = request_from_table(members[cmd["name"]])
            c0, t0 = time.process_time(), time.perf_counter()
            out = plan_out(Planner().plan(request), t0)
            return {**out, "cpu": time.process_time() - c0}
        if what == "where":  # which tree's planner this process and its solver process import
            return {"here": _planner_file(), "runtime": replanning.__file__, "solver": replanner._pool.submit(_planner_file).result(timeout=60.0)}
        if what == "names":
            return {"names": list(members)}
        raise ValueError(f"op: {what!r}")

    print(json.dumps({"ready": True}), flush=True)
    try:
        for line in sys.stdin:
            cmd = json.loads(line)
            if cmd["op"] == "quit":
                break
            try:
                print(json.dumps(op(cmd)), flush=True)
            except Exception as exc:  # reported, the bench goes on
                print(json.dumps({"error": f"{type(exc).__name__}: {exc}"[:300]}), flush=True)
    finally:
        replanner.close()
        replanner0.close()
    return 0


def _planner_file() -> str:
    import planner

    return str(planner.__file__)


def split(tree: Path, runs: int) -> int:
    """The time split of door cold / warm / replan in this tree (one JSON line): Clarabel setup,
    solve and data updates, SOCP assembly, references, the guess, the plan document with its
    verification (and the verification alone), medians of ``runs``."""
    sys.path.insert(0, str(tree))
    from planner.threads import pin_environment

    pin_environment()
    import clarabel
    import msgspec

    import planner.solvers.socp as socp
    import planner.solvers.solve as solve
    import planner.verification as verification
    from planner.api import Planner
    from planner.documents.plan_document import PlanDocument
    from planner.replan import plan_state, remainder, replan_request
    from planner.request.parse import load_request, request_from_table

    acc: dict[str, float] = {}

    def add(key: str, dt: float) -> None:
        acc[key] = acc.get(key, 0.0) + dt

    def timed(owner: Any, name: str, key: str) -> None:
        inner = getattr(owner, name)

        def wrapper(*a: Any, **kw: Any) -> Any:
            t = time.perf_counter()
            try:
                return inner(*a, **kw)
            finally:
                add(key, time.perf_counter() - t)

        setattr(owner, name, wrapper)

    timed(socp.SocpTranscription, "program", "assembly")
    timed(socp.SocpTranscription, "reference", "reference")
    timed(solve, "_document", "document and verification")
    timed(verification, "verify_document", "verification")
    timed(solve, "initial_guess", "guess")
    real = clarabel.DefaultSolver

    class Solver:
        def __init__(self, *a: Any) -> None:
            t = time.perf_counter()
            self.s = real(*a)
            add("clarabel setup", time.perf_counter() - t)

        def solve(self) -> Any:
            t = time.perf_counter()
            r = self.s.solve()
            add("clarabel solve", time.perf_counter() - t)
            return r

        def update(self, **kw: Any) -> None:
            t = time.perf_counter()
            self.s.update(**kw)
            add("clarabel update", time.perf_counter() - t)

        def __getattr__(self, name: str) -> Any:
            return getattr(self.s, name)

    clarabel.DefaultSolver = Solver
    door = load_request(tree / "configs/scenarios/door.toml")
    planner = Planner()
    first = planner.plan(door)
    running = PlanDocument.from_json(msgspec.json.encode(first.plan), "running plan")
    state = plan_state(running, len(running.samples.t) // 2)
    request = request_from_table(replan_request(running, state), allow_paths=False)
    cases = {"cold": lambda: Planner().plan(door), "warm": lambda: planner.plan(door, warm_start=first.plan),
             "replan": lambda: planner.plan(request, rate_hz=float(running.samples.rate_hz), warm_start=remainder(running, state))}
    out: dict[str, dict[str, float]] = {}
    for name, case in cases.items():
        per: dict[str, list[float]] = {}
        for _ in range(runs):
            acc.clear()
            t0 = time.perf_counter()
            case()
            acc["wall"] = time.perf_counter() - t0
            for key, v in acc.items():
                per.setdefault(key, []).append(v)
        out[name] = {key: statistics.median(v) for key, v in per.items()}
    print(json.dumps(out), flush=True)
    return 0


SPLIT_KEYS = ("clarabel solve", "clarabel setup", "clarabel update", "assembly", "reference", "guess", "document and verification",
              "verification")


def split_table(tree_of: dict[str, Path], runs: int) -> list[str]:
    got = {}
    for side, tree in tree_of.items():
        env = {**os.environ, "PYTHONPATH": str(tree)}
        done = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--split", str(tree), "--rounds", str(runs)], cwd=tree, env=env,
                              capture_output=True, text=True, timeout=600)
        got[side] = json.loads(done.stdout.strip().splitlines()[-1])
    lines = ["| case | side | wall | " + " | ".join(SPLIT_KEYS) + " | rest |", "|---|---|---|" + "---|" * (len(SPLIT_KEYS) + 1)]
    for case in ("cold", "warm", "replan"):
        for side in tree_of:
            d = got[side][case]
            wall = d["wall"]
            parts = [d.get(k, 0.0) for k in SPLIT_KEYS]
            rest = wall - sum(p for k, p in zip(SPLIT_KEYS, parts, strict=True) if k != "verification")
            lines.append(f"| {case} | {side} | {ms(wall)} | " + " | ".join(f"{ms(p)} ({100 * p / wall:.0f} %)" for p in parts)
                         + f" | {ms(rest)} ({100 * rest / wall:.0f} %) |")
    return lines


# ---- the driver -------------------------------------------------------------------------------
class Side(ServeProcess):
    """A serve process of one tree, checked to import that tree's planner in every process."""

    def __init__(self, name: str, tree: Path) -> None:
        super().__init__(name, Path(__file__).resolve(), tree)
        where = self.ask(op="where")
        for key in ("here", "runtime", "solver"):
            if not str(where.get(key, "")).startswith(str(tree)):
                raise RuntimeError(f"{name}: the {key} process imports the planner from {where.get(key)}, not from {tree}")


def spinners(n: int = 2) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(n)]


def stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


def rounds(sides: list[Side], n: int, ops: list[str]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """``n`` rounds; in each, every op on each side in turn (the order of the sides alternates)."""
    out: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in range(n):
        order = sides if r % 2 == 0 else sides[::-1]
        for what in ops:
            for share in (SWITCHES if what in ("replan", "loop", "loop0") else (None,)):
                for side in order:
                    res = side.ask(op=what, **({"share": share} if share is not None else {}))
                    out.setdefault((side.name, what), []).append(res)
        print(f"round {r + 1}/{n} done (load {load()})", flush=True)
    return out


LABELS = {"warm": "door warm (in process)", "cold": "door cold (fresh Planner, in process)",
          "replan": "door replan from the remainder (in process)", "loop": "door replan in the loop (Replanner at nice 10, checked)",
          "loop0": "door replan in the loop, Replanner at nice 0"}


def table(res: dict[tuple[str, str], list[dict[str, Any]]], ops: list[str]) -> list[str]:
    lines = ["| measure | base median | base p95 | branch median | branch p95 | median ratio | base SOCPs / IPM its | branch SOCPs / IPM its | n | errors |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for what in ops:
        cells = []
        counts = []
        errors = 0
        n = 0
        for side in ("base", "branch"):
            rs = res.get((side, what), [])
            ok = [r for r in rs if "error" not in r]
            errors += len(rs) - len(ok)
            walls = [r["wall"] for r in ok]
            n = len(walls)
            cells.append((statistics.median(walls), quantile(walls, 0.95)) if walls else (float("nan"), float("nan")))
            soc = [r.get("socps") for r in ok if r.get("socps") is not None]
            ipm = [r.get("ipm") for r in ok if r.get("ipm") is not None]
            counts.append(f"{statistics.median(soc):g} / {statistics.median(ipm):g}" if soc else "–")
        ratio = cells[1][0] / cells[0][0] if cells[0][0] else float("nan")
        lines.append(f"| {LABELS[what]} | {ms(cells[0][0])} | {ms(cells[0][1])} | {ms(cells[1][0])} | {ms(cells[1][1])} | "
                     f"{ratio:.2f}x | {counts[0]} | {counts[1]} | {n} | {errors} |")
    return lines


def p95_of(res: dict[tuple[str, str], list[dict[str, Any]]], side: str, what: str) -> float:
    walls = [r["wall"] for r in res.get((side, what), []) if "error" not in r]
    return quantile(walls, 0.95) if walls else float("nan")


def median_of(res: dict[tuple[str, str], list[dict[str, Any]]], side: str, what: str) -> float:
    walls = [r["wall"] for r in res.get((side, what), []) if "error" not in r]
    return statistics.median(walls) if walls else float("nan")


def targets(res: dict[tuple[str, str], list[dict[str, Any]]], busy: bool) -> str:
    """The issue's targets beside this run's numbers (branch; base in brackets)."""
    loop_limit = 0.5 if busy else 0.15

    def both(f: Any, what: str) -> str:
        return f"{ms(f(res, 'branch', what))} ({ms(f(res, 'base', what))})"

    line = (f"Targets (issue 23 §4), branch (base): door replan in the loop p95 <= {ms(loop_limit)}: {both(p95_of, 'loop')} at nice 10, "
            f"{both(p95_of, 'loop0')} at nice 0")
    if not busy:
        line += f"; door warm <= 50 ms: {both(median_of, 'warm')}; door cold <= 150 ms: {both(median_of, 'cold')} (medians)"
    return line + "."


def check_share(res: dict[tuple[str, str], list[dict[str, Any]]]) -> str:
    parts = []
    for side in ("base", "branch"):
        ok = [r for r in res.get((side, "loop"), []) if "error" not in r]
        if ok:
            parts.append(f"{side}: the solver process's plan call {ms(statistics.median(r['solver_wall'] for r in ok))}, "
                         f"check and schedule {ms(statistics.median(r['check'] for r in ok))} median of "
                         f"{ms(statistics.median(r['wall'] for r in ok))}")
    return "; ".join(parts)


def same_plans(res: dict[tuple[str, str], list[dict[str, Any]]], ops: list[str]) -> str:
    out = []
    for what in ops:
        b = [(r.get("duration"), r.get("id")) for r in res.get(("base", what), []) if "error" not in r]
        m = [(r.get("duration"), r.get("id")) for r in res.get(("branch", what), []) if "error" not in r]
        if not b or not m:
            continue
        dd = max(abs((x[0] or 0) - (y[0] or 0)) for x, y in zip(b, m, strict=False))
        same = sum(1 for x, y in zip(b, m, strict=False) if x[1] == y[1])
        out.append(f"{what}: largest duration change {dd:.4f} s, the same plan id in {same}/{min(len(b), len(m))}")
    return "; ".join(out)


def family_run(sides: list[Side], repeats: int) -> tuple[list[str], dict[str, Any]]:
    """Every member ``repeats`` times per side (sides alternating); per member the median wall
    and CPU time, then the median and p95 over the members of those."""
    names = sides[0].ask(op="names")["names"]
    runs: dict[str, list[list[dict[str, Any]]]] = {s.name: [[] for _ in names] for s in sides}
    for k in range(repeats):
        for i, name in enumerate(names):
            for side in (sides if (i + k) % 2 == 0 else sides[::-1]):
                runs[side.name][i].append({**side.ask(op="family", name=name), "name": name})
    got = {side: [dict(rs[0], wall=statistics.median(r["wall"] for r in rs), cpu=statistics.median(r.get("cpu", r["wall"]) for r in rs))
                  for rs in per] for side, per in runs.items()}
    lines = []
    stats: dict[str, Any] = {}
    for side in ("base", "branch"):
        rs = got[side]
        ok = [r for r in rs if "error" not in r and r["status"] == "optimal"]
        walls, cpus = [r["wall"] for r in ok], [r["cpu"] for r in ok]
        stats[side] = (statistics.median(walls), quantile(walls, 0.95), statistics.median(cpus), quantile(cpus, 0.95), len(ok), len(rs))
    changes = []
    for b, m in zip(got["base"], got["branch"], strict=True):
        if b.get("duration") is not None and m.get("duration") is not None:
            changes.append((m["duration"] / b["duration"] - 1, b["name"]))
        elif (b.get("duration") is None) != (m.get("duration") is None):
            changes.append((float("inf") if m.get("duration") is None else float("-inf"), b["name"] + " (solved by one side only)"))
    worst = max(changes, key=lambda c: c[0]) if changes else (0.0, "–")
    ids = sum(1 for b, m in zip(got["base"], got["branch"], strict=True) if b.get("id") and b.get("id") == m.get("id"))
    for side in ("base", "branch"):
        med, p95, cmed, cp95, solved, n = stats[side]
        lines.append(f"| family cold ({side}) | {ms(med)} | {ms(p95)} | {ms(cmed)} | {ms(cp95)} | {solved}/{n} solved |")
    stats["worst"] = worst
    stats["ids"] = ids
    stats["n"] = len(names)
    return lines, stats


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--serve", metavar="TREE", help=argparse.SUPPRESS)
    ap.add_argument("--split", metavar="TREE", help=argparse.SUPPRESS)
    ap.add_argument("--base", type=Path, help="worktree of today's code (the baseline)")
    ap.add_argument("--rounds", type=int, default=4, help="rounds per load (each: warm, cold, replan and loop at 5 switch points)")
    ap.add_argument("--family", action="store_true", help="the family, cold, idle")
    ap.add_argument("--family-busy", action="store_true", help="the family also with both cores busy")
    ap.add_argument("--family-rounds", type=int, default=3, help="times each family member is planned per side (its median counts)")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    if args.serve:
        return serve(Path(args.serve))
    if args.split:
        return split(Path(args.split), args.rounds)
    if args.base is None:
        ap.error("--base DIR is required")
    t_start = time.time()
    branch_tree = HERE.parent
    base_rev = subprocess.run(["git", "-C", str(args.base), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    rev = subprocess.run(["git", "-C", str(branch_tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    ops = ["warm", "cold", "replan", "loop", "loop0"]
    sides = [Side("base", args.base.resolve()), Side("branch", branch_tree)]
    md = ["## Replans on a busy machine (`bench/replan_bench.py`, issue 23 §4)", "",
          f"Machine: {platform.machine()}, Python {platform.python_version()}, 2 cores shared with other engineers' work; "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}. Base = `{base_rev}` (today's main), branch = `{rev}`; each in its own "
          "process, measured alternately in the same run. Replans at 5 switch points (20-80 % of the door plan); "
          "`loop` = through the streamer's `Replanner` (spawned, nice 10 as shipped before; `loop0` nice 0, shipped now), submission to a re-verified, scheduled plan.", ""]
    try:
        for label, busy in (("idle", False), ("busy", True)):
            spin = spinners() if busy else []
            try:
                time.sleep(1.0 if busy else 0.0)
                before = load()
                res = rounds(sides, args.rounds, ops)
                after = load()
                md += [f"### {label}" + (" (two spinning processes started by the bench)" if busy else
                                         " (the machine as it is: other engineers' work runs beside, see the load)"), "",
                       f"Load average (1 / 5 / 15 min) before {before}, after {after}.", ""]
                md += table(res, ops)
                md += ["", targets(res, busy), "", f"Loop: {check_share(res)}.", "", f"Plans: {same_plans(res, ops)}.", ""]
                if not busy:
                    md += [f"Time split (medians of {2 * args.rounds + 1} runs, each side in a fresh process, functions timed with "
                           f"`perf_counter` wrappers; load before {load()}; the shares do not add up to 100 %: the verification is "
                           "inside the document's time, and \"rest\" is pre-checks, transcription set-up, the conic program's own "
                           "assembly of A and the cones, resampling):", ""]
                    md += split_table({"base": args.base.resolve(), "branch": branch_tree}, 2 * args.rounds + 1) + [""]
                if args.family and (not busy or args.family_busy):
                    fl, st = family_run(sides, args.family_rounds)
                    md += [f"Family ({st['n']} members, seed of `bench/scenario_family.py`), cold, each member {args.family_rounds} times "
                           f"per side (its median; then median and p95 over the members), load after {load()}:", "",
                           "| measure | median wall | p95 wall | median CPU | p95 CPU | solved |", "|---|---|---|---|---|---|"] + fl
                    w = st["worst"]
                    md += ["", f"Largest plan-duration change, branch vs base: {100 * w[0]:+.3f} % ({w[1]}); the same plan id in "
                           f"{st['ids']}/{st['n']}. Target: family p95 <= 500 ms.", ""]
            finally:
                stop(spin)
    finally:
        for s in sides:
            s.close()
    publish("replan", md, t_start, write=not args.no_write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
