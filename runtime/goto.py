"""``atugv goto TARGET [--corridor REQUEST]``: bring the live vehicle to a pose, from wherever it is.

TARGET is a plan file (go to its start: homing before ``atugv stream PLAN``), a request or
scenario file (go to its start) or a pose file (a table of the six coordinates, as a
request's ``start``; needs ``--corridor``). The corridor, vehicle and limits come from
``--corridor REQUEST`` when given, else from TARGET's own request.

Steps: read the motion capture of every cell and fit the six coordinates (``start =
"current"``, ``runtime.measured_state``; refused when a cell has no fresh pose, the vehicle
moves, or it is not in an affine shape); when every cell is already within
``--start-tolerance`` of the target, stop there (exit 0, nothing streamed); else ask the
planner service for a plan from the fitted start to the target (verified by the service),
stream it with the streamer's pre-flight, and report. ``--plan-out`` keeps the plan.

Exit codes: those of ``atugv stream`` (0 arrived, 2 bad input / not measurable / pre-flight
refused, 3 infeasible, 4 failed or own link lost, 5 an agent lost, 7 an operator's abort,
130 interrupted).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from planner.errors import BadInput
from planner.request import PlanRequest, Pose, load_request, request_from_table, start_pose
from planner.request_model import PoseTable
from planner.schema import load_table_file
from planner.typed import convert
from planner.vehicle import Vehicle
from runtime.sim import pose_positions


def target_of(spec: Path, corridor: Path | None) -> tuple[PlanRequest, Pose]:
    """(the request whose vehicle, limits and corridor are used; the target pose)."""
    table = load_table_file(spec)
    base: PlanRequest | None = None
    if isinstance(table, dict) and "samples" in table:  # a plan: its start
        from planner.plan_document import PlanDocument

        doc = PlanDocument.of(table, f"plan {spec}")
        base = request_from_table(doc.request, base_dir=spec.parent, where=f"plan {spec}: request")
        target = base.start
    elif isinstance(table, dict) and ("corridor" in table or "vehicle" in table):  # a request: its start
        base = load_request(spec)
        target = base.start
    else:  # a pose table
        target = start_pose(convert(table, PoseTable, f"pose {spec}", root_only=True), f"pose {spec}")
    if corridor is not None:
        base = load_request(corridor)
    if base is None:
        raise BadInput(f"--corridor: required when TARGET ({spec}) is a pose file (the corridor to move in)")
    return base, target


def check_target_in_corridor(base: PlanRequest, target: Pose) -> None:
    """``BadInput`` naming the first cell of the vehicle at ``target`` whose disk (radius plus
    clearance) is not inside one corridor region."""
    margin = base.vehicle.cell_radius + base.vehicle.limits.clearance
    for c, p in pose_positions(base.vehicle, target).items():
        inside = False
        for region in base.corridor:
            a, b = region.halfplanes
            if bool(np.all(a @ np.asarray(p) + margin <= b + 1e-9)):
                inside = True
                break
        if not inside:
            raise BadInput(f"target: cell {c} at ({p[0]:.3f}, {p[1]:.3f}) m is not inside any corridor region "
                           f"with {margin:g} m to spare (cell radius + clearance)")


def goto_table(base: PlanRequest, target: Pose) -> dict[str, Any]:
    """The request table of the move: ``base``'s vehicle, limits, corridor and objective, from
    the measured pose (``start = "current"``) to ``target``."""
    table = base.to_dict()
    table["start"] = "current"
    table["goal"] = target.to_dict()
    return table


def distances(vehicle: Vehicle, a: Pose, b: Pose) -> dict[int, float]:
    """Per-cell distance (m) between the vehicle at pose ``a`` and at pose ``b``."""
    pa, pb = pose_positions(vehicle, a), pose_positions(vehicle, b)
    return {c: math.dist(pa[c], pb[c]) for c in vehicle.ids}


def run_goto(args: Any) -> int:
    from runtime import keys
    from runtime.client import request_plan
    from runtime.homing import ElbowWatch
    from runtime.measured_state import MeasureSettings, MocapCache, resolve_current_start
    from runtime.schedule import alive_tokens
    from runtime.stream_cli import OUTCOME_EXIT_CODES, preflight_settings_from_args, run_until_signalled
    from runtime.streamer import Streamer, StreamSettings
    from runtime.wire import PlanQuery
    from runtime.zenoh_bridge import open_session, settings_from_args

    base, target = target_of(Path(args.target), Path(args.corridor) if args.corridor else None)
    check_target_in_corridor(base, target)
    table = goto_table(base, target)
    pf = preflight_settings_from_args(args)
    measure = MeasureSettings(max_residual_m=args.max_residual, wait_s=args.alive_timeout)
    with open_session(settings_from_args(args)) as session:
        with MocapCache(session) as mocap, ElbowWatch(session) as elbows:
            if any(link.motorized for link in base.vehicle.links) and keys.ALIVE_GATEWAY in alive_tokens(session, 1.0):
                _home_to_measured_shape(session, mocap, elbows, base.vehicle, target, measure)
            resolved, fit = _settled(lambda: resolve_current_start(table, mocap, measure, allow_paths=True),
                                     measure.wait_s)
        assert fit is not None
        cell, res = fit.worst
        far = distances(base.vehicle, fit.pose, target)
        worst = max(far, key=lambda c: far[c])
        print(f"atugv goto: vehicle at {_pose_text(fit.pose)} (fit residual {res:.3f} m, cell {cell}); "
              f"target {_pose_text(target)}: cell {worst} is {far[worst]:.3f} m away", file=sys.stderr, flush=True)
        if far[worst] <= args.start_tolerance:
            print(f"atugv goto: already there (every cell within {args.start_tolerance:g} m)", file=sys.stderr, flush=True)
            return 0
        plan = request_plan(session, PlanQuery(resolved, args.method, args.rate), timeout=args.plan_timeout)
        if args.plan_out:
            from planner.plan_file import write_plan

            write_plan(Path(args.plan_out), plan)
        print(f"atugv goto: plan {plan['id']} ({plan['duration']:.2f} s)", file=sys.stderr, flush=True)
        streamer = Streamer(session, plan, StreamSettings(start_in=args.start_in, alive_timeout=args.alive_timeout,
                                                          preflight=pf))
        result = run_until_signalled(streamer, "goto")
    print(f"atugv goto: {result.outcome.value}: plan {result.plan_id}, {result.published} ticks published"
          f"{': ' + result.message if result.message else ''}", file=sys.stderr, flush=True)
    return OUTCOME_EXIT_CODES[result.outcome]


def _home_to_measured_shape(session: Any, mocap: Any, elbows: Any, vehicle: Vehicle, target: Pose, measure: Any) -> None:
    """With a servo gateway, the unpowered cells sit wherever the elbows are: fit the pose to the
    powered cells alone (the boundary cells fix it) and home the elbows to that shape."""
    from planner.affine_fit import fit_pose
    from runtime.homing import home_elbows, pose_elbow_angles
    from runtime.measured_state import NoMeasuredState

    powered = vehicle.powered_ids
    if not mocap.wait_fresh(powered, measure.max_age_s, measure.wait_s):
        missing = [c for c in powered if c not in mocap.latest()]
        raise NoMeasuredState(f"cell {missing[0] if missing else powered[0]}: no fresh motion capture within {measure.wait_s:g} s")
    latest = mocap.latest()
    rough = fit_pose(vehicle, {c: latest[c][1].p for c in powered}, max_residual_m=measure.max_residual_m, near=target)
    home_elbows(session, pose_elbow_angles(vehicle, rough.pose), elbows.latest, label="goto")


def _settled(measure_once: Any, wait_s: float) -> Any:
    """``measure_once()``, retried while the vehicle still moves (e.g. just after homing)."""
    import time

    from runtime.measured_state import VehicleMoving

    deadline = time.monotonic() + wait_s
    while True:
        try:
            return measure_once()
        except VehicleMoving:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)  # a new rest window of poses arrives at 100 Hz


def _pose_text(p: Pose) -> str:
    assert p.d is not None and p.sigma_r is not None and p.sigma_d is not None
    return (f"d=({p.d[0]:.3f}, {p.d[1]:.3f}) m, sigma_r={math.degrees(p.sigma_r):.1f} deg, "
            f"lambda=({p.lambda1:.3f}, {p.lambda2:.3f}), sigma_d={math.degrees(p.sigma_d):.1f} deg")


__all__ = ["distances", "goto_table", "run_goto", "target_of"]
