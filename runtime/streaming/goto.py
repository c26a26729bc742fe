"""``atugv goto TARGET [--corridor REQUEST]``: bring the live vehicle to a pose, from wherever it is.

TARGET is a plan file (go to its start: homing before ``atugv stream PLAN``), a request or
scenario file (go to its start) or a pose file (a table of the six coordinates, as a
request's ``start``; needs ``--corridor``). The corridor, vehicle and limits come from
``--corridor REQUEST`` when given, else from TARGET's own request.

Steps: read the motion capture of every cell and fit the six coordinates (``start =
"current"``, ``runtime.vehicle.measured_state``; refused when a cell has no fresh pose, the vehicle
moves, or it is not in an affine shape); when every cell is already within
``--start-tolerance`` of the target, stop there (exit 0, nothing streamed); else ask the
planner service for a plan from the fitted start to the target (verified by the service; the
corridor's regions taken from the one holding the vehicle to the one holding the target,
reversed when the target's comes first), stream it with the streamer's pre-flight, and
report. ``-o/--output`` keeps the plan. Whatever goto armed itself (the homing plan) and no
streamer took over is disarmed on the way out, success or failure, by an acknowledged
``Abort`` naming the reason.

Exit codes: those of ``atugv stream`` (0 arrived, 2 bad input / not measurable / pre-flight
refused, 3 infeasible, 4 failed or own link lost, 5 an agent lost, 7 an operator's abort,
130 interrupted); already there after homing: 0 when the disarming abort was confirmed, else
those of ``atugv abort`` (9 not confirmed by every party, 5 nobody confirmed).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from planner.errors import BadInput
from planner.formats.schema import load_table_file
from planner.formats.tables import PoseTable
from planner.model.pose import Pose, disks_outside, pose_positions
from planner.model.vehicle import Vehicle
from planner.request.parse import PlanRequest, load_request, request_from_table, start_pose
from planner.typed import convert


def target_of(spec: Path, corridor: Path | None) -> tuple[PlanRequest, Pose]:
    """(the request whose vehicle, limits and corridor are used; the target pose)."""
    table = load_table_file(spec)
    base: PlanRequest | None = None
    if isinstance(table, dict) and "samples" in table:  # a plan: its start
        from planner.documents.plan_document import PlanDocument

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


def corridor_between(base: PlanRequest, start: Pose, target: Pose) -> list[int] | None:
    """Indices of ``base``'s corridor regions, in order, from one that holds the vehicle at
    ``start`` to one that holds it at ``target`` (reversed when the target's comes first: a
    goto back through a door), the pair nearest in the chain; None when no single region
    holds the vehicle at one of them (the planner then names the cell)."""
    def holding(pose: Pose) -> list[int]:
        return [k for k, region in enumerate(base.corridor) if disks_outside(base.vehicle, pose, region.halfplanes) is None]

    starts, targets = holding(start), holding(target)
    if not starts or not targets:
        return None
    i, j = min(((i, j) for i in starts for j in targets), key=lambda ij: (abs(ij[0] - ij[1]), ij))
    return list(range(i, j + 1)) if i <= j else list(range(i, j - 1, -1))


class _Disarm:
    """What this goto armed and nobody took over (the homing plan): disarmed on the way out by
    an acknowledged ``Abort`` naming the reason (``runtime.abort.send_abort``), so a failed goto
    leaves agents and gateway stopped (agents ``aborted``, gateway ``estop``, both with the
    reason, until the next arm), never armed."""

    def __init__(self, session: Any) -> None:
        self.session = session
        self.plan_id: str | None = None
        self.reason = "atugv goto: finished without streaming"
        self.send_failed = False

    def armed(self, plan_id: str) -> None:
        self.plan_id = plan_id

    def taken_over(self) -> None:
        """The streamer armed its own plan: its outcome (completed, or its own abort) stands."""
        self.plan_id = None

    def release(self) -> Any:
        """Disarm (once); the ``AbortReport``, or None when nothing was armed or the abort could
        not be sent (the session failed: the agents stop on their deadman)."""
        if self.plan_id is None:
            return None
        from runtime.abort import AbortStatus, send_abort

        plan_id, self.plan_id = self.plan_id, None
        reason = f"{self.reason} (disarming plan {plan_id})"
        try:
            report = send_abort(self.session, reason)
        except Exception as exc:
            self.send_failed = True
            print(f"atugv goto: plan {plan_id}: could not send the abort ({type(exc).__name__}: {exc}); "
                  f"the agents stop on their deadman", file=sys.stderr, flush=True)
            return None
        if report.status is AbortStatus.CONFIRMED:
            line = f"plan {plan_id} disarmed, abort {report.summary()}"
        elif report.status is AbortStatus.NOBODY:
            line = f"plan {plan_id}: abort sent, but {report.summary()}"
        else:
            line = f"plan {plan_id} NOT disarmed everywhere: abort {report.summary()}"
        print(f"atugv goto: {line}: {reason}", file=sys.stderr, flush=True)
        return report


def run_goto(args: Any) -> int:
    from planner.errors import one_line
    from runtime.abort_cli import ABORT_EXIT_CODES
    from runtime.client import request_plan
    from runtime.streaming.cli import OUTCOME_EXIT_CODES, preflight_settings_from_args, run_until_signalled
    from runtime.streaming.outcome import StreamSettings
    from runtime.streaming.streamer import Streamer
    from runtime.vehicle.homing import ElbowWatch
    from runtime.vehicle.measured_state import MeasureSettings, MocapCache, resolve_current_start
    from runtime.wire import PlanQuery
    from runtime.zenoh_bridge import open_session, settings_from_args

    base, target = target_of(Path(args.target), Path(args.corridor) if args.corridor else None)
    check_target_in_corridor(base, target)
    table = goto_table(base, target)
    pf = preflight_settings_from_args(args)
    measure = MeasureSettings(max_residual_m=args.max_residual, wait_s=args.alive_timeout)
    settle_s = measure.wait_s + 2 * measure.rest_window_s  # after homing, a whole window of rest is needed
    with open_session(settings_from_args(args)) as session:
        disarm = _Disarm(session)
        try:
            with MocapCache(session) as mocap, ElbowWatch(session) as elbows:
                since = None
                if any(link.motorized for link in base.vehicle.links) and _gateway_alive(session, args.alive_timeout):
                    since = _home_to_measured_shape(session, mocap, elbows, base.vehicle, target, measure, settle_s,
                                                    disarm.armed)
                resolved, fit = _settled(lambda: resolve_current_start(table, mocap, measure, allow_paths=True, since=since),
                                         settle_s)
            assert fit is not None
            order = corridor_between(base, fit.pose, target)
            if order is not None:
                resolved["corridor"] = [table["corridor"][k] for k in order]
            _print_measured(base, fit, target, order)
            far = distances(base.vehicle, fit.pose, target)
            if max(far.values()) <= args.start_tolerance:
                print(f"atugv goto: already there (every cell within {args.start_tolerance:g} m)", file=sys.stderr, flush=True)
                disarm.reason = "atugv goto: already there, elbows homed"
                report = disarm.release()
                if disarm.send_failed:
                    return 4
                return 0 if report is None else ABORT_EXIT_CODES[report.status]
            plan = request_plan(session, PlanQuery(resolved, args.method, args.rate), timeout=args.plan_timeout)
            if args.plan_out:
                from planner.documents.plan_file import write_plan

                write_plan(Path(args.plan_out), plan)
            print(f"atugv goto: plan {plan['id']} ({plan['duration']:.2f} s)", file=sys.stderr, flush=True)
            streamer = Streamer(session, plan, StreamSettings(start_in=args.start_in, alive_timeout=args.alive_timeout,
                                                              preflight=pf))
            result = run_until_signalled(streamer, "goto")  # raises before arming (agents missing, pre-flight)
            disarm.taken_over()
        except BaseException as exc:
            disarm.reason = f"atugv goto failed: {one_line(str(exc)) or type(exc).__name__}"
            raise
        finally:
            disarm.release()
    print(f"atugv goto: {result.outcome.value}: plan {result.plan_id}, {result.published} ticks published"
          f"{': ' + result.message if result.message else ''}", file=sys.stderr, flush=True)
    return OUTCOME_EXIT_CODES[result.outcome]


def _print_measured(base: PlanRequest, fit: Any, target: Pose, order: list[int] | None) -> None:
    cell, res = fit.worst
    far = distances(base.vehicle, fit.pose, target)
    worst = max(far, key=lambda c: far[c])
    clipped = "".join(f", {k} {v:.4f} clipped into the strain bounds" for k, v in fit.clipped.items())
    route = "" if order is None or order == list(range(len(base.corridor))) else f"; corridor regions {order}"
    print(f"atugv goto: vehicle at {_pose_text(fit.pose)} (fit residual {res:.3f} m, cell {cell}{clipped}); "
          f"target {_pose_text(target)}: cell {worst} is {far[worst]:.3f} m away{route}", file=sys.stderr, flush=True)


def _gateway_alive(session: Any, timeout_s: float) -> bool:
    """Whether the servo gateway's liveliness token is seen within ``timeout_s``: a
    subscriber with history, since a fresh session's one-shot liveliness query may come
    back without tokens it does not know yet (1 token of 6 in 2 of 5 tries)."""
    from runtime import keys

    seen = threading.Event()
    sub = session.liveliness().declare_subscriber(keys.ALIVE_GATEWAY, lambda sample: seen.set(), history=True)
    try:
        return seen.wait(timeout_s)
    finally:
        sub.undeclare()


def _home_to_measured_shape(session: Any, mocap: Any, elbows: Any, vehicle: Vehicle, target: Pose, measure: Any,
                            settle_s: float, on_arm: Any) -> float | None:
    """With a servo gateway, the unpowered cells sit wherever the elbows are: fit the pose to the
    powered cells alone (the boundary cells fix it; at rest, window means) and home the elbows
    to that shape. When the elbows moved, the time (``mocap``'s clock) from which the motion
    capture shows them where they went; else None."""
    from planner.model.affine_fit import NotAffine
    from planner.model.pose import pose_elbow_angles
    from runtime.vehicle.homing import home_elbows
    from runtime.vehicle.measured_state import NoMeasuredState, measure_start

    try:
        rough = _settled(lambda: measure_start(mocap, vehicle, measure, near=target, cells=vehicle.powered_ids,
                                               clip_strains=False), settle_s)
    except (NoMeasuredState, NotAffine) as exc:
        raise type(exc)(f"homing the elbows to the powered cells' shape: {exc}") from None
    moved: list[str] = []

    def armed(plan_id: str) -> None:
        moved.append(plan_id)
        on_arm(plan_id)

    home_elbows(session, pose_elbow_angles(vehicle, rough.pose), elbows.latest, label="goto", on_arm=armed)
    return mocap.now() if moved else None


def _settled(measure_once: Any, wait_s: float) -> Any:
    """``measure_once()``, retried while the vehicle still moves (e.g. just after homing) or its
    poses come too slowly to tell (a loaded machine)."""
    from runtime.vehicle.measured_state import TooFewPoses, VehicleMoving

    deadline = time.monotonic() + wait_s
    while True:
        try:
            return measure_once()
        except (VehicleMoving, TooFewPoses):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)  # ten new poses of every cell (100 Hz)


def _pose_text(p: Pose) -> str:
    assert p.d is not None and p.sigma_r is not None and p.sigma_d is not None
    return (f"d=({p.d[0]:.3f}, {p.d[1]:.3f}) m, sigma_r={math.degrees(p.sigma_r):.1f} deg, "
            f"lambda=({p.lambda1:.3f}, {p.lambda2:.3f}), sigma_d={math.degrees(p.sigma_d):.1f} deg")


__all__ = ["corridor_between", "distances", "goto_table", "run_goto", "target_of"]
