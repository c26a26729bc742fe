"""``atugv plan`` and ``atugv plot``.

Exit codes: 0 plan written, 2 bad input, 3 infeasible, 4 solver failure (also a plan that fails
verification, unless ``--force``). Nothing is written for a bad input; plans are written
atomically.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from planner.errors import BadInput, Infeasible, SolverFailure

EXIT_BY_STATUS = {"optimal": 0, "infeasible": Infeasible.exit_code, "failed": SolverFailure.exit_code}


def verify_into(plan: dict[str, Any]) -> bool:
    """Verify ``plan`` with the independent checker; record the verdict in ``plan``; a plan
    that fails keeps (or gets) status ``failed``."""
    from planner.verify import verify_document

    report = verify_document(plan)
    plan["verification"] = report.to_dict()
    if not report.passed:
        plan["status"] = "failed"
        failed = ", ".join(report.failed_checks)
        plan["message"] = (plan.get("message", "") + f"; verification failed: {failed}").lstrip("; ")
    return report.passed


def summary_lines(plan: dict[str, Any]) -> list[str]:
    solver = plan.get("solver", {})
    ver = plan.get("verification", {})
    lines = [
        f"status      {plan['status']}  ({plan.get('message', '')})",
        f"method      {plan['method']}  objective {plan['objective']}",
        f"duration    {plan['duration']:.3f} s  ({len(plan['samples']['t'])} samples at {plan['samples']['rate_hz']:g} Hz)",
        f"solver      {solver.get('name')}  {solver.get('return_status', '')}  iterations {solver.get('iterations')}  "
        f"solve {solver.get('solve_time_s', 0.0) * 1e3:.1f} ms  build {solver.get('build_time_s', 0.0) * 1e3:.0f} ms",
        f"active      {', '.join(plan.get('active_constraints') or []) or '-'}",
        f"verified    {ver.get('status', 'not checked')}",
    ]
    if plan.get("phases"):
        lines.append("phases      " + "  ".join(f"[{p['region']}] {p['t0']:.2f}-{p['t1']:.2f} s" for p in plan["phases"]))
    return lines


def _plan(args: argparse.Namespace) -> int:
    from planner.api import Planner
    from planner.plan_file import read_plan, write_plan
    from planner.request import load_request

    request = load_request(args.spec)
    warm = read_plan(args.warm_start) if args.warm_start else None
    if args.duration is not None and args.method != "linear":
        raise BadInput("--duration: only with --method linear (use objective.duration for minimum effort)")
    result = Planner().plan(request, method=args.method, rate_hz=args.rate, duration=args.duration, warm_start=warm)
    if result.plan is None:
        print(f"status      {result.status.value}\n{result.message}")
        return EXIT_BY_STATUS[result.status.value]
    plan = result.plan
    passed = verify_into(plan)
    for line in summary_lines(plan):
        print(line)
    if not passed:
        for chk in plan["verification"].get("checks", []):
            if not chk.get("passed", True) and not chk.get("skipped"):
                print(f"  failed {chk.get('name')}: {chk.get('message', '')}")
    write = plan["status"] == "optimal" or args.force
    if args.output and write:
        write_plan(args.output, plan)
        print(f"wrote       {args.output}")
    elif args.output:
        print(f"not written {args.output} (status {plan['status']}; --force writes it anyway)")
    if args.plot and write:
        from planner.plots import plot_plan

        for path in plot_plan(plan, args.plot):
            print(f"plot        {path}")
    return EXIT_BY_STATUS[plan["status"]]


def _plot(args: argparse.Namespace) -> int:
    from planner.plan_file import read_plan
    from planner.plots import plot_plan

    plan = read_plan(args.plan)
    prefix = args.out or str(Path(args.plan).with_suffix(""))
    for path in plot_plan(plan, prefix):
        print(path)
    return 0


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("plan", help="plan a corridor/goal request (writes a verified plan)")
    p.add_argument("spec", type=Path, help="request file (TOML or JSON)")
    p.add_argument("-o", "--output", type=Path, default=None, metavar="PLAN.json")
    p.add_argument("--plot", default=None, metavar="PREFIX", help="write PREFIX_xy.png, _coordinates.png, _top.png")
    p.add_argument("--method", choices=("ocp", "linear"), default="ocp")
    p.add_argument("--rate", type=float, default=50.0, metavar="HZ", help="sample rate of the plan (default 50)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="t_f of the linear baseline (default: fastest feasible)")
    p.add_argument("--warm-start", type=Path, default=None, metavar="PLAN.json", help="initial guess from a previous plan")
    p.add_argument("--force", action="store_true", help="write the plan even if it failed")
    p.set_defaults(handler=_plan)

    p = subparsers.add_parser("plot", help="plot a plan file")
    p.add_argument("plan", type=Path)
    p.add_argument("--out", default=None, metavar="PREFIX")
    p.set_defaults(handler=_plot)
