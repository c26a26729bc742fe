"""``atugv plan`` and ``atugv plot``.

Exit codes: 0 plan written, 2 bad input, 3 infeasible, 4 solver failure (also a plan that fails
verification, unless ``--force``). Nothing is written for a bad input; plans are written
atomically.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from planner.atomic import check_writable
from planner.errors import BadInput, Infeasible, SolverFailure
from planner.verdict import verify_into

EXIT_BY_STATUS = {"optimal": 0, "infeasible": Infeasible.exit_code, "failed": SolverFailure.exit_code}


def summary_lines(plan: dict[str, Any]) -> list[str]:
    """The summary ``atugv plan`` prints: only what the plan says (no empty brackets, no
    region where the method assigns none)."""
    solver = plan.get("solver", {})
    ver = plan.get("verification", {})
    lb = solver.get("lower_bound_s")
    message = plan.get("message") or ""
    solver_parts = [str(solver.get("name")), solver.get("return_status") or "", f"iterations {solver.get('iterations')}",
                    f"solve {solver.get('solve_time_s', 0.0) * 1e3:.1f} ms", f"build {solver.get('build_time_s', 0.0) * 1e3:.0f} ms"]
    if isinstance(solver.get("wall_time_s"), (int, float)):
        solver_parts.append(f"wall {solver['wall_time_s'] * 1e3:.0f} ms")
    lines = [
        f"status      {plan['status']}" + (f"  ({message})" if message.strip() and message != plan["status"] else ""),
        f"method      {plan['method']}  objective {plan['objective']}",
        f"duration    {plan['duration']:.3f} s  ({len(plan['samples']['t'])} samples at {plan['samples']['rate_hz']:g} Hz)"
        + (f"  lower bound {lb:.3f} s" if isinstance(lb, (int, float)) else ""),
        "solver      " + "  ".join(part for part in solver_parts if part),
        f"active      {', '.join(plan.get('active_constraints') or []) or '-'}",
        f"verified    {ver.get('status', 'not checked')}",
    ]
    phases = plan.get("phases") or []
    if phases and all(p.get("region") is None for p in phases):
        lines.append(f"phases      {len(phases)}: " + "  ".join(f"{p['t0']:.2f}-{p['t1']:.2f} s" for p in phases)
                     + f" (no corridor region assigned: method {plan['method']})")
    elif phases:
        lines.append("phases      " + "  ".join(f"[{'-' if p.get('region') is None else p['region']}] {p['t0']:.2f}-{p['t1']:.2f} s"
                                               for p in phases))
    return lines


class TerminalProgress:
    """Prints solver progress to stderr on a terminal, once a solve has run for ``after_s``."""

    def __init__(self, stream: Any = None, after_s: float = 1.0) -> None:
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()
        self.after_s = after_s
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())

    def __call__(self, stage: str, iteration: int, duration: float, violation: float) -> None:
        if self.enabled and time.perf_counter() - self.t0 >= self.after_s:
            print(f"  {stage} iteration {iteration}: duration {duration:.3f} s, violation {violation:.2e} "
                  f"({time.perf_counter() - self.t0:.1f} s)", file=self.stream, flush=True)


def _is_batch(args: argparse.Namespace) -> bool:
    """Several requests, a folder or a glob of them, or ``-o`` an existing folder."""
    specs = [str(s) for s in args.spec]
    return (len(specs) > 1 or any(Path(s).is_dir() or set("*?[") & set(s) for s in specs) or args.report is not None
            or args.jobs is not None or args.scheduler is not None or (args.output is not None and Path(args.output).is_dir()))


def _plan(args: argparse.Namespace) -> int:
    if _is_batch(args):
        from planner.batch.plan_batch import run_plan_batch

        return run_plan_batch(args)
    args.spec = args.spec[0]
    from planner.api import Planner
    from planner.configs import scenario_path
    from planner.documents.plan_document import read_plan
    from planner.documents.plan_file import BINARY_SUFFIX, write_plan
    from planner.request.parse import load_request

    request = load_request(scenario_path(args.spec, "request"))
    warm = read_plan(args.warm_start) if args.warm_start else None
    # outputs checked before the solve, so that a plan is never written without its plots
    if args.output:
        check_writable(args.output)
    if args.plot:
        from planner.views.figure_names import PLAN_FIGURES, figure_path

        for figure in PLAN_FIGURES:
            check_writable(figure_path(args.plot, figure))
    if args.duration is not None and args.method != "linear":
        raise BadInput("--duration: only with --method linear (use objective.duration for minimum effort)")
    # the binary sibling is written from the planner's own arrays (the 124-cell door: 0.7 s
    # instead of 2.7 s of lists and 1.4 s of packing them); JSON is written fastest from lists
    binary = bool(args.output) and str(args.output).endswith(BINARY_SUFFIX)
    result = Planner().plan(request, method=args.method, rate_hz=args.rate, duration=args.duration, warm_start=warm,
                            time_limit_s=args.time_limit, polish=args.polish, quality=args.quality, progress=TerminalProgress(),
                            sample_arrays=binary)
    if result.info.get("warm_start", "used") != "used":
        print(f"warm start  {result.info['warm_start']}")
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
    else:
        print(f"not written (no -o given; `-o {Path(args.spec).stem}.json` writes the plan there)")
    if args.plot and write:
        from planner.views.plots import plot_plan

        for path in plot_plan(plan, args.plot):
            print(f"plot        {path}")
    return EXIT_BY_STATUS[plan["status"]]


def _point(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres, got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"expected finite X,Y, got {text!r}")
    return x, y


def _regions(args: argparse.Namespace) -> int:
    import time

    from planner.atomic import write_json_atomic
    from planner.constraints import narrowest_width
    from planner.maps.occupancy import load_any_map
    from planner.maps.regions import corridor_from_map, settings_for
    from planner.model.vehicle import load_vehicle

    vehicle = load_vehicle(args.vehicle)
    t0 = time.perf_counter()
    grid = load_any_map(args.map, unknown=args.unknown)
    t1 = time.perf_counter()
    w_min = narrowest_width(vehicle, vehicle.limits.clearance)
    found = corridor_from_map(grid, args.start, args.goal, w_min, settings_for(vehicle))
    t2 = time.perf_counter()
    h, w = grid.shape
    print(f"map         {args.map}  {w} x {h} pixels at {grid.resolution:g} m  (read in {1e3 * (t1 - t0):.0f} ms)")
    print(f"vehicle     {vehicle.name}  minimum width {w_min:.3f} m")
    length = float(np.linalg.norm(np.diff(found.route, axis=0), axis=1).sum())
    gap, at = found.bottleneck
    print(f"route       {length:.2f} m, narrowest gap {gap:.3f} m at ({at[0]:.2f}, {at[1]:.2f})")
    print(f"regions     {len(found.regions)} in {1e3 * (t2 - t1):.0f} ms; edges {[len(r) for r in found.regions]}")
    print(f"overlaps    {', '.join(f'{o:.2f}' for o in found.overlaps) or '-'} m (each >= {w_min:.3f})")
    if args.output:
        write_json_atomic(args.output, {"corridor": found.to_tables()})
        print(f"wrote       {args.output}")
    if args.plot:
        from planner.views.plots import plot_regions

        print(f"plot        {plot_regions(grid, found, args.plot)}")
    return 0


def _plot(args: argparse.Namespace) -> int:
    from planner.documents.plan_document import read_plan
    from planner.views.plots import plot_plan

    plan = read_plan(args.plan)
    prefix = args.plot or str(Path(args.plan).with_suffix(""))
    for path in plot_plan(plan, prefix):
        print(path)
    return 0


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be > 0 s, got {text}")
    return value


def register(subparsers: Any) -> None:
    """``atugv plan``, ``atugv regions``, ``atugv plot``."""
    register_plan(subparsers)
    _register_regions_and_plot(subparsers)


def register_plan(subparsers: Any) -> None:
    """``atugv plan`` alone (``atugv_cli`` builds only it when it is the command asked for)."""
    from planner.cli_options import add_output
    from planner.settings import DEFAULT_METHOD, METHOD_HELP, METHODS, PLAN_RATE_HZ, PlannerSettings, Quality

    defaults = PlannerSettings()
    p = subparsers.add_parser("plan", help="plan a corridor/goal request, or a batch of them (writes verified plans)",
                              description="Plan one request (exit 0 planned and verified, 2 bad input, 3 infeasible, 4 failed) "
                                          "or a batch: several requests, folders or globs with -o DIR, one DIR/NAME.json each "
                                          "(exit 0 every request has its verified plan in DIR, 1 some has not, 2 bad arguments).")
    p.add_argument("spec", type=Path, nargs="+", metavar="REQUEST",
                   help="request file (TOML or JSON), shipped scenario name (e.g. door); several, folders or globs: a batch")
    add_output(p, "plan", "PLAN.json|DIR", type=Path,
               help="write the plan here (atomically); a batch: the folder of its plans; without it a single plan is only "
                    "summarized, not written")
    p.add_argument("--report", default=None, metavar="REPORT.json", help="a batch: write its summary as JSON here (atomically; default: none)")
    p.add_argument("--plot", default=None, metavar="PREFIX", help="write the figures PREFIX_xy.png, PREFIX_coordinates.png, "
                   "PREFIX_top.png (PREFIX.png for a figure whose name PREFIX already ends in)")
    p.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD, help=METHOD_HELP)
    p.add_argument("--rate", type=float, default=PLAN_RATE_HZ, metavar="HZ", help="sample rate of the plan")
    p.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                   help="t_f of the linear baseline, with --method linear (default: fastest feasible)")
    p.add_argument("--warm-start", type=Path, default=None, metavar="PLAN.json", help="initial guess from a previous plan")
    p.add_argument("--time-limit", type=_positive_seconds, default=defaults.time_limit_s, metavar="SECONDS",
                   help="answer within this many seconds")
    p.add_argument("--polish", action="store_true", help="also run IPOPT from the convex plan; keep it when verified and shorter")
    p.add_argument("--quality", choices=[q.value for q in Quality], default=defaults.quality.value,
                   help="discretization: fast (12 segments per phase, refined up to 24) or best (24, up to 48)")
    p.add_argument("--force", action="store_true", help="write the plan even if it failed")
    from planner.batch.cli_args import add_cluster_args
    from planner.settings import BatchSettings

    add_cluster_args(p, f"fewer than {BatchSettings().plan_min_tasks} requests")
    p.set_defaults(handler=_plan)


def _register_regions_and_plot(subparsers: Any) -> None:
    from planner.cli_options import add_alias, add_output
    from planner.configs import RIG_VEHICLE_HELP, rig_vehicle

    p = subparsers.add_parser("regions", help="the corridor a map gives for a vehicle, start and goal (no planning)",
                              description="Route and convex free regions on an occupancy-grid map (docs/planner.md, "
                                          "'Planning on a map'); exit 0 found, 2 bad input, 3 no corridor (names the gap).")
    p.add_argument("map", type=Path, help="map_server YAML file, or a floor plan (TOML/JSON: boundary, obstacles)")
    p.add_argument("--vehicle", default=rig_vehicle(), metavar="NAME",
                   help=f"vehicle name or file (default %(default)s: the {RIG_VEHICLE_HELP}; the walkthrough's "
                        "door scenario uses seven_cell)")
    p.add_argument("--start", type=_point, required=True, metavar="X,Y", help="start translation (metres)")
    p.add_argument("--goal", type=_point, required=True, metavar="X,Y", help="goal translation (metres)")
    p.add_argument("--unknown", choices=("obstacle", "free"), default="obstacle", help="what unknown pixels count as")
    p.add_argument("--plot", default=None, metavar="PREFIX",
                   help="write the figure PREFIX_regions.png (PREFIX.png when PREFIX already ends in 'regions'): "
                        "the map, the route, the numbered regions")
    add_output(p, "regions", "CORRIDOR.json", type=Path,
               help="write the corridor as request tables ({\"corridor\": [{\"vertices\": ...}]})")
    p.set_defaults(handler=_regions)

    p = subparsers.add_parser("plot", help="plot a plan file",
                              description="Draw a plan file's figures: the cells' paths (PREFIX_xy.png), the motion's "
                                          "coordinates over time (PREFIX_coordinates.png) and top views of the vehicle "
                                          "(PREFIX_top.png). Exit 0 written, 2 bad input (an unreadable plan, an "
                                          "unwritable figure).")
    p.add_argument("plan", type=Path, metavar="PLAN.json", help="the plan file to draw")
    plot = p.add_argument("--plot", default=None, metavar="PREFIX",
                          help="write PREFIX_xy.png, PREFIX_coordinates.png, PREFIX_top.png (default: the plan's path without .json)")
    add_alias(p, plot, "--out", command="plot")
    p.set_defaults(handler=_plot)
